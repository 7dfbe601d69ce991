"""Torch datasets of (scene, object instance) training pairs drawn from a samples folder.

Every draw samples afresh: V_O object points from the object's surface pool (colour-jittered),
the scene's voxels (optionally cropped around the object: the detection-prior setting), random
erasing around a point on the object, and the positives mined after erasing. A draw is keyed by
`DrawKey(index, epoch, step)` and its generator is seeded by (seed, index, epoch), so the data
stream is the same for any number of workers and after a resume.

Preprocessing matches the service (`fcgf6d.estimator.PoseEstimator.prepare` and
`training.publish.build_object_cache`): the scene is voxelised first and then V_S voxels are
sampled; the object samples V_O pool points and then voxelises.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
from torch.utils.data import Dataset, DistributedSampler, Sampler

from fcgf6d.geometry import random_rotation, rotation_about, sample_indices, transform_points, voxelize
from training.augment import color_jitter, erase_around, erasing_centre
from training.config import TrainConfig
from training.mining import cloud_diameter, mine_positives, safety_radii
from training.samples import FrameSample, ObjectPool, load_frame, load_objects, read_meta

__all__ = ["DrawKey", "InfiniteDrawSampler", "PairDataset", "PairSample", "make_pair"]


class DrawKey(NamedTuple):
    """Which pair to draw (index), and which draw of it (epoch) at which training step."""

    index: int
    epoch: int = 0
    step: int = 0


@dataclass
class PairSample:
    """One training pair (numpy).

    obj_coords: (M, 3) int32 voxel coordinates; obj_feats: (M, C) float32 input features;
    obj_points_mm: (M, 3) float32 voxel points, model frame.
    scene_coords: (N, 3) int32; scene_feats: (N, C) float32; scene_points_mm: (N, 3) float32,
    camera frame; instance_mask: (N,) bool, voxels on this instance's visible mask.
    positives: (P, 2) int64 [object voxel, scene voxel].
    R: (3, 3) float32 and t: (3,) float32 mm, the ground-truth pose.
    """

    obj_coords: np.ndarray
    obj_feats: np.ndarray
    obj_points_mm: np.ndarray
    scene_coords: np.ndarray
    scene_feats: np.ndarray
    scene_points_mm: np.ndarray
    instance_mask: np.ndarray
    positives: np.ndarray
    R: np.ndarray
    t: np.ndarray
    obj_id: int
    diameter_mm: float
    radius_obj_mm: float
    radius_scene_mm: float


def _features(colors: np.ndarray, use_rgb: bool) -> np.ndarray:
    if use_rgb:
        return np.ascontiguousarray(colors, np.float32)
    return np.ones((colors.shape[0], 1), np.float32)


def _in_ball(rng: np.random.Generator, radius: float) -> np.ndarray:
    """A point (3,) drawn uniformly from the ball of `radius` around the origin."""
    direction = rng.normal(size=3)
    return direction / np.linalg.norm(direction) * radius * rng.random() ** (1.0 / 3.0)


def make_pair(
    frame: FrameSample,
    instance: int,
    pool: ObjectPool,
    cfg: TrainConfig,
    rng: np.random.Generator,
    crop_factor: float | None,
    augment: bool = True,
) -> PairSample:
    """Build one training pair from a frame and one of its instances.

    Args:
        crop_factor: keep only scene points within crop_factor x diameter of the object's centre
            (None: the whole scene), moved by up to `augment.crop_jitter` diameters when augmenting.
        augment: apply colour jitter, random erasing, crop jitter, the view roll and the object's
            rotation (as configured); off for validation. A roll or rotation changes the returned
            pose (R, t) to match the turned points.
    """
    d, a, m = cfg.data, cfg.augment, cfg.mining
    R, t = frame.R[instance].astype(np.float64), frame.t[instance].astype(np.float64)
    centre = pool.centre_mm.astype(np.float64) @ R.T + t

    # Object: V_O points of the surface pool, then one random point per voxel.
    chosen = sample_indices(pool.points_mm.shape[0], d.object_points, rng)
    obj_pts, obj_cols = pool.points_mm[chosen], pool.colors[chosen]
    if augment and a.object_rotation_prob > 0 and rng.random() < a.object_rotation_prob:
        # The input turns by Q and the pose by Q^T: the object sits where it did in the scene.
        turn = random_rotation(rng)
        obj_pts = transform_points(obj_pts, turn, np.zeros(3))
        R = R @ turn.T
    if augment and a.color_jitter:
        obj_cols = color_jitter(obj_cols, rng, a.brightness, a.contrast, a.saturation, a.hue)
    vox = voxelize(obj_pts, d.voxel_mm, mode="random", rng=rng)
    obj_pts, obj_cols = obj_pts[vox.representative], obj_cols[vox.representative]

    # Scene: optional crop around the object's centre, voxelise, V_S voxels.
    pts, cols, labels = frame.points_mm, frame.colors, frame.labels
    if crop_factor is not None:
        if augment and a.crop_jitter > 0:
            centre = centre + _in_ball(rng, a.crop_jitter * pool.diameter_mm)
        keep = ((pts - centre.astype(np.float32)) ** 2).sum(1) <= np.float32(crop_factor * pool.diameter_mm) ** 2
        pts, cols, labels = pts[keep], cols[keep], labels[keep]
    if augment and a.view_roll_deg > 0:
        # About the line of sight to the crop's centre; a whole scene rolls about the optical axis.
        axis = centre if crop_factor is not None else np.array([0.0, 0.0, 1.0])
        roll = rotation_about(axis, np.deg2rad(rng.uniform(-a.view_roll_deg, a.view_roll_deg)))
        pts = transform_points(pts, roll, np.zeros(3))
        R, t = roll @ R, roll @ t
    svox = voxelize(pts, d.voxel_mm, mode="random", rng=rng)
    vsel = sample_indices(svox.representative.shape[0], d.scene_points, rng)
    sel = svox.representative[vsel]
    scene_coords = svox.coords[vsel]
    scene_pts, scene_cols, scene_lab = pts[sel], cols[sel], labels[sel]

    obj_cam = transform_points(obj_pts.astype(np.float64), R, t)
    on_instance = scene_lab == instance
    positives = mine_positives(obj_cam, scene_pts, on_instance, m.tau_p_mm, m.max_positives, rng)
    if augment and a.random_erasing and positives.shape[0] and rng.random() < a.erase_prob:
        centre = erasing_centre(positives, scene_pts, rng)
        keep = erase_around(scene_pts, centre, a.erase_radius_mm)
        scene_pts, scene_cols, scene_coords, on_instance = (scene_pts[keep], scene_cols[keep], scene_coords[keep], on_instance[keep])
        positives = mine_positives(obj_cam, scene_pts, on_instance, m.tau_p_mm, m.max_positives, rng)

    scene_diameter = cloud_diameter(scene_pts) if m.safety == "scene" else 0.0
    r_obj, r_scene = safety_radii(m.safety, m.t_scale, pool.diameter_mm, scene_diameter)
    return PairSample(
        obj_coords=vox.coords,
        obj_feats=_features(obj_cols, d.use_rgb),
        obj_points_mm=np.ascontiguousarray(obj_pts, np.float32),
        scene_coords=scene_coords,
        scene_feats=_features(scene_cols.astype(np.float32) / np.float32(255.0), d.use_rgb),
        scene_points_mm=np.ascontiguousarray(scene_pts, np.float32),
        instance_mask=on_instance,
        positives=positives,
        R=R.astype(np.float32),
        t=t.astype(np.float32),
        obj_id=int(pool.id),
        diameter_mm=float(pool.diameter_mm),
        radius_obj_mm=float(r_obj),
        radius_scene_mm=float(r_scene),
    )


class PairDataset(Dataset):
    """(scene, object instance) pairs of one or more samples folders; `dataset[DrawKey(...)]` ->
    PairSample.

    Args:
        samples_dir: a folder written by `training.samples`, or a list of them (their pairs in
            order; the objects' surface pools are the first folder's, and every folder must hold
            the same objects).
        cfg: the training config (data, mining and augmentation sections are used).
        seed: base seed of every draw.
        augment: colour jitter / random erasing as configured (False for validation).
        crop: crop around the object (default `cfg.data.crop`), with the config's crop factor
            (curriculum) at the draw's step.
        cache_frames: frames kept in memory per process.
    """

    def __init__(
        self,
        samples_dir: str | Path | Sequence[str | Path],
        cfg: TrainConfig,
        seed: int,
        augment: bool = True,
        crop: bool | None = None,
        cache_frames: int = 8,
    ) -> None:
        dirs = [Path(samples_dir)] if isinstance(samples_dir, (str, Path)) else [Path(p) for p in samples_dir]
        if not dirs:
            raise ValueError("PairDataset needs at least one samples folder")
        self.dir = dirs[0]
        self.cfg = cfg
        self.seed = int(seed)
        self.augment = augment
        self.crop = cfg.data.crop if crop is None else crop
        self.pools = load_objects(self.dir)
        wanted = set(cfg.data.object_ids) if cfg.data.object_ids is not None else set(self.pools)
        self.files: list[Path] = []
        self.items: list[tuple[int, int]] = []
        for folder in dirs:
            if folder != self.dir:
                _check_same_objects(self.dir, self.pools, folder, load_objects(folder))
            meta = read_meta(folder)
            first = len(self.files)
            self.files += [folder / f["file"] for f in meta["frames"]]
            self.items += [
                (first + fi, k)
                for fi, f in enumerate(meta["frames"])
                for k, inst in enumerate(f["instances"])
                if inst["obj_id"] in wanted
                and inst["obj_id"] in self.pools
                and inst["visib_fract"] >= cfg.data.min_visib_fract
                and inst["points"] >= cfg.data.min_visible_points
            ]
        if not self.items:
            names = ", ".join(str(p) for p in dirs)
            raise ValueError(f"{names}: no instance passes the filters (visib_fract, points, object_ids)")
        self._cache: OrderedDict[int, FrameSample] = OrderedDict()
        self._cache_size = cache_frames

    def __len__(self) -> int:
        return len(self.items)

    def _frame(self, fi: int) -> FrameSample:
        if fi in self._cache:
            self._cache.move_to_end(fi)
            return self._cache[fi]
        frame = load_frame(self.files[fi])
        self._cache[fi] = frame
        if len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return frame

    def __getitem__(self, key: DrawKey | int) -> PairSample:
        key = DrawKey(int(key)) if isinstance(key, (int, np.integer)) else DrawKey(*key)
        if not 0 <= key.index < len(self.items):
            raise IndexError(f"pair index {key.index} out of range (0..{len(self.items) - 1})")
        epoch = key.epoch if self.cfg.augment.resample else 0
        rng = np.random.default_rng([self.seed, key.index, epoch])
        fi, inst = self.items[key.index]
        frame = self._frame(fi)
        pool = self.pools[int(frame.obj_ids[inst])]
        crop = self.cfg.data.crop_factor_at(key.step) if self.crop else None
        return make_pair(frame, inst, pool, self.cfg, rng, crop, augment=self.augment)


def _check_same_objects(first: Path, pools: dict[int, ObjectPool], folder: Path, others: dict[int, ObjectPool]) -> None:
    """Folders trained together must be made from the same models (the first one's pools are used)."""
    mine = {i: round(p.diameter_mm, 3) for i, p in pools.items()}
    theirs = {i: round(p.diameter_mm, 3) for i, p in others.items()}
    if mine != theirs:
        raise ValueError(f"{folder}: its objects (id: diameter mm) {theirs} differ from {first}'s {mine}")


class InfiniteDrawSampler(Sampler[DrawKey]):
    """An endless stream of DrawKeys: epoch after epoch, each shuffled and sharded over the
    ranks by `torch.utils.data.DistributedSampler` (world 1 without DDP).

    Args:
        n_items: dataset length.
        batch_size: pairs per step on this rank (to stamp each key with its step).
        start_step: first step to produce (resume): the stream skips what earlier steps used.
    """

    def __init__(self, n_items: int, batch_size: int, seed: int, rank: int = 0, world_size: int = 1, start_step: int = 0) -> None:
        self.n_items, self.batch_size, self.seed = n_items, batch_size, seed
        self.rank, self.world_size, self.start_step = rank, world_size, start_step

    def __iter__(self) -> Iterator[DrawKey]:
        sampler = DistributedSampler(range(self.n_items), num_replicas=self.world_size, rank=self.rank, shuffle=True, seed=self.seed)
        per_epoch = len(sampler)
        draw = self.start_step * self.batch_size
        epoch, offset = divmod(draw, per_epoch)
        while True:
            sampler.set_epoch(epoch)
            order = list(sampler)
            for index in order[offset:]:
                yield DrawKey(int(index), epoch, draw // self.batch_size)
                draw += 1
            epoch, offset = epoch + 1, 0
