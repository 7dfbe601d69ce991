"""Pose and feature-matching metrics: ADD, ADD-S, ADD(S)-0.1d, ADD-S AUC, RRE, RTE, FMR.

Poses map model to camera, ``p_cam = R @ p_model + t``, millimetres. A missing estimate
(``R_est`` or ``t_est`` None) has an infinite error, so it counts as a failure everywhere.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any, Literal

import numpy as np
from scipy.spatial import cKDTree

__all__ = [
    "PoseScore",
    "accuracy_per_object",
    "add",
    "add_or_adds",
    "adds",
    "adds_auc",
    "fmr",
    "format_table",
    "inlier_ratio",
    "rre_deg",
    "rte_mm",
    "score_pose",
]


def _points(points_mm: np.ndarray) -> np.ndarray:
    p = np.asarray(points_mm, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0:
        raise ValueError(f"points_mm must be (N, 3) with N > 0, got {p.shape}")
    return p


def _pose(R: np.ndarray, t: np.ndarray, what: str) -> tuple[np.ndarray, np.ndarray]:
    R, t = np.asarray(R, dtype=np.float64), np.asarray(t, dtype=np.float64).reshape(-1)
    if R.shape != (3, 3) or t.shape != (3,):
        raise ValueError(f"{what}: R must be (3, 3) and t (3,), got {R.shape} and {t.shape}")
    return R, t


def _transform(p: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    return np.einsum("ij,nj->ni", R, p) + t  # einsum: BLAS matmul is slow for (N, 3) on few busy cores


def add(points_mm: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray, R_est: np.ndarray | None, t_est: np.ndarray | None) -> float:
    """ADD (mm): mean distance between model points (N, 3) under the true and the estimated pose."""
    if R_est is None or t_est is None:
        return math.inf
    p = _points(points_mm)
    gt, est = _pose(R_gt, t_gt, "ground truth"), _pose(R_est, t_est, "estimate")
    return float(np.linalg.norm(_transform(p, *gt) - _transform(p, *est), axis=1).mean())


def adds(points_mm: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray, R_est: np.ndarray | None, t_est: np.ndarray | None) -> float:
    """ADD-S (mm): mean over true-pose points of the distance to the nearest estimated-pose point."""
    if R_est is None or t_est is None:
        return math.inf
    p = _points(points_mm)
    gt, est = _pose(R_gt, t_gt, "ground truth"), _pose(R_est, t_est, "estimate")
    dist, _ = cKDTree(_transform(p, *est)).query(_transform(p, *gt), k=1)
    return float(np.mean(dist))


def add_or_adds(
    points_mm: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray, R_est: np.ndarray | None, t_est: np.ndarray | None, symmetric: bool
) -> float:
    """ADD(S) (mm): ADD-S for symmetric objects, ADD otherwise."""
    return (adds if symmetric else add)(points_mm, R_gt, t_gt, R_est, t_est)


def accuracy_per_object(
    errors_mm: Mapping[int, Sequence[float]], diameters_mm: Mapping[int, float], fraction: float = 0.1
) -> tuple[dict[int, float], float]:
    """ADD(S)-0.1d: per object the share (in [0, 1]) of errors below ``fraction`` x diameter,
    and their mean over objects (the LM-O convention: per object first, then averaged)."""
    per_object = {}
    for obj_id, errs in errors_mm.items():
        if obj_id not in diameters_mm:
            raise ValueError(f"no diameter for object {obj_id}")
        e = np.asarray(errs, dtype=np.float64)
        if e.size:
            per_object[int(obj_id)] = float(np.mean(e < fraction * float(diameters_mm[obj_id])))
    mean = float(np.mean(list(per_object.values()))) if per_object else 0.0
    return per_object, mean


def adds_auc(errors_mm: Sequence[float], max_threshold_mm: float = 100.0) -> float:
    """Area (in [0, 100]) under the accuracy-vs-threshold curve for thresholds 0..max (mm).

    VOC-style as PoseCNN / PVN3D compute it: errors above the maximum (and missing poses,
    inf) are failures; the sorted errors are the recall axis, the cumulative share of poses the
    precision, closed at (max, last precision). All-perfect poses give 100, all-missing 0.
    """
    d = np.asarray(errors_mm, dtype=np.float64).ravel()
    if d.size == 0:
        raise ValueError("adds_auc needs at least one error")
    if max_threshold_mm <= 0:
        raise ValueError(f"max_threshold_mm must be > 0, got {max_threshold_mm}")
    d = np.where(d > max_threshold_mm, np.inf, d)
    d = np.sort(d)
    acc = np.arange(1, d.size + 1, dtype=np.float64) / d.size
    finite = np.isfinite(d)
    if not finite.any():
        return 0.0
    rec, prec = d[finite], acc[finite]
    mrec = np.concatenate([[0.0], rec, [max_threshold_mm]])
    mpre = np.maximum.accumulate(np.concatenate([[0.0], prec, [prec[-1]]]))
    i = np.flatnonzero(mrec[1:] != mrec[:-1]) + 1
    return float(np.sum((mrec[i] - mrec[i - 1]) * mpre[i]) / max_threshold_mm * 100.0)


def rre_deg(R_gt: np.ndarray, R_est: np.ndarray | None, symmetries: np.ndarray | None = None) -> float:
    """Relative rotation error (degrees): the angle of R_gt^T R_est.

    ``symmetries`` (K, 4, 4) model symmetry transforms (e.g. `fcgf6d.objects.symmetry_transforms`):
    the minimum over the equivalent true rotations R_gt @ S_R.
    """
    if R_est is None:
        return math.inf
    R_gt, R_est = np.asarray(R_gt, np.float64), np.asarray(R_est, np.float64)
    if R_gt.shape != (3, 3) or R_est.shape != (3, 3):
        raise ValueError(f"rotations must be (3, 3), got {R_gt.shape} and {R_est.shape}")
    candidates = R_gt[None] if symmetries is None else np.einsum("ij,kjl->kil", R_gt, np.asarray(symmetries)[:, :3, :3])
    M = np.einsum("kji,jl->kil", candidates, R_est)  # R_cand^T R_est
    cos = (M.trace(axis1=1, axis2=2) - 1.0) / 2.0
    # atan2 of the skew part: arccos alone loses precision near 0 degrees.
    sin = 0.5 * np.linalg.norm(np.stack([M[:, 2, 1] - M[:, 1, 2], M[:, 0, 2] - M[:, 2, 0], M[:, 1, 0] - M[:, 0, 1]], 1), axis=1)
    return float(np.degrees(np.arctan2(sin, cos)).min())


def rte_mm(t_gt: np.ndarray, t_est: np.ndarray | None) -> float:
    """Relative translation error (mm): ||t_gt - t_est||."""
    if t_est is None:
        return math.inf
    return float(np.linalg.norm(np.asarray(t_gt, np.float64).reshape(3) - np.asarray(t_est, np.float64).reshape(3)))


def inlier_ratio(obj_pts_matched: np.ndarray, scene_pts_matched: np.ndarray, R: np.ndarray, t: np.ndarray, tau1_mm: float) -> float:
    """Share of feature matches that are within ``tau1_mm`` after the true pose.

    obj_pts_matched (K, 3) model points and scene_pts_matched (K, 3) camera points, row k of
    each being one match; R, t the ground-truth pose. 0 when there are no matches.
    """
    o, s = np.asarray(obj_pts_matched, np.float64), np.asarray(scene_pts_matched, np.float64)
    if o.ndim != 2 or o.shape[1] != 3 or o.shape != s.shape:
        raise ValueError(f"matched points must both be (K, 3), got {o.shape} and {s.shape}")
    if len(o) == 0:
        return 0.0
    R, t = _pose(R, t, "pose")
    return float(np.mean(np.linalg.norm(_transform(o, R, t) - s, axis=1) < tau1_mm))


def fmr(ratios: Sequence[float], tau2: float = 0.05) -> float:
    """Feature-match recall in [0, 1]: share of cloud pairs whose inlier ratio is at least ``tau2``."""
    r = np.asarray(ratios, dtype=np.float64)
    if r.size == 0:
        raise ValueError("fmr needs at least one inlier ratio")
    return float(np.mean(r >= tau2))


@dataclass(frozen=True)
class PoseScore:
    """All errors of one estimate (mm and degrees; inf when the estimate is missing)."""

    add_mm: float
    adds_mm: float
    add_s_mm: float
    rre_deg: float
    rte_mm: float
    success_01d: bool


def score_pose(
    points_mm: np.ndarray,
    diameter_mm: float,
    symmetric: bool,
    R_gt: np.ndarray,
    t_gt: np.ndarray,
    R_est: np.ndarray | None,
    t_est: np.ndarray | None,
    symmetries: np.ndarray | None = None,
) -> PoseScore:
    """Every pose metric of one estimate; ``symmetries`` (K, 4, 4) make RRE symmetry-aware."""
    a = add(points_mm, R_gt, t_gt, R_est, t_est)
    s = adds(points_mm, R_gt, t_gt, R_est, t_est)
    a_s = s if symmetric else a
    return PoseScore(
        add_mm=a,
        adds_mm=s,
        add_s_mm=a_s,
        rre_deg=rre_deg(R_gt, R_est, symmetries),
        rte_mm=rte_mm(t_gt, t_est),
        success_01d=bool(a_s < 0.1 * diameter_mm),
    )


def _cell(value: Any, floatfmt: str) -> str:
    if isinstance(value, bool) or value is None:
        return "" if value is None else str(value)
    if isinstance(value, (float, np.floating)):
        return format(float(value), floatfmt)
    return str(value)


def format_table(
    rows: Sequence[Mapping[str, Any] | PoseScore],
    fmt: Literal["markdown", "json"] = "markdown",
    columns: Sequence[str] | None = None,
    floatfmt: str = ".2f",
) -> str:
    """Render rows (dicts or `PoseScore`) as a Markdown table or a JSON list.

    Columns default to the keys of all rows in first-seen order; JSON writes inf/NaN as null.
    """
    dicts = [asdict(r) if isinstance(r, PoseScore) else dict(r) for r in rows]
    cols = list(columns) if columns is not None else list(dict.fromkeys(k for d in dicts for k in d))
    if fmt == "json":

        def clean(v: Any) -> Any:
            if isinstance(v, (float, np.floating)):
                return float(v) if math.isfinite(v) else None
            return v.item() if isinstance(v, np.generic) else v

        return json.dumps([{c: clean(d.get(c)) for c in cols} for d in dicts], indent=2)
    if fmt != "markdown":
        raise ValueError(f"fmt must be 'markdown' or 'json', got {fmt!r}")
    lines = ["| " + " | ".join(cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    lines += ["| " + " | ".join(_cell(d.get(c), floatfmt) for c in cols) + " |" for d in dicts]
    return "\n".join(lines)
