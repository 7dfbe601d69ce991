"""Compatibility-guided triple sampling for the batched RANSAC.

With weak features only 1-3 % of the correspondences are right, so a uniformly drawn triple is
all-correct with probability w^3 ~ 1e-5 and 20,000 hypotheses rarely hold one. A rigid motion
keeps distances: two correct correspondences (s_i, d_i), (s_j, d_j) satisfy
``| |s_i - s_j| - |d_i - d_j| | <= 2 x inlier distance``, while a random pair passes that test
with a small probability p. Drawing the second point among those compatible with the first and
the third among those compatible with both lifts an all-correct draw from w^3 to about
``w x (w / (w + p)) x (w / (w + p^2))`` (the spatial-compatibility idea behind SC^2-PCR, used here
only to choose samples, so the RANSAC scoring and stopping stay as they are).
"""

from __future__ import annotations

import torch

__all__ = ["compatible_triples"]


def _compatible(
    src: torch.Tensor,
    dst: torch.Tensor,
    anchor: torch.Tensor,
    cand_src: torch.Tensor,
    cand_dst: torch.Tensor,
    tolerance_mm: float,
    min_edge_mm: float,
) -> torch.Tensor:
    """(n, M) bool: candidate m of row r keeps its distance to correspondence anchor[r] within
    ``tolerance_mm`` between source and destination, and lies at least ``min_edge_mm`` away.

    src, dst: (3, K) coordinate planes; cand_src, cand_dst: (3, n, M) the candidates'
    coordinates. Planes, not (.., 3) rows: a norm over a trailing dimension of 3 costs several
    times more on the CPU than a sum over a leading one.
    """
    d_src = (cand_src - src.index_select(1, anchor).unsqueeze(2)).square_().sum(0).sqrt_()
    d_dst = (cand_dst - dst.index_select(1, anchor).unsqueeze(2)).square_().sum(0).sqrt_()
    return ((d_src - d_dst).abs_() <= tolerance_mm) & (torch.minimum(d_src, d_dst) >= min_edge_mm)


def _first(allowed: torch.Tensor) -> torch.Tensor:
    """(n,) column of the first True entry per row of ``allowed`` (n, M) (0 for rows with none,
    which callers drop). The candidates are random draws, so the first allowed one is a uniform
    choice among the allowed: no random keys (or torch.multinomial, ~10x slower) needed."""
    return allowed.to(torch.uint8).argmax(1)


def compatible_triples(
    src: torch.Tensor,
    dst: torch.Tensor,
    count: int,
    tolerance_mm: float,
    min_edge_mm: float,
    generator: torch.Generator,
    candidates: int = 128,
) -> torch.Tensor:
    """Up to ``count`` correspondence triples, each pairwise distance-compatible.

    Each seed is drawn uniformly; its second point is the first compatible one of ``candidates``
    random correspondences, its third the next of them compatible with both. A random candidate
    set keeps the share of correct points among the compatible ones what it is over all K, at
    O(count x candidates) instead of O(count x K).

    Args:
        src, dst: (K, 3) float corresponded source and destination points, mm, one device.
        count: seeds to draw; seeds without two compatible partners are dropped.
        tolerance_mm: largest change of a pairwise distance between source and destination.
        min_edge_mm: shortest edge: near-coincident points give ill-conditioned rotations.
        generator: seeded, on the points' device.
        candidates: random correspondences each seed's partners are chosen from.

    Returns:
        (T, 3) int64 indices into the correspondences, T <= count.
    """
    if src.ndim != 2 or src.shape[1] != 3 or src.shape != dst.shape:
        raise ValueError(f"src and dst must both be (K, 3), got {tuple(src.shape)} and {tuple(dst.shape)}")
    if candidates < 2:
        raise ValueError(f"candidates must be >= 2, got {candidates}")
    k, device = src.shape[0], src.device
    src_planes, dst_planes = src.t().contiguous(), dst.t().contiguous()
    # int32 indices: drawing them costs ~40 % less than int64 on the CPU.
    first = torch.randint(0, k, (count,), generator=generator, device=device, dtype=torch.int32)
    cand = torch.randint(0, k, (count, candidates), generator=generator, device=device, dtype=torch.int32)
    flat = cand.flatten()
    cand_src = src_planes.index_select(1, flat).view(3, count, candidates)
    cand_dst = dst_planes.index_select(1, flat).view(3, count, candidates)
    with_first = _compatible(src_planes, dst_planes, first, cand_src, cand_dst, tolerance_mm, min_edge_mm)
    col = _first(with_first)
    second = cand.gather(1, col.unsqueeze(1)).squeeze(1)
    # The second point is compatible with itself only if min_edge_mm is 0, so it is not redrawn;
    # the candidates before it are not compatible with the first, so the third is a fresh draw.
    with_both = with_first & _compatible(src_planes, dst_planes, second, cand_src, cand_dst, tolerance_mm, min_edge_mm)
    col = _first(with_both)
    third = cand.gather(1, col.unsqueeze(1)).squeeze(1)
    alive = with_both.any(1)
    return torch.stack([first, second, third], dim=1)[alive].long()
