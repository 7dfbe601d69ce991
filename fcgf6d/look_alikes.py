"""Poses that geometry cannot tell apart, told apart by the object's colours.

A soup can turned about its axis, or a sauce bottle turned back to front, fits the depth as well
as the right pose: only the printed label says which way it faces. The features match on geometry
as much as on colour, so the registration lands on any of these look-alikes (held-out HOPE:
translation within 2 mm, rotation 15-170° off). Two steps fix that:

- `look_alike_turns` (once per object): the rigid turns of the model about its centre, along its
  principal axes, that map its surface onto itself within a share of its diameter.
- `resolve_by_colour` (once per reported pose): the pose and each of its turned look-alikes are
  checked against the image; a look-alike that fits the depth as well and whose colours correlate
  clearly better with the image's replaces the pose.

Colours are compared by the per-channel correlation of their chromaticities (r, g, b over their
sum) over the model points that agree with the measured depth: shading and exposure leave a
chromaticity alone, and a gain and an offset per channel (white balance, another renderer's light)
leave a correlation alone; only the pattern of the label counts. (At the true pose of the calibration
split's 164 look-alike-prone HOPE instances, chromaticity told the truth from every look-alike by
0.1 or more in 92-100 % of them per object, RGB in 85-100 %.)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from fcgf6d.registration.evidence import visible_model_points

__all__ = ["ColourCheck", "colour_correlation", "look_alike_turns", "resolve_by_colour", "turned_pose"]

# Turns are tried in steps of this many degrees about each principal axis, alone and after a half
# turn about another axis (upside down): a pose within half a step of the truth is within ADD's
# 0.1 d for any object whose radius about that axis is under 0.75 d.
TURN_STEP_DEG = 15.0
# Two look-alikes closer than this are one (the one that fits the model better is kept).
DISTINCT_DEG = 10.0
# The turned points whose distances to the surface are averaged: at most this many, evenly spread
# (every bundled object has fewer, 805-1,535; more only refine the mean and cost time).
MAX_TURNED_POINTS = 1600
# Fewer depth-agreeing points than this and a correlation says nothing.
MIN_POINTS = 20


def _rotation_about(axis: np.ndarray, degrees: float) -> np.ndarray:
    return Rotation.from_rotvec(np.deg2rad(degrees) * axis / np.linalg.norm(axis)).as_matrix()


def _principal_frame(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The centroid (3,) of points (N, 3) and their principal axes, (3, 3) columns."""
    centre = points.mean(0)
    return centre, np.linalg.eigh(np.cov((points - centre).T))[1]


def _turn_about(rot: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """(4, 4) the rotation `rot` (3, 3) about the point `centre` (3,)."""
    turn = np.eye(4)
    turn[:3, :3] = rot
    turn[:3, 3] = centre - rot @ centre
    return turn


def look_alike_turns(points_mm: np.ndarray, diameter_mm: float, share: float = 0.03, moved: float = 0.1) -> np.ndarray:
    """(K, 4, 4) float64 model-frame transforms (mm) that geometry cannot tell from the identity
    but ADD can: the mean distance from each turned point to the nearest model point is under
    `share` * `diameter_mm`, while the points move by more than `moved` * `diameter_mm` on
    average. Turns about the points' centroid along their principal axes (`TURN_STEP_DEG`
    steps), alone and composed with a half turn about another principal axis.

    Args:
        points_mm: (N, 3) model surface points, mm; diameter_mm: > 0; share, moved: > 0.
    """
    points = np.asarray(points_mm, np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) < 4:
        raise ValueError(f"points_mm must be (N >= 4, 3), got {points.shape}")
    if diameter_mm <= 0 or share <= 0 or moved <= 0:
        raise ValueError(f"diameter_mm, share and moved must be positive, got {diameter_mm}, {share}, {moved}")
    centre, axes = _principal_frame(points)
    local = points - centre
    steps = np.arange(0.0, 360.0, TURN_STEP_DEG)
    rotations = []
    for i in range(3):
        flips = [np.eye(3)] + [_rotation_about(axes[:, j], 180.0) for j in range(3) if j != i]
        for flip in flips:
            rotations += [_rotation_about(axes[:, i], a) @ flip for a in steps]
    stack = np.stack(rotations)  # (T, 3, 3)
    probe = local[np.unique(np.linspace(0, len(local) - 1, min(len(local), MAX_TURNED_POINTS)).astype(int))]
    turned = np.einsum("tij,nj->tni", stack, probe)  # (T, P, 3)
    displacement = np.linalg.norm(turned - probe, axis=2).mean(1)
    residual = cKDTree(local).query(turned.reshape(-1, 3))[0].reshape(len(stack), -1).mean(1)
    look_alike = (residual < share * diameter_mm) & (displacement > moved * diameter_mm)
    kept: list[np.ndarray] = []
    for n in np.flatnonzero(look_alike)[np.argsort(residual[look_alike], kind="stable")]:
        if all(np.rad2deg(Rotation.from_matrix(stack[n] @ k.T).magnitude()) >= DISTINCT_DEG for k in kept):
            kept.append(stack[n])
    return np.stack([_turn_about(rot, centre) for rot in kept]) if kept else np.zeros((0, 4, 4))


def turned_pose(R: np.ndarray, t: np.ndarray, turn: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The pose (R, t) of the model turned first by the model-frame `turn` (4, 4)."""
    return R @ turn[:3, :3], R @ turn[:3, 3] + t


def colour_correlation(model_colors: np.ndarray, observed: np.ndarray) -> float:
    """Mean over the three channels of the Pearson correlation between model colours (A, 3) and
    the observed colours (A, 3) at the same points, in [-1, 1]; a flat channel counts 0."""
    model = np.asarray(model_colors, np.float64)
    seen = np.asarray(observed, np.float64)
    model = model - model.mean(0)
    seen = seen - seen.mean(0)
    norms = np.linalg.norm(model, axis=0) * np.linalg.norm(seen, axis=0)
    flat = norms < 1e-9
    corr = (model * seen).sum(0) / np.where(flat, 1.0, norms)
    return float(np.where(flat, 0.0, corr).mean())


def _chromaticity(colors: np.ndarray) -> np.ndarray:
    """(A, 3) colours (A, 3) in [0, 1] over their sum: what shading and exposure leave alone."""
    colors = np.asarray(colors, np.float64) + 1.0 / 255.0  # black has a colour too
    return colors / colors.sum(1, keepdims=True)


@dataclass(frozen=True)
class ColourCheck:
    """How one candidate pose looks in the image: its depth-agreeing share of visible points, the
    number of those points and their colour correlation (None with too few points)."""

    agree_share: float
    points: int
    correlation: float | None


def _check(
    points_mm: np.ndarray,
    normals: np.ndarray,
    colors: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    depth_mm: np.ndarray,
    rgb: np.ndarray,
    K: np.ndarray,
    tol_mm: float,
    spacing_mm: float,
) -> ColourCheck:
    visible = visible_model_points(points_mm, normals, R, t, depth_mm, K, tol_mm, spacing_mm)
    if visible is None:
        return ColourCheck(0.0, 0, None)
    index, rows, cols, z, measured = visible
    agree = np.abs(z - measured) <= tol_mm
    n = int(agree.sum())
    if n < MIN_POINTS:
        return ColourCheck(float(agree.mean()), n, None)
    seen = rgb[rows[agree], cols[agree]].astype(np.float64) / 255.0
    correlation = colour_correlation(_chromaticity(colors[index[agree]]), _chromaticity(seen))
    return ColourCheck(float(agree.mean()), n, correlation)


def _fine_turns(points_mm: np.ndarray) -> np.ndarray:
    """(F, 4, 4) model-frame turns of up to one `TURN_STEP_DEG` step about the points' centroid
    along each principal axis: the sweep that puts a coarse pose on the label."""
    centre, axes = _principal_frame(points_mm)
    angles = [a for a in np.linspace(-TURN_STEP_DEG, TURN_STEP_DEG, 7) if a != 0]
    return np.stack([_turn_about(_rotation_about(axes[:, i], a), centre) for i in range(3) for a in angles])


def resolve_by_colour(
    points_mm: np.ndarray,
    normals: np.ndarray,
    colors: np.ndarray,
    turns: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    depth_mm: np.ndarray,
    rgb: np.ndarray,
    K: np.ndarray,
    tol_mm: float,
    spacing_mm: float,
    margin: float,
    agree_slack: float = 0.15,
) -> tuple[np.ndarray, np.ndarray] | None:
    """The turned look-alike of the pose (R, t) that the image says is right, or None to keep it.

    Of the look-alikes whose depth-agreeing share is at most `agree_slack` below the pose's (a
    turned pose has not had the pose's ICP polish), the one whose colours correlate best wins
    when it beats the pose's correlation by at least `margin`; it is then swept finely
    (`_fine_turns`) to sit on the label.

    Args:
        points_mm, normals: (N, 3) model points (mm) and unit normals; colors: (N, 3) in [0, 1].
        turns: (K, 4, 4) `look_alike_turns` of the model.
        R: (3, 3), t: (3,) mm: the pose, model -> camera.
        depth_mm: (H, W) measured depth, mm; rgb: (H, W, 3) uint8; K: (3, 3) intrinsics.
        tol_mm: depth agreement tolerance; spacing_mm: the model points' spacing.
        margin: > 0, in correlation units.
    """
    if len(turns) == 0:
        return None
    args = (depth_mm, rgb, K, tol_mm, spacing_mm)
    current = _check(points_mm, normals, colors, R, t, *args)
    if current.correlation is None:
        return None
    floor = current.agree_share - agree_slack

    def best_of(candidates: list[tuple[np.ndarray, np.ndarray]]) -> tuple[float, tuple[np.ndarray, np.ndarray] | None]:
        best: tuple[float, tuple[np.ndarray, np.ndarray] | None] = (-np.inf, None)
        for pose in candidates:
            check = _check(points_mm, normals, colors, pose[0], pose[1], *args)
            if check.correlation is not None and check.agree_share >= floor and check.correlation > best[0]:
                best = (check.correlation, pose)
        return best

    coarse_corr, coarse = best_of([turned_pose(R, t, turn) for turn in turns])
    if coarse is None or coarse_corr < current.correlation + margin:
        return None  # (sweeping the pose itself finely moved right LM-O can poses off by a degree)
    fine_corr, fine = best_of([turned_pose(*coarse, turn) for turn in _fine_turns(np.asarray(points_mm, np.float64))])
    if fine is not None and fine_corr > coarse_corr:
        coarse = fine
    return coarse
