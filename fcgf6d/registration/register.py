"""``register``: a rigid pose from feature correspondences, by RANSAC then least-squares refits."""

from __future__ import annotations

import numpy as np
import torch

from .config import Registration, RegistrationConfig, failed_registration
from .kabsch import kabsch
from .ransac_open3d import ransac_open3d
from .ransac_torch import ransac_torch

__all__ = ["refit_on_inliers", "register", "register_hypotheses"]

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
    if pairs_np.size and (
        pairs_np.min() < 0 or pairs_np[:, 0].max() >= n_src or pairs_np[:, 1].max() >= n_dst
    ):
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


def refit_on_inliers(
    src: np.ndarray,
    dst: np.ndarray,
    rot: np.ndarray,
    trans: np.ndarray,
    inlier_distance_mm: float,
    iterations: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Least-squares refits of a pose on its inliers, in float64.

    Each round fits Kabsch to the current inliers and recomputes them, until the inlier set no
    longer changes. A refit is kept even when a marginal inlier or two drop out: the 3-point
    hypothesis can be degrees off while all its inliers still lie within the distance, and the
    fit on all of them is the better pose. Only a collapse (fewer than half the inliers, or < 3)
    keeps the previous pose.

    Args:
        src: (K, 3) float64 source points of the correspondences, mm.
        dst: (K, 3) float64 destination points.
        rot: (3, 3) starting rotation; trans: (3,) starting translation, mm.
        inlier_distance_mm: residual below which a correspondence is an inlier.
        iterations: refit rounds at most (0: only the inliers of the starting pose).

    Returns:
        R (3, 3), t (3,), inlier mask (K,) bool of the returned pose (among the
        correspondences within 3 inlier distances of the starting pose).
    """
    residual = _residuals(src, dst, rot, trans)
    # The rounds run on the correspondences within 3 inlier distances of the start: a refit moves
    # the pose by far less, and with top-k matching K is ~10^4 while this band holds ~10^2-10^3.
    band = np.flatnonzero(residual < 3.0 * inlier_distance_mm)
    src_b, dst_b = src[band], dst[band]
    inlier = residual[band] < inlier_distance_mm
    for _ in range(iterations):
        if inlier.sum() < 3:
            break
        r_new, t_new = kabsch(torch.from_numpy(src_b[inlier])[None], torch.from_numpy(dst_b[inlier])[None])
        r_new, t_new = r_new[0].numpy(), t_new[0].numpy()
        if not (np.isfinite(r_new).all() and np.isfinite(t_new).all()):
            break
        inlier_new = _residuals(src_b, dst_b, r_new, t_new) < inlier_distance_mm
        if inlier_new.sum() < max(3, inlier.sum() / 2):
            break
        converged = bool((inlier_new == inlier).all())
        rot, trans, inlier = r_new, t_new, inlier_new
        if converged:
            break
    full = np.zeros(len(src), bool)
    full[band[inlier]] = True
    return rot, trans, full


def _spread_mm(points: np.ndarray) -> float:
    """Second singular value of the centred points / sqrt(n): ~0 when they lie on a line or a point."""
    if len(points) < 3:
        return 0.0
    sv = np.linalg.svd(points - points.mean(0), compute_uv=False)
    return float(sv[1] / np.sqrt(len(points)))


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
        device = torch.device(cfg.device) if cfg.device else (
            src_points_mm.device if isinstance(src_points_mm, torch.Tensor) else torch.device("cpu")
        )
        # The search runs in float32 on the device; float64 buys nothing at a 4 mm threshold.
        src_k = torch.as_tensor(src64, device=device, dtype=torch.float32)
        dst_k = torch.as_tensor(dst64, device=device, dtype=torch.float32)
        found = ransac_torch(src_k, dst_k, cfg)
        count, iterations = found.count, found.iterations
        starts = [] if count == 0 else list(zip(found.candidates_R.detach().cpu().double().numpy(),
                                                found.candidates_t.detach().cpu().double().numpy()))
    else:
        transform, found_o3d, iterations = ransac_open3d(
            _as_numpy64(src_points_mm), _as_numpy64(dst_points_mm), pairs_np, cfg
        )
        starts = [(transform[:3, :3], transform[:3, 3])]
        count = int(found_o3d)
    if count == 0:
        return [failed_registration(cfg.backend, iterations)]

    results: list[Registration] = []
    for rot, trans in starts:
        if len(results) == cfg.hypotheses:
            break
        reg = _refit(src64, dst64, rot, trans, cfg, iterations)
        if reg.ok and not any(_same_pose(src64, reg, kept, cfg.inlier_distance_mm) for kept in results):
            results.append(reg)
    return results or [failed_registration(cfg.backend, iterations)]


def _same_pose(points: np.ndarray, a: Registration, b: Registration, tol_mm: float) -> bool:
    """Whether the two poses move every one of ``points`` (K, 3) to within ``tol_mm`` of each other."""
    return bool(np.max(np.linalg.norm(points @ (a.R - b.R).T + (a.t - b.t), axis=1)) < tol_mm)


def _refit(
    src64: np.ndarray, dst64: np.ndarray, rot: np.ndarray, trans: np.ndarray, cfg: RegistrationConfig, iterations: int
) -> Registration:
    """Least-squares refit of one hypothesis and its statistics (ok=False when it degenerates)."""
    k = src64.shape[0]
    rot, trans, inlier = refit_on_inliers(src64, dst64, rot, trans, cfg.inlier_distance_mm, cfg.refit_iterations)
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
