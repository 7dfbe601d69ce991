"""Feature matching on the device: mutual nearest neighbours in L2 feature space, chunked.

The object cloud (M ~ 4,096 points) is matched against the scene cloud (N ~ 50,000 points). A dense
(M, N) float32 distance matrix would take 800 MB, so the distances are computed tile by tile
(``||a||^2 - 2 a.b + ||b||^2`` with one ``addmm`` per tile) and only running minima are kept:
object -> scene over the columns, scene -> object over the rows. The largest temporary is one tile,
whose size is set by ``budget_mb``.
"""

from __future__ import annotations

import math

import torch

__all__ = ["mutual_nearest", "nearest_neighbours"]

_SERIAL_ELEMENTS = 32_768  # torch's CPU grain size: smaller element-wise ops run on one thread


def _check_features(obj_feats: torch.Tensor, scene_feats: torch.Tensor) -> None:
    if obj_feats.ndim != 2 or scene_feats.ndim != 2:
        raise ValueError(
            f"features must be 2-d (M, F) and (N, F), got obj_feats {tuple(obj_feats.shape)} and scene_feats {tuple(scene_feats.shape)}"
        )
    if obj_feats.shape[1] != scene_feats.shape[1]:
        raise ValueError(f"feature widths differ: obj_feats {tuple(obj_feats.shape)}, scene_feats {tuple(scene_feats.shape)}")
    if obj_feats.device != scene_feats.device:
        raise ValueError(f"features are on different devices: {obj_feats.device} and {scene_feats.device}")
    if not obj_feats.is_floating_point() or not scene_feats.is_floating_point():
        raise ValueError("features must be floating point tensors")


def _tile_shape(m: int, n: int, budget_mb: float, element_size: int) -> tuple[int, int]:
    """Rows and columns of a distance tile of at most ``budget_mb`` megabytes (at least 1 x 1)."""
    if budget_mb <= 0:
        raise ValueError(f"budget_mb must be positive, got {budget_mb}")
    elements = max(1, int(budget_mb * 2**20) // element_size)
    cols = max(1, min(n, elements // max(1, m)))
    rows = max(1, min(m, elements // cols))
    return rows, cols


def _distance_tile(a: torch.Tensor, a_sq: torch.Tensor, b: torch.Tensor, b_sq: torch.Tensor, buffer: torch.Tensor) -> torch.Tensor:
    """Squared L2 distances (rows, cols) between ``a`` (rows, F) and ``b`` (cols, F).

    Written into the front of the flat ``buffer`` so that no tile-sized memory is allocated per
    tile (a fresh 64 MB allocation per tile costs more than the matrix product on the CPU).
    Values may be slightly negative from rounding; only their order is used before the final sqrt.
    """
    rows, cols = a.shape[0], b.shape[0]
    tile = buffer[: rows * cols].view(rows, cols)
    torch.addmm(b_sq.unsqueeze(0), a, b.t(), beta=1.0, alpha=-2.0, out=tile)
    return tile.add_(a_sq.unsqueeze(1))


def _row_min(tile: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Minimum (rows,) and its first index (rows,) of every row of a tile.

    ``min(dim=1)`` opens a parallel region whatever the size on the CPU, which costs ~13 ms on a
    busy machine; below torch's grain size ``amin`` + ``argmin`` stay on the calling thread (both
    return the first minimum, so ties resolve the same way).
    """
    if tile.device.type == "cpu" and tile.numel() < _SERIAL_ELEMENTS:
        return tile.amin(dim=1), tile.argmin(dim=1)
    return tile.min(dim=1)


def nearest_neighbours(
    query: torch.Tensor, reference: torch.Tensor, k: int = 1, budget_mb: float = 64.0
) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``k`` nearest reference rows of every query row in L2 feature space.

    Args:
        query: (M, F) float features.
        reference: (N, F) float features, same device and width.
        k: neighbours per query row, 1 <= k <= N.
        budget_mb: largest distance tile in megabytes.

    Returns:
        distances: (M, k) L2 distances, ascending along each row.
        indices: (M, k) int64 indices into ``reference``.
    """
    _check_features(query, reference)
    m, n = query.shape[0], reference.shape[0]
    if not 1 <= k <= max(n, 1) or n == 0:
        raise ValueError(f"k must lie in [1, N={n}], got {k}")
    device = query.device
    dtype = torch.promote_types(query.dtype, reference.dtype)
    query, reference = query.to(dtype), reference.to(dtype)
    q_sq = (query * query).sum(1)
    r_sq = (reference * reference).sum(1)
    rows, cols = _tile_shape(m, n, budget_mb, query.element_size())
    buffer = torch.empty(rows * cols, dtype=dtype, device=device)
    best_d = torch.full((m, k), math.inf, dtype=dtype, device=device)
    best_i = torch.zeros((m, k), dtype=torch.int64, device=device)
    for r0 in range(0, m, rows):
        r1 = min(m, r0 + rows)
        run_d, run_i = best_d[r0:r1], best_i[r0:r1]
        for c0 in range(0, n, cols):
            c1 = min(n, c0 + cols)
            tile = _distance_tile(query[r0:r1], q_sq[r0:r1], reference[c0:c1], r_sq[c0:c1], buffer)
            tile_d, tile_i = torch.topk(tile, min(k, c1 - c0), dim=1, largest=False, sorted=True)
            # Running best first and a stable sort: equal distances keep the lower index.
            cand_d = torch.cat([run_d, tile_d], dim=1)
            cand_i = torch.cat([run_i, tile_i + c0], dim=1)
            order = torch.sort(cand_d, dim=1, stable=True).indices[:, :k]
            run_d = torch.gather(cand_d, 1, order)
            run_i = torch.gather(cand_i, 1, order)
        best_d[r0:r1], best_i[r0:r1] = run_d, run_i
    return best_d.clamp_(min=0.0).sqrt_(), best_i


def mutual_nearest(
    obj_feats: torch.Tensor,
    scene_feats: torch.Tensor,
    budget_mb: float = 64.0,
    top_k: int = 1,
) -> torch.Tensor:
    """Feature correspondences between object points and scene points, on the tensors' device.

    With ``top_k == 1`` a pair (i, j) is kept when scene point j is the nearest of object point i
    and object point i is the nearest of scene point j (mutual nearest neighbours). With
    ``top_k > 1`` every object point keeps its ``top_k`` nearest scene points, mutual or not: more
    candidate pairs (and more outliers) for RANSAC to choose from.

    Args:
        obj_feats: (M, F) float object-point features.
        scene_feats: (N, F) float scene-point features, same device and width.
        budget_mb: largest distance tile in megabytes; e.g. 4,096 x 50,000 at 64 MB is done in
            five tiles of 4,096 x 4,096 float32 instead of one 800 MB matrix.
        top_k: 1 for mutual matching, k > 1 for the k nearest scene points of every object point.

    Returns:
        pairs: (K, 2) int64 ``(object index, scene index)``, sorted by object index (then by
        distance rank for ``top_k > 1``). Empty (0, 2) when either cloud is empty.
    """
    _check_features(obj_feats, scene_feats)
    if top_k < 1:
        raise ValueError(f"top_k must be >= 1, got {top_k}")
    m, n = obj_feats.shape[0], scene_feats.shape[0]
    device = obj_feats.device
    if m == 0 or n == 0:
        return torch.zeros((0, 2), dtype=torch.int64, device=device)
    if top_k > 1:
        k = min(top_k, n)
        _, idx = nearest_neighbours(obj_feats, scene_feats, k=k, budget_mb=budget_mb)
        obj_idx = torch.arange(m, device=device).repeat_interleave(k)
        return torch.stack([obj_idx, idx.reshape(-1)], dim=1)

    dtype = torch.promote_types(obj_feats.dtype, scene_feats.dtype)
    a, b = obj_feats.to(dtype), scene_feats.to(dtype)
    a_sq, b_sq = (a * a).sum(1), (b * b).sum(1)
    rows, cols = _tile_shape(m, n, budget_mb, a.element_size())
    buffer = torch.empty(rows * cols, dtype=dtype, device=device)
    obj_best_d = torch.full((m,), math.inf, dtype=dtype, device=device)
    obj_best_i = torch.zeros((m,), dtype=torch.int64, device=device)
    scene_best_d = torch.full((n,), math.inf, dtype=dtype, device=device)
    for c0 in range(0, n, cols):
        c1 = min(n, c0 + cols)
        for r0 in range(0, m, rows):
            r1 = min(m, r0 + rows)
            tile = _distance_tile(a[r0:r1], a_sq[r0:r1], b[c0:c1], b_sq[c0:c1], buffer)
            # min returns the first minimum and we update on a strict improvement only, so the
            # lowest index wins among equal distances whatever the tiling.
            row_d, row_i = _row_min(tile)
            better = row_d < obj_best_d[r0:r1]
            obj_best_d[r0:r1] = torch.where(better, row_d, obj_best_d[r0:r1])
            obj_best_i[r0:r1] = torch.where(better, row_i + c0, obj_best_i[r0:r1])
            # Column minima as values only: an argmin across rows is ~20x slower than amin on
            # the CPU, and the values suffice for the mutual test below.
            torch.minimum(scene_best_d[c0:c1], tile.amin(dim=0), out=scene_best_d[c0:c1])
    # (i, j = nn(i)) is mutual when d(i, j) is also the minimum of column j. Both numbers are the
    # same tile element, so exact equality is the right test.
    obj_idx = torch.arange(m, device=device)
    candidate = obj_best_d == scene_best_d[obj_best_i]
    obj_idx, scene_idx = obj_idx[candidate], obj_best_i[candidate]
    # On exact ties several objects can share the minimum of one column: keep the lowest index.
    first = torch.full((n,), m, dtype=torch.int64, device=device)
    first.scatter_reduce_(0, scene_idx, obj_idx, reduce="amin")
    keep = first[scene_idx] == obj_idx
    return torch.stack([obj_idx[keep], scene_idx[keep]], dim=1)
