"""Detection-free object proposals: where in a whole frame each catalogue object may be.

The served networks were trained on crops around an object (`preprocess.crop_factor`); their
features do not carry over to the whole frame (`docs/detection_free.md`). So a request without
boxes localises first, cheaply and without a network, then searches crops as for a box:

1. the frame's points are voxelised coarsely (`ProposalConfig.voxel_mm`, mean position and colour);
2. large planes (table, floor, walls) are removed by RANSAC;
3. what is left is split into connected clusters and covered with candidate centres (one per
   cluster and `centre_spacing_mm` grid cell);
4. each object scores each candidate by the colour evidence of the points in a ball of half its
   diameter: the sum over those points of the clipped log-ratio between the object's colour model
   (`object_colour_model`: its chromaticity histogram, half of it spread over warm camera white
   balances) and the frame's (colour and extent in one number: more points that look like the
   object score higher; chromaticity ignores the light's brightness);
5. per object, the best candidates at least half a diameter apart become `Detection`s with a
   centre (behind the seen surface by a quarter diameter, where training centred its crops) and
   the pixel box of the object's sphere there.

Numpy and scipy only: no Open3D, no training.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator
from scipy.ndimage import gaussian_filter
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from fcgf6d.frames import Detection
from fcgf6d.geometry import voxelize
from fcgf6d.registration.appearance import chromaticity

__all__ = [
    "ProposalConfig",
    "chroma_histogram",
    "is_neutral",
    "object_colour_model",
    "object_proposals",
    "proposal_box",
    "remove_planes",
    "sphere_box",
]


class ProposalConfig(BaseModel):
    """Knobs of the geometric proposals (`EstimatorConfig.proposal`)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    voxel_mm: float = Field(8.0, gt=0, description="coarse voxel of the proposal cloud")
    pixel_stride: int = Field(4, ge=1, description="every this many back-projected pixels is voxelised")
    plane_distance_mm: float = Field(8.0, gt=0, description="RANSAC inlier distance of a support plane")
    plane_min_share: float = Field(0.08, gt=0, le=1, description="a plane must hold this share of the points")
    max_planes: int = Field(3, ge=0, le=8)
    plane_iterations: int = Field(300, ge=10)
    cluster_link_mm: float = Field(14.0, gt=0, description="points closer than this join one cluster")
    min_cluster_points: int = Field(20, ge=1)
    centre_spacing_mm: float = Field(35.0, gt=0, description="candidate centres per cluster, this far apart")
    chroma_bins: int = Field(32, ge=4, le=64)
    llr_clip: float = Field(3.0, gt=0, description="|log-ratio| of one point's colour is clipped to this")
    box_radius: float = Field(0.4, gt=0, le=2, description="a proposal's pixel box: its sphere of this many diameters")
    # A camera's white balance moves every chromaticity of a frame; real sensors run warm (red/green
    # 1.23-1.38 over the real YCB-V frames, docs/data.md). An object's colour model keeps
    # 1 - cast_share of its own colours and spreads cast_share over red x blue gains of
    # exp(cast_red_log) x exp(cast_blue_log), `cast_steps` each (docs/benchmarks.md, "White balance in
    # the proposals").
    cast_share: float = Field(0.5, ge=0, le=1, description="share of an object's colour model spread over camera white balances")
    cast_red_log: tuple[float, float] = Field((0.0, 0.35), description="log red gains (low, high) of the spread")
    cast_blue_log: tuple[float, float] = Field((-0.1, 0.1), description="log blue gains (low, high) of the spread")
    cast_steps: int = Field(5, ge=1, le=9, description="gains per channel in the spread")
    seed: int = 0

    @field_validator("cast_red_log", "cast_blue_log")
    @classmethod
    def _ordered(cls, value: tuple[float, float]) -> tuple[float, float]:
        if not value[0] <= value[1] or max(abs(value[0]), abs(value[1])) > 1.0:
            raise ValueError(f"must be (low, high) with low <= high within [-1, 1], got {value}")
        return value


@dataclass(frozen=True)
class Proposal:
    """One object's candidate: its crop centre (3,) mm, the pixel box of its sphere, and its score."""

    centre_mm: np.ndarray
    bbox: tuple[float, float, float, float]
    score: float


def chroma_histogram(colors: np.ndarray, bins: int, smooth: float = 1.0) -> np.ndarray:
    """(bins, bins) float64 density of the chromaticity (r, g) / (r + g + b) of colors (N, 3) in
    [0, 1], Gaussian-smoothed by `smooth` bins, floored so that no colour has zero density."""
    colors = np.asarray(colors, np.float64)
    if colors.ndim != 2 or colors.shape[1] != 3:
        raise ValueError(f"colors must be (N, 3), got {colors.shape}")
    rg = np.clip(chromaticity(colors), 0.0, 1.0 - 1e-9)
    hist, _, _ = np.histogram2d(rg[:, 0], rg[:, 1], bins=bins, range=[[0, 1], [0, 1]])
    hist = gaussian_filter(hist, smooth) + 1e-3 * max(hist.sum(), 1.0) / bins**2
    return hist / hist.sum()


def object_colour_model(colors: np.ndarray, cfg: ProposalConfig) -> np.ndarray:
    """(bins, bins) float64 the chromaticity density the proposals compare a frame's with, for an
    object of colors (N, 3) in [0, 1]: 1 - `cfg.cast_share` of its own colours' histogram and
    `cfg.cast_share` of the mean histogram of those colours under the camera white balances of
    `cfg.cast_red_log` x `cfg.cast_blue_log` (each channel's gain, clipped at 1 as a camera's)."""
    own = chroma_histogram(colors, cfg.chroma_bins)
    if cfg.cast_share == 0.0:
        return own
    colors = np.asarray(colors, np.float64)
    casts = [
        chroma_histogram(np.clip(colors * np.exp([red, 0.0, blue]), 0.0, 1.0), cfg.chroma_bins)
        for red in np.linspace(*cfg.cast_red_log, cfg.cast_steps)
        for blue in np.linspace(*cfg.cast_blue_log, cfg.cast_steps)
    ]
    model = (1.0 - cfg.cast_share) * own + cfg.cast_share * np.mean(casts, axis=0)
    return model / model.sum()


def is_neutral(colors: np.ndarray, spread: float = 0.05) -> bool:
    """Whether colors (N, 3) in [0, 1] are grey-ish: the median distance of their chromaticity
    from grey's (1/3, 1/3) is below `spread`. Colour cannot rank such an object's candidates
    (on LM-O: can, driller, eggbox, glue, 0.005-0.03; the others 0.1-0.27)."""
    return bool(np.median(np.linalg.norm(chromaticity(colors) - 1.0 / 3.0, axis=1)) < spread)


def _chroma_bins(colors: np.ndarray, bins: int) -> np.ndarray:
    """(N, 2) int bin indices of the chromaticities of colors (N, 3)."""
    return (np.clip(chromaticity(colors), 0.0, 1.0 - 1e-9) * bins).astype(np.int64)


def remove_planes(points_mm: np.ndarray, cfg: ProposalConfig, rng: np.random.Generator) -> np.ndarray:
    """(N,) bool: the points of `points_mm` (N, 3) that lie on none of the large planes found.

    Greedy RANSAC: the plane with most inliers within `plane_distance_mm` is removed while it
    holds at least `plane_min_share` of all points, up to `max_planes` planes.
    """
    keep = np.ones(len(points_mm), bool)
    total = len(points_mm)
    for _ in range(cfg.max_planes):
        rest = np.flatnonzero(keep)
        if len(rest) < max(3, cfg.plane_min_share * total):
            break
        pts = points_mm[rest].astype(np.float64)
        triples = pts[rng.integers(0, len(pts), size=(cfg.plane_iterations, 3))]
        normals = np.cross(triples[:, 1] - triples[:, 0], triples[:, 2] - triples[:, 0])
        norm = np.linalg.norm(normals, axis=1)
        ok = norm > 1e-6
        normals, triples = normals[ok] / norm[ok, None], triples[ok]
        if not len(normals):
            break
        offsets = -(normals * triples[:, 0]).sum(1)
        # Score the hypotheses on a subsample: counts are all that is compared.
        probe = pts[rng.choice(len(pts), size=min(len(pts), 4000), replace=False)]
        counts = (np.abs(probe @ normals.T + offsets) < cfg.plane_distance_mm).sum(0)
        best = int(np.argmax(counts))
        on_plane = np.abs(pts @ normals[best] + offsets[best]) < cfg.plane_distance_mm
        if on_plane.sum() < cfg.plane_min_share * total:
            break
        keep[rest[on_plane]] = False
    return keep


def _clusters(points_mm: np.ndarray, link_mm: float) -> np.ndarray:
    """(N,) int cluster label of each point: connected components of the `link_mm` graph."""
    pairs = cKDTree(points_mm).query_pairs(link_mm, output_type="ndarray")
    n = len(points_mm)
    graph = coo_matrix((np.ones(len(pairs), bool), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    return connected_components(graph, directed=False)[1]


def _cell_centres(points_mm: np.ndarray, labels: np.ndarray, spacing_mm: float) -> np.ndarray:
    """(C, 3) candidate centres: the mean of each cluster's points in each `spacing_mm` grid cell,
    snapped to the cluster point nearest that mean (a centre lies on the seen surface)."""
    keys = np.concatenate([labels[:, None], np.floor(points_mm / spacing_mm).astype(np.int64)], axis=1)
    _, cell = np.unique(keys, axis=0, return_inverse=True)
    cell = cell.reshape(-1)
    counts = np.bincount(cell).astype(np.float64)
    means = np.stack([np.bincount(cell, points_mm[:, i]) for i in range(3)], 1) / counts[:, None]
    _, nearest = cKDTree(points_mm).query(means)
    return points_mm[nearest]


def sphere_box(centre_mm: np.ndarray, radius_mm: float, K: np.ndarray, size: tuple[int, int]) -> tuple[float, float, float, float]:
    """(x, y, w, h) pixels: the image box of a sphere (its centre's projection +- its angular
    radius), clipped to an image of `size` (height, width)."""
    z = max(float(centre_mm[2]), radius_mm + 1.0)
    u = K[0, 0] * centre_mm[0] / z + K[0, 2]
    v = K[1, 1] * centre_mm[1] / z + K[1, 2]
    ru, rv = K[0, 0] * radius_mm / z, K[1, 1] * radius_mm / z
    h, w = size
    x0, y0 = max(0.0, u - ru), max(0.0, v - rv)
    x1, y1 = min(float(w), u + ru), min(float(h), v + rv)
    return (x0, y0, max(x1 - x0, 1.0), max(y1 - y0, 1.0))


def proposal_box(
    centre_mm: np.ndarray, diameter_mm: float, K: np.ndarray, size: tuple[int, int], radius: float
) -> tuple[float, float, float, float]:
    """The pixel box of a proposal at `centre_mm` for an object of `diameter_mm`: its sphere of
    `radius` diameters (`ProposalConfig.box_radius`: the object's half-diameter and a margin),
    clipped to an image of `size` (h, w)."""
    return sphere_box(centre_mm, radius * diameter_mm, K, size)


def object_proposals(
    points_mm: np.ndarray,
    colors: np.ndarray,
    K: np.ndarray,
    image_size: tuple[int, int],
    objects: Sequence[tuple[int, float, np.ndarray]],
    per_object: int | Mapping[int, int],
    cfg: ProposalConfig,
) -> dict[int, list[Proposal]]:
    """The `per_object` best candidate regions of each object in one frame, best first.

    Args:
        points_mm: (N, 3) float32 the frame's back-projected points, mm; colors: (N, 3) in [0, 1].
        K: (3, 3) intrinsics; image_size: (height, width) pixels.
        objects: (id, diameter mm, colour model (B, B) from `object_colour_model`) per object.
        per_object: candidates kept per object (>= 1), or {object id: count}.
    Returns:
        {object id: proposals, best first}; an object gets fewer (none) when the frame has fewer
        distinct candidates.
    """
    if points_mm.ndim != 2 or points_mm.shape[1] != 3 or colors.shape != points_mm.shape:
        raise ValueError(f"points_mm and colors must be (N, 3), got {points_mm.shape} and {colors.shape}")
    keep_counts = {obj_id: per_object if isinstance(per_object, int) else per_object[obj_id] for obj_id, _, _ in objects}
    if any(k < 1 for k in keep_counts.values()) or (isinstance(per_object, int) and per_object < 1):
        raise ValueError(f"per_object must be >= 1, got {per_object}")
    empty: dict[int, list[Proposal]] = {obj_id: [] for obj_id, _, _ in objects}
    if len(points_mm) < cfg.min_cluster_points:
        return empty
    rng = np.random.default_rng(cfg.seed)
    # Every `pixel_stride`-th back-projected pixel is plenty at a coarse voxel (and 4x cheaper).
    points_mm, colors = points_mm[:: cfg.pixel_stride], colors[:: cfg.pixel_stride]
    vox = voxelize(points_mm, cfg.voxel_mm, mode="mean")
    counts = np.bincount(vox.inverse, minlength=len(vox.representative)).astype(np.float64)
    coarse = np.stack([np.bincount(vox.inverse, points_mm[:, i], len(counts)) for i in range(3)], 1) / counts[:, None]
    coarse_colors = np.stack([np.bincount(vox.inverse, colors[:, i], len(counts)) for i in range(3)], 1) / counts[:, None]
    frame_hist = chroma_histogram(coarse_colors, cfg.chroma_bins)
    keep = remove_planes(coarse, cfg, rng)
    pts, cols = coarse[keep], coarse_colors[keep]
    if len(pts) < cfg.min_cluster_points:
        return empty
    labels = _clusters(pts, cfg.cluster_link_mm)
    big = np.bincount(labels)[labels] >= cfg.min_cluster_points
    pts, cols, labels = pts[big], cols[big], labels[big]
    if not len(pts):
        return empty
    candidates = _cell_centres(pts, labels, cfg.centre_spacing_mm)
    bins = _chroma_bins(cols, cfg.chroma_bins)
    # Candidate-to-point distances once, up to the largest ball; each object keeps its own radius.
    max_radius = 0.5 * max(d for _, d, _ in objects)
    near = cKDTree(candidates).sparse_distance_matrix(cKDTree(pts), max_radius, output_type="coo_matrix")
    pair_cand, pair_point, pair_dist = near.row, near.col, near.data
    n = len(candidates)
    out: dict[int, list[Proposal]] = {}
    for obj_id, diameter_mm, obj_hist in objects:
        llr = np.clip(np.log(obj_hist[bins[:, 0], bins[:, 1]] / frame_hist[bins[:, 0], bins[:, 1]]), -cfg.llr_clip, cfg.llr_clip)
        radius = 0.5 * diameter_mm
        inside = pair_dist <= radius
        cand, point = pair_cand[inside], pair_point[inside]
        scores = np.bincount(cand, llr[point], minlength=n)
        scores[np.bincount(cand, minlength=n) == 0] = -np.inf
        # One mean-shift step towards the points that look like the object.
        weight = np.maximum(llr[point], 0.0)
        total = np.bincount(cand, weight, minlength=n)
        moved = np.stack([np.bincount(cand, weight * pts[point, i], minlength=n) for i in range(3)], 1)
        shifted = np.where(total[:, None] > 0, moved / np.maximum(total, 1e-12)[:, None], candidates)
        chosen: list[Proposal] = []
        surfaces: list[np.ndarray] = []
        for i in np.argsort(-scores, kind="stable"):
            if not np.isfinite(scores[i]) or len(chosen) == keep_counts[obj_id]:
                break
            surface = shifted[i]
            if any(np.linalg.norm(surface - s) < radius for s in surfaces):
                continue
            surfaces.append(surface)
            # The object's centre lies behind its seen surface, about a quarter diameter deep.
            centre = surface + surface / max(np.linalg.norm(surface), 1e-6) * 0.25 * diameter_mm
            chosen.append(Proposal(centre, proposal_box(centre, diameter_mm, K, image_size, cfg.box_radius), float(scores[i])))
        out[obj_id] = chosen
    return out


def proposal_detections(proposals: dict[int, list[Proposal]], rank: int) -> list[Detection]:
    """The `rank`-th proposal of each object as a `Detection` with its centre (none for objects
    with fewer proposals)."""
    return [Detection(obj_id, p[rank].bbox, centre_mm=p[rank].centre_mm) for obj_id, p in sorted(proposals.items()) if len(p) > rank]
