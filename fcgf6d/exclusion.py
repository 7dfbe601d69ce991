"""Scene exclusion: two objects cannot both be the same measured surface.

Searched without boxes, every object is posed on its own, so a grey-ish object's best crop can
land on another grey object (on the third tune split glue's first proposal lies on the can in 35
of 63 frames) and its wrong pose there agrees with the depth well enough to win, or to stop the
search. Each scene point belongs to one object at most: this module decides which.

A pose's support is the set of image cells (`cell_px` squares) where its visible model points
agree with the measured depth (`support_cells`). The chosen poses of two objects conflict when
more than `share` of the smaller support is shared and one of them reaches `confidence`. The one
that reaches it wins; when both do, the one with the larger support (it explains the shared
surface and more of the frame). The loser's pose is excluded and its object is represented by its
next most confident candidate, until no two chosen poses conflict (`excluded_candidates`). An
object in front of another does not conflict: its surface is nearer than the other's model there.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence

import numpy as np

from fcgf6d.registration.evidence import visible_model_points

__all__ = ["excluded_candidates", "support_cells"]


def support_cells(
    points_mm: np.ndarray,
    normals: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    depth_mm: np.ndarray,
    K: np.ndarray,
    tol_mm: float,
    spacing_mm: float | None = None,
    cell_px: int = 4,
) -> np.ndarray:
    """The image cells where the posed model's visible surface agrees with the measured depth.

    Args:
        points_mm: (N, 3) model points, mm; normals: (N, 3) their unit normals.
        R: (3, 3), t: (3,) mm: model -> camera.
        depth_mm: (H, W) measured depth, mm (0: none); K: (3, 3) intrinsics.
        tol_mm: depth agreement tolerance, mm; spacing_mm: `point_spacing_mm(points_mm)` if known.
        cell_px: cell side, pixels (model points are sparser than pixels: cells make two poses of
            the same surface share cells rather than interleave pixels).

    Returns:
        (S,) int64 sorted unique cell ids (row // cell_px * columns + col // cell_px).
    """
    if cell_px < 1:
        raise ValueError(f"cell_px must be >= 1, got {cell_px}")
    visible = visible_model_points(points_mm, normals, R, t, depth_mm, K, tol_mm, spacing_mm)
    if visible is None:
        return np.zeros(0, np.int64)
    _, rows, cols, z, measured = visible
    agree = np.abs(z - measured) <= tol_mm
    columns = -(-np.asarray(depth_mm).shape[1] // cell_px)
    return np.unique((rows[agree] // cell_px).astype(np.int64) * columns + cols[agree] // cell_px)


def _shared(a: np.ndarray, b: np.ndarray) -> float:
    """Share of the smaller of two sorted unique cell sets found in the other (0 when one is empty)."""
    smaller = min(len(a), len(b))
    return len(np.intersect1d(a, b, assume_unique=True)) / smaller if smaller else 0.0


def excluded_candidates(
    candidates: Mapping[int, Sequence[float]],
    support: Callable[[int, int], np.ndarray],
    share: float,
    confidence: float,
) -> dict[int, set[int]]:
    """Which candidates scene exclusion removes (see the module doc).

    Args:
        candidates: {object key: its candidates' confidences} (any order; index = candidate).
        support: (object key, candidate index) -> its `support_cells`; called lazily, at most once
            per candidate that is ever chosen.
        share: a conflict shares more than this part of the smaller support, in (0, 1].
        confidence: a conflict needs one of the two to reach this.

    Returns:
        {object key: indices of its excluded candidates} (every key of `candidates`).
    """
    if not 0 < share <= 1:
        raise ValueError(f"share must be in (0, 1], got {share}")
    # Most confident first (a stable sort: ties keep their order).
    order = {key: sorted(range(len(c)), key=c.__getitem__, reverse=True) for key, c in candidates.items()}
    position = dict.fromkeys(order, 0)
    cells: dict[tuple[int, int], np.ndarray] = {}

    def cells_of(key: int, index: int) -> np.ndarray:
        if (key, index) not in cells:
            cells[(key, index)] = support(key, index)
        return cells[(key, index)]

    keys = sorted(order)
    while True:
        chosen = [(key, order[key][position[key]]) for key in keys if position[key] < len(order[key])]
        loser = None
        for n, (a, ia) in enumerate(chosen):
            for b, ib in chosen[n + 1 :]:
                conf_a, conf_b = candidates[a][ia], candidates[b][ib]
                if max(conf_a, conf_b) < confidence or _shared(cells_of(a, ia), cells_of(b, ib)) <= share:
                    continue
                if (conf_a >= confidence) != (conf_b >= confidence):
                    loser = a if conf_a < confidence else b
                else:  # both reach it: the larger support explains the shared surface and more
                    loser = a if len(cells_of(a, ia)) < len(cells_of(b, ib)) else b
                break
            if loser is not None:
                break
        if loser is None:
            return {key: set(order[key][: position[key]]) for key in keys}
        position[loser] += 1
