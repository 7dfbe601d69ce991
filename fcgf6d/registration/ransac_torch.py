"""Batched RANSAC in torch: thousands of 3-point hypotheses sampled and scored at once.

One batch of B hypotheses costs a handful of tensor operations:

1. sample (B, 3) correspondence indices with a seeded ``torch.Generator``: uniformly, or with
   ``cfg.sampling == "compatible"`` each point among the correspondences whose distances to the
   others agree between source and destination (``fcgf6d.registration.sampling``);
2. reject uniform triples whose three edge lengths differ between source and destination by
   more than the ratio (Open3D's ``CorrespondenceCheckerBasedOnEdgeLength``) before any fitting:
   with few inliers almost every triple fails here, so the rest of the batch is small
   (compatible triples passed an absolute version of this test while being drawn);
3. batched Kabsch (SVD of (B', 3, 3)) on the survivors, then reject those whose own three points
   do not land within the inlier distance (Open3D's ``CorrespondenceCheckerBasedOnDistance``);
4. score all survivors over all K correspondences with one matrix product
   (``fcgf6d.registration.residuals``: the (B', K) squared residuals are a single
   ``(B', 17) @ (17, K)`` product), chunked to a memory budget, with no (B', K, 3)
   temporary. The score is MSAC's truncated quadratic ``sum_k min(r_k^2, d^2)``: an inlier
   count that also prefers the more accurate of two hypotheses with the same inliers (a plain
   count picked 3-point fits up to 3 degrees off whose inliers still all lay within 4 mm).

Batches start at 256 hypotheses and double up to ``batch_size``; the search stops by Open3D's
rule after ``log(1 - confidence) / log(1 - w^3)`` hypotheses for the best inlier ratio w so far,
so an easy problem costs one small batch and a hard one runs in a few large ones.

With ``cfg.hypotheses > 1`` the search also keeps the runners-up (the lowest-cost hypotheses of
each batch), so that a caller can verify several poses against the depth image: with weak
features the pose with the most correspondence inliers is often a flipped or shifted fit of a
partly seen object, while the right one is close behind. The stopping rule then asks for the
confidence of drawing a pose with half the best one's inlier ratio.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from .config import RegistrationConfig
from .kabsch import kabsch
from .residuals import hypothesis_coefficients, residual_features
from .sampling import compatible_triples

__all__ = ["TorchRansacResult", "ransac_torch", "required_iterations"]

_FIRST_BATCH = 256  # hypotheses in the first batch; later batches double up to the maximum
_MAX_BATCH_CPU = 2_048
_MAX_BATCH_CUDA = 65_536
# torch runs element-wise CPU ops of fewer elements than its grain size (32,768) on the calling
# thread. Keeping every CPU op below it makes the search single-threaded: these ops are too small
# to gain from a second thread, and on a busy machine each parallel region can wait a scheduler
# tick for its worker (measured: 3 ms -> 58 ms per search at 2 threads on 2 busy cores).
_CPU_SERIAL_ELEMENTS = 32_768
_MIN_CPU_ROWS = 16
# The pool's non-maximum suppression looks at this many of the cheapest new hypotheses per batch.
_POOL_CANDIDATES = 256


@dataclass(frozen=True)
class TorchRansacResult:
    """Best hypothesis: ``dst ~ R @ src + t``; count 0 when no hypothesis passed the checks."""

    R: torch.Tensor  # (3, 3), dtype of the input
    t: torch.Tensor  # (3,)
    count: int
    iterations: int
    # Up to 4 x cfg.hypotheses lowest-cost hypotheses, best first, the best included:
    # (H, 3, 3) and (H, 3), in the caller's frame. Only the best when cfg.hypotheses == 1.
    candidates_R: torch.Tensor | None = None
    candidates_t: torch.Tensor | None = None


def required_iterations(inlier_ratio: float, confidence: float, sample_size: int = 3) -> float:
    """Hypotheses needed to draw one all-inlier sample with probability ``confidence``."""
    p_good = inlier_ratio**sample_size
    if p_good >= 1.0:
        return 1.0
    if p_good <= 0.0:
        return math.inf
    return math.log(1.0 - confidence) / math.log1p(-p_good)


def _squared_residuals(coeffs: torch.Tensor, features: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
    """(B, K) squared residuals of B hypotheses (B, 17) over K correspondences (17, K), in ``out``."""
    res = out[: coeffs.shape[0] * features.shape[1]].view(coeffs.shape[0], features.shape[1])
    return torch.mm(coeffs, features, out=res)


def _truncated_costs(coeffs: torch.Tensor, features: torch.Tensor, threshold_sq: float, chunk: int, buffer: torch.Tensor) -> torch.Tensor:
    """MSAC costs (B,): ``sum_k min(r_k^2, threshold^2)`` of B hypotheses, chunked.

    The (chunk, K) residuals go into the preallocated ``buffer``: a fresh tile-sized allocation
    per chunk costs more than the product on the CPU.
    """
    return torch.cat(
        [
            _squared_residuals(coeffs[c0 : c0 + chunk], features, buffer).clamp_(max=threshold_sq).sum(1)
            for c0 in range(0, coeffs.shape[0], chunk)
        ]
    )


def _inlier_counts(coeffs: torch.Tensor, features: torch.Tensor, threshold_sq: float, chunk: int, buffer: torch.Tensor) -> torch.Tensor:
    """Inlier counts (B,) int64 (squared residual below ``threshold_sq``) of B hypotheses, chunked."""
    return torch.cat(
        [(_squared_residuals(coeffs[c0 : c0 + chunk], features, buffer) < threshold_sq).sum(1) for c0 in range(0, coeffs.shape[0], chunk)]
    )


def _distinct(costs: torch.Tensor, rot: torch.Tensor, trans: torch.Tensor, radius: float, min_shift: float, limit: int) -> torch.Tensor:
    """Indices of up to ``limit`` hypotheses, lowest cost first, each moving the source points by
    more than ``min_shift`` (mm, bounded by ``||dR||_F * radius + ||dt||``) from every cheaper one
    kept: greedy non-maximum suppression, so that copies of one pose do not fill the pool.

    costs: (P,); rot: (P, 3, 3); trans: (P, 3). The (P, P) bound is one tensor operation; the
    greedy walk over it runs in numpy (a loop of small torch ops cost ~6 ms per call).
    """
    order = torch.argsort(costs)
    flat, trans = rot[order].flatten(1), trans[order]
    far = ((torch.cdist(flat, flat) * radius + torch.cdist(trans, trans)) > min_shift).cpu().numpy()
    alive = np.ones(len(order), dtype=bool)
    kept: list[int] = []
    while len(kept) < limit:
        rest = np.flatnonzero(alive)
        if rest.size == 0:
            break
        i = int(rest[0])
        kept.append(i)
        alive &= far[i]
    return order[torch.as_tensor(kept, dtype=torch.long, device=costs.device)]


def ransac_torch(src: torch.Tensor, dst: torch.Tensor, cfg: RegistrationConfig) -> TorchRansacResult:
    """RANSAC over K correspondences ``src[k] <-> dst[k]`` on their device.

    Args:
        src: (K, 3) float32/float64 source points of the correspondences, mm.
        dst: (K, 3) destination points, same dtype and device.
        cfg: iteration budget, thresholds, seed, batch size and scoring memory budget.

    Returns:
        The hypothesis of least truncated squared residual, its inlier count, before any refit.
    """
    if src.ndim != 2 or src.shape[1] != 3 or src.shape != dst.shape:
        raise ValueError(f"src and dst must both be (K, 3), got {tuple(src.shape)} and {tuple(dst.shape)}")
    device, dtype = src.device, src.dtype
    k = src.shape[0]
    identity = TorchRansacResult(torch.eye(3, dtype=dtype, device=device), torch.zeros(3, dtype=dtype, device=device), 0, 0)
    if k < 3:
        return identity
    # Centring keeps the expanded residuals well conditioned in float32 (scene points lie ~1 m
    # from the camera; their squares would swamp a 4 mm threshold).
    mu_src, mu_dst = src.mean(0), dst.mean(0)
    src_c, dst_c = src - mu_src, dst - mu_dst
    features = residual_features(src_c, dst_c)
    thr = cfg.inlier_distance_mm
    thr_sq = thr * thr
    ratio_sq = cfg.edge_length_ratio**2
    # Two correct correspondences, each within thr of the truth, change their distance by < 2 thr.
    tolerance = cfg.compatibility_mm if cfg.compatibility_mm is not None else 2.0 * thr
    max_batch = cfg.batch_size or (_MAX_BATCH_CUDA if device.type == "cuda" else _MAX_BATCH_CPU)
    chunk = max(1, min(max_batch, int(cfg.budget_mb * 2**20) // (k * src.element_size())))
    if device.type == "cpu":
        # At least 16 rows: with K ~ 9,000 (top-8 matching) the serial bound gives 3-row products
        # whose call overhead doubles the scoring time (65 vs 26 ms per 2,048 hypotheses).
        chunk = max(1, min(chunk, max(_MIN_CPU_ROWS, _CPU_SERIAL_ELEMENTS // k)))
    buffer = torch.empty(chunk * k, dtype=dtype, device=device)
    generator = torch.Generator(device=device).manual_seed(cfg.seed)

    best_count, best_cost = 0, math.inf
    best_rot, best_trans = identity.R, identity.t
    pool_size = 4 * cfg.hypotheses if cfg.hypotheses > 1 else 0
    spread = float(src_c.square().sum(1).mean().sqrt())  # RMS radius of the source points
    # Pool members differ by more than 2 inlier distances or a fifth of that radius: 3-point fits
    # of one pose scatter by a few mm and would otherwise crowd out the runners-up.
    min_shift = max(2.0 * thr, 0.2 * spread)
    pool_costs = torch.empty(0, dtype=dtype, device=device)
    pool_rot = torch.empty(0, 3, 3, dtype=dtype, device=device)
    pool_trans = torch.empty(0, 3, dtype=dtype, device=device)
    done, needed = 0, math.inf
    batch = min(_FIRST_BATCH, max_batch)
    while done < cfg.max_iterations and done < needed:
        b = min(batch, cfg.max_iterations - done)
        done += b
        # Batches grow so that easy problems stop after a few hundred hypotheses and hard ones
        # run in large, cheap batches.
        batch = min(2 * batch, max_batch)
        if cfg.sampling == "compatible":
            idx = compatible_triples(src_c, dst_c, b, tolerance, 2.0 * thr, generator).flatten()
        else:
            idx = torch.randint(0, k, (3 * b,), generator=generator, device=device)
        rows = idx.numel() // 3
        if rows == 0:
            continue
        # index_select on a flat index: about half the cost of src_c[idx] with a (b, 3) index.
        s = src_c.index_select(0, idx).view(rows, 3, 3)
        d = dst_c.index_select(0, idx).view(rows, 3, 3)
        if cfg.sampling != "compatible":
            # Squared edge lengths 0-1, 1-2, 2-0 (roll + square: ~4x cheaper than fancy indexing
            # and norms on the CPU). Strict inequalities as in Open3D: a repeated point fails.
            # Compatible triples passed an absolute form of this test already: the relative one
            # (5 % of a 60 mm edge is 3 mm) rejects most correct triples at 5 mm voxels.
            edge_s = s - s.roll(-1, dims=1)
            edge_d = d - d.roll(-1, dims=1)
            len_s, len_d = (edge_s * edge_s).sum(2), (edge_d * edge_d).sum(2)
            keep = ((len_s > ratio_sq * len_d) & (len_d > ratio_sq * len_s)).all(1)
            keep_idx = keep.nonzero().squeeze(1)
            if keep_idx.numel() == 0:
                continue
            s, d = s[keep_idx], d[keep_idx]
        rot, trans = kabsch(s, d)
        moved = s @ rot.transpose(1, 2) + trans.unsqueeze(1)
        close = ((moved - d).square().sum(2) < thr_sq).all(1) & torch.isfinite(rot).flatten(1).all(1)
        close_idx = close.nonzero().squeeze(1)
        if close_idx.numel() == 0:
            continue
        rot, trans = rot[close_idx], trans[close_idx]
        coeffs = hypothesis_coefficients(rot, trans)
        costs = _truncated_costs(coeffs, features, thr_sq, chunk, buffer)
        if pool_size:
            # Only the cheapest new hypotheses can enter the pool: suppression walks the rest
            # in cost order, so a bounded prefix keeps its cost independent of the batch size.
            top = torch.topk(costs, min(_POOL_CANDIDATES, costs.numel()), largest=False).indices
            pool_costs = torch.cat([pool_costs, costs[top]])
            pool_rot, pool_trans = torch.cat([pool_rot, rot[top]]), torch.cat([pool_trans, trans[top]])
            order = _distinct(pool_costs, pool_rot, pool_trans, spread, min_shift, pool_size)
            pool_costs, pool_rot, pool_trans = pool_costs[order], pool_rot[order], pool_trans[order]
        pick = int(costs.argmin())
        cost = float(costs[pick])
        if cost < best_cost:
            best_cost, best_rot, best_trans = cost, rot[pick], trans[pick]
            best_count = int(_inlier_counts(coeffs[pick : pick + 1], features, thr_sq, chunk, buffer)[0])
            # Keeping runners-up, the search runs until a pose with half the best's inliers would
            # have been drawn with the same confidence (8x the hypotheses of the plain rule).
            needed = required_iterations(best_count / k * (0.5 if pool_size else 1.0), cfg.confidence)
    if best_count == 0:
        return TorchRansacResult(identity.R, identity.t, 0, done)
    # Undo the centring: dst = R (src - mu_src) + t_c + mu_dst.
    trans = best_trans + mu_dst - best_rot @ mu_src
    if not pool_size:
        return TorchRansacResult(best_rot, trans, best_count, done, best_rot[None], trans[None])
    pool_trans = pool_trans + mu_dst - (pool_rot @ mu_src.unsqueeze(-1)).squeeze(-1)
    return TorchRansacResult(best_rot, trans, best_count, done, pool_rot, pool_trans)
