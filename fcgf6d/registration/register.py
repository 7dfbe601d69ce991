"""``register``: a rigid pose from feature correspondences, by RANSAC then least-squares refits."""

from __future__ import annotations

import numpy as np
import torch

from .config import Registration, RegistrationConfig, failed_registration
from .kabsch import rotation_from_covariance
from .ransac_open3d import ransac_open3d
from .ransac_torch import ransac_torch
from .residuals import hypothesis_coefficients, residual_features, weighted_moments

__all__ = ["refit_batch", "register", "register_hypotheses"]

ArrayLike = np.ndarray | torch.Tensor

# Inliers spanning less than this (second singular value of their centred coordinates, mm) fix
# no rotation about the line they lie on: the pose is reported as failed.
_MIN_SPREAD_MM = 1e-3


def _as_points(name: str, points: ArrayLike) -> ArrayLike:
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"{name} must be (N, 3), got {tuple(points.shape)}")
    return points


def _as_pairs(pairs: ArrayLike, n_src: int, n_dst: int) -> np.ndarray:
    pairs_np = pairs.detach().cpu().numpy() if isinstance(pairs, torch.Tensor) else np.asarray(pairs)
    if pairs_np.ndim != 2 or pairs_np.shape[1] != 2:
        raise ValueError(f"pairs must be (K, 2), got {tuple(pairs_np.shape)}")
    pairs_np = pairs_np.astype(np.int64, copy=False)
    if pairs_np.size and (pairs_np.min() < 0 or pairs_np[:, 0].max() >= n_src or pairs_np[:, 1].max() >= n_dst):
        raise ValueError(f"pairs index outside src ({n_src} points) or dst ({n_dst} points)")
    return pairs_np


def _as_numpy64(points: ArrayLike) -> np.ndarray:
    if isinstance(points, torch.Tensor):
        return points.detach().cpu().double().numpy()
    return np.asarray(points, dtype=np.float64)


def _gather64(points: ArrayLike, index: np.ndarray) -> np.ndarray:
    """Rows ``index`` of ``points`` as a float64 numpy array (gathered on the device first)."""
    if isinstance(points, torch.Tensor):
        rows = points[torch.from_numpy(index).to(points.device)]
        return rows.detach().cpu().double().numpy()
    return np.asarray(points)[index].astype(np.float64)


def _residuals(src: np.ndarray, dst: np.ndarray, rot: np.ndarray, trans: np.ndarray) -> np.ndarray:
    return np.linalg.norm(src @ rot.T + trans - dst, axis=1)


def refit_batch(
    src: np.ndarray,
    dst: np.ndarray,
    rots: np.ndarray,
    transs: np.ndarray,
    inlier_distance_mm: float,
    iterations: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Least-squares refits of B poses on their inliers at once, in float64.

    Each round fits Kabsch to every pose's current inliers (one batched, inlier-weighted solve)
    and recomputes them; a pose stops when its inlier set no longer changes. A refit is kept even
    when a marginal inlier or two drop out: the 3-point hypothesis can be degrees off while all
    its inliers still lie within the distance, and the fit on all of them is the better pose.
    Only a collapse (fewer than half the inliers, or < 3) keeps the previous pose. Batching
    matters: refitting RANSAC's 32 candidates one by one cost ~100 small calls per object.

    Args:
        src: (K, 3) float64 source points of the correspondences, mm.
        dst: (K, 3) float64 destination points.
        rots: (B, 3, 3) starting rotations; transs: (B, 3) starting translations, mm.
        inlier_distance_mm: residual below which a correspondence is an inlier.
        iterations: refit rounds at most (0: only the inliers of the starting poses).

    Returns:
        R (B, 3, 3), t (B, 3), inlier masks (B, K) bool of the returned poses (inliers are
        taken among the correspondences within 3 inlier distances of each starting pose: a
        refit moves the pose by far less).
    """
    if rots.ndim != 3 or rots.shape[1:] != (3, 3) or transs.shape != (rots.shape[0], 3):
        raise ValueError(f"rots must be (B, 3, 3) and transs (B, 3), got {tuple(rots.shape)} and {tuple(transs.shape)}")
    # Centred points keep the expanded squared residuals (fcgf6d.registration.residuals) exact to
    # ~1e-12 mm^2 in float64; each round is then two small GEMMs and B 3 x 3 SVDs.
    mu_src, mu_dst = src.mean(0), dst.mean(0)
    features = residual_features(torch.from_numpy(src - mu_src), torch.from_numpy(dst - mu_dst))
    rot = torch.from_numpy(np.array(rots, np.float64))
    trans = torch.from_numpy(np.asarray(transs, np.float64) + np.asarray(rots, np.float64) @ mu_src - mu_dst)
    thr_sq = inlier_distance_mm**2
    residual_sq = hypothesis_coefficients(rot, trans) @ features
    band = residual_sq < 9.0 * thr_sq
    inlier = residual_sq < thr_sq
    active = torch.ones(len(rot), dtype=torch.bool)
    for _ in range(iterations):
        count = inlier.sum(1)
        active &= count >= 3
        if not bool(active.any()):
            break
        n, sum_src, sum_dst, sum_src_dst = weighted_moments(inlier.to(torch.float64), features)
        n = n.clamp_min(1.0)[:, None]
        mean_src, mean_dst = sum_src / n, sum_dst / n
        r_new = rotation_from_covariance(sum_src_dst - n[:, :, None] * mean_src[:, :, None] * mean_dst[:, None, :])
        t_new = mean_dst - (r_new @ mean_src[:, :, None]).squeeze(-1)
        finite = torch.isfinite(r_new).flatten(1).all(1) & torch.isfinite(t_new).all(1)
        inlier_new = band & (hypothesis_coefficients(r_new, t_new) @ features < thr_sq)
        count_new = inlier_new.sum(1)
        accept = active & finite & (count_new >= 3) & (count_new >= count / 2)
        converged = (inlier_new == inlier).all(1)
        rot = torch.where(accept[:, None, None], r_new, rot)
        trans = torch.where(accept[:, None], t_new, trans)
        inlier = torch.where(accept[:, None], inlier_new, inlier)
        active = accept & ~converged
    # Undo the centring: dst = R (src - mu_src) + t_c + mu_dst.
    rot_np = rot.numpy()
    return rot_np, trans.numpy() + mu_dst - rot_np @ mu_src, inlier.numpy()


def _spread_mm(points: np.ndarray) -> float:
    """Second singular value of the centred points / sqrt(n): ~0 when they lie on a line or a point."""
    if len(points) < 3:
        return 0.0
    centred = points - points.mean(0)
    # Squared singular values are the eigenvalues of the 3 x 3 scatter matrix (ascending): one
    # tiny eigenproblem instead of an SVD of all the inliers, per candidate pose.
    squared = np.linalg.eigvalsh(centred.T @ centred)
    return float(np.sqrt(max(squared[1], 0.0) / len(points)))


def register(
    src_points_mm: ArrayLike,
    dst_points_mm: ArrayLike,
    pairs: ArrayLike,
    cfg: RegistrationConfig,
) -> Registration:
    """Rigid pose mapping object (source) points onto scene (destination) points.

    Args:
        src_points_mm: (M, 3) object model points, mm (numpy or torch).
        dst_points_mm: (N, 3) scene points in the camera frame, mm (numpy or torch).
        pairs: (K, 2) int ``(src index, dst index)`` correspondences, e.g. from
            ``fcgf6d.matching.mutual_nearest``.
        cfg: backend, thresholds, iteration budget and seed.

    Returns:
        ``Registration`` with ``p_dst = R @ p_src + t``. Fewer than 3 pairs, fewer than
        ``cfg.min_inliers`` inliers, inliers on a line or a point, or no hypothesis passing the
        checks give ``ok=False`` with the identity pose; this never raises for such input, only
        for arrays of the wrong shape.
    """
    found = register_hypotheses(src_points_mm, dst_points_mm, pairs, cfg.model_copy(update={"hypotheses": 1}))
    return found[0]


def register_hypotheses(
    src_points_mm: ArrayLike,
    dst_points_mm: ArrayLike,
    pairs: ArrayLike,
    cfg: RegistrationConfig,
) -> list[Registration]:
    """``register``, keeping up to ``cfg.hypotheses`` distinct refit poses for verification.

    Same arguments as ``register``. Returns the ok poses, lowest RANSAC cost first, each refit
    on its own inliers; two that move the corresponded object points by less than the inlier
    distance count as one. Never empty: a failure is ``[failed_registration(...)]``. The Open3D
    backend gives one pose.
    """
    _as_points("src_points_mm", src_points_mm)
    _as_points("dst_points_mm", dst_points_mm)
    pairs_np = _as_pairs(pairs, src_points_mm.shape[0], dst_points_mm.shape[0])
    k = pairs_np.shape[0]
    if k < 3:
        return [failed_registration(cfg.backend)]

    # Refits and the reported residuals use float64 copies of the corresponded points.
    src64, dst64 = _gather64(src_points_mm, pairs_np[:, 0]), _gather64(dst_points_mm, pairs_np[:, 1])
    if cfg.backend == "torch":
        device = (
            torch.device(cfg.device)
            if cfg.device
            else (src_points_mm.device if isinstance(src_points_mm, torch.Tensor) else torch.device("cpu"))
        )
        # The search runs in float32 on the device; float64 buys nothing at a 4 mm threshold.
        src_k = torch.as_tensor(src64, device=device, dtype=torch.float32)
        dst_k = torch.as_tensor(dst64, device=device, dtype=torch.float32)
        found = ransac_torch(src_k, dst_k, cfg)
        count, iterations = found.count, found.iterations
        starts = (
            []
            if count == 0
            else list(zip(found.candidates_R.detach().cpu().double().numpy(), found.candidates_t.detach().cpu().double().numpy()))
        )
    else:
        transform, found_o3d, iterations = ransac_open3d(_as_numpy64(src_points_mm), _as_numpy64(dst_points_mm), pairs_np, cfg)
        starts = [(transform[:3, :3], transform[:3, 3])]
        count = int(found_o3d)
    if count == 0:
        return [failed_registration(cfg.backend, iterations)]

    start_rots, start_transs = np.stack([r for r, _ in starts]), np.stack([t for _, t in starts])
    # Two poses are one when they move every corresponded object point to within the inlier
    # distance of each other; top-k matching repeats each object point k times, once suffices.
    distinct_src = src64[np.unique(pairs_np[:, 0], return_index=True)[1]]
    results: list[Registration] = []
    # The candidates are refit lazily, in cost order: the first 1.5 x `hypotheses` at once, the
    # rest only when too few of those are ok and distinct. With 8 hypotheses from a pool of 32,
    # 61 of 68 searches of 3 box-free frames had their 8 within the first 12 (docs/benchmarks.md);
    # each pose's refit is its own (tests/test_registration.py), so the poses are the same.
    done = 0
    for stop in (min(len(starts), cfg.hypotheses + cfg.hypotheses // 2), len(starts)):
        if len(results) == cfg.hypotheses:
            break
        if stop <= done:  # the first batch already held every candidate
            continue
        rots, transs, inliers = refit_batch(
            src64, dst64, start_rots[done:stop], start_transs[done:stop], cfg.inlier_distance_mm, cfg.refit_iterations
        )
        done = stop
        for rot, trans, inlier in zip(rots, transs, inliers):
            if len(results) == cfg.hypotheses:
                break
            reg = _registration(src64, dst64, rot, trans, inlier, cfg, iterations)
            if reg.ok and not any(_same_pose(distinct_src, reg, kept, cfg.inlier_distance_mm) for kept in results):
                results.append(reg)
    return results or [failed_registration(cfg.backend, iterations)]


def _same_pose(points: np.ndarray, a: Registration, b: Registration, tol_mm: float) -> bool:
    """Whether the two poses move every one of ``points`` (K, 3) to within ``tol_mm`` of each other."""
    return bool(np.max(np.linalg.norm(points @ (a.R - b.R).T + (a.t - b.t), axis=1)) < tol_mm)


def _registration(
    src64: np.ndarray,
    dst64: np.ndarray,
    rot: np.ndarray,
    trans: np.ndarray,
    inlier: np.ndarray,
    cfg: RegistrationConfig,
    iterations: int,
) -> Registration:
    """The statistics of one refit pose and its inlier mask (ok=False when it degenerates)."""
    k = src64.shape[0]
    n_in = int(inlier.sum())
    if n_in < cfg.min_inliers or _spread_mm(src64[inlier]) < _MIN_SPREAD_MM:
        return failed_registration(cfg.backend, iterations)
    residual = _residuals(src64[inlier], dst64[inlier], rot, trans)
    return Registration(
        R=rot.astype(np.float64),
        t=trans.astype(np.float64),
        inlier_pairs=np.flatnonzero(inlier).astype(np.int64),
        inlier_count=n_in,
        inlier_ratio=n_in / k,
        rmse_mm=float(np.sqrt(np.mean(residual**2))),
        iterations=int(iterations),
        ok=True,
        backend=cfg.backend,
    )
