"""Compact pre-processed training samples, so training needs only numpy, torch and OpenCV.

    python -m training.samples --split data/synth_lmo_dev --out data/samples_dev \\
        --models data/lmo/models

Layout of a samples folder:
- `meta.json`: preprocessing parameters and the frame index (per frame its file and, per
  instance, obj_id, visib_fract and the number of points on its visible mask);
- `frames/<scene>_<im>.npz` (allow_pickle=False): `points_mm` (N, 3) float32 hole-filled,
  back-projected scene points (camera frame, mm), `colors` (N, 3) uint8 RGB, `labels` (N,) int16
  instance index from mask_visib (-1 = no instance), `obj_ids` (I,) int32, `R` (I, 3, 3) float32,
  `t` (I, 3) float32 mm, `visib_fract` (I,) float32, `K` (3, 3) float64;
- `objects.npz`: per object `<id>.points` / `<id>.colors` / `<id>.normals` (pool, 3) float32,
  a dense surface pool that every training draw resamples V_O points from;
- `objects.json`: `[{"id", "name", "diameter_mm", "symmetric", "centre_mm"}]`.
"""

from __future__ import annotations

import argparse
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from fcgf6d.geometry import backproject, fill_depth_holes

__all__ = [
    "FORMAT_VERSION",
    "FrameSample",
    "ObjectPool",
    "convert_split",
    "load_frame",
    "load_objects",
    "read_meta",
    "write_frame",
    "write_objects",
]

FORMAT_VERSION = 1
MeasuredDepth = Literal["kept", "smoothed"]


@dataclass(frozen=True)
class FrameSample:
    """One pre-processed frame (see the module docstring for shapes)."""

    points_mm: np.ndarray
    colors: np.ndarray
    labels: np.ndarray
    obj_ids: np.ndarray
    R: np.ndarray
    t: np.ndarray
    visib_fract: np.ndarray
    K: np.ndarray


@dataclass(frozen=True)
class ObjectPool:
    """Dense surface samples of one object model (model frame, mm).

    points_mm / colors / normals: (pool, 3) float32; centre_mm: (3,) bounding-box centre.
    """

    id: int
    name: str
    diameter_mm: float
    symmetric: bool
    centre_mm: np.ndarray
    points_mm: np.ndarray
    colors: np.ndarray
    normals: np.ndarray


def _atomic_savez(path: Path, arrays: dict[str, np.ndarray]) -> None:
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, **arrays)
    os.replace(tmp, path)


def write_frame(path: Path, frame: FrameSample) -> None:
    """Write one frame file (uncompressed npz: loading must be cheap at every training draw)."""
    n = frame.points_mm.shape[0]
    if frame.points_mm.shape != (n, 3) or frame.colors.shape != (n, 3) or frame.labels.shape != (n,):
        raise ValueError(
            f"points {frame.points_mm.shape}, colors {frame.colors.shape} and labels {frame.labels.shape} must be (N, 3), (N, 3), (N,)"
        )
    _atomic_savez(
        path,
        {
            "points_mm": frame.points_mm.astype(np.float32),
            "colors": frame.colors.astype(np.uint8),
            "labels": frame.labels.astype(np.int16),
            "obj_ids": frame.obj_ids.astype(np.int32),
            "R": frame.R.astype(np.float32).reshape(-1, 3, 3),
            "t": frame.t.astype(np.float32).reshape(-1, 3),
            "visib_fract": frame.visib_fract.astype(np.float32),
            "K": np.asarray(frame.K, np.float64),
        },
    )


def load_frame(path: str | Path) -> FrameSample:
    """Read a frame file written by `write_frame`."""
    with np.load(path, allow_pickle=False) as z:
        return FrameSample(**{k: z[k] for k in FrameSample.__dataclass_fields__})


def write_objects(out_dir: Path, pools: list[ObjectPool]) -> None:
    """Write `objects.npz` and `objects.json`."""
    arrays: dict[str, np.ndarray] = {}
    table = []
    for pool in pools:
        arrays[f"{pool.id}.points"] = pool.points_mm.astype(np.float32)
        arrays[f"{pool.id}.colors"] = pool.colors.astype(np.float32)
        arrays[f"{pool.id}.normals"] = pool.normals.astype(np.float32)
        table.append(
            {
                "id": pool.id,
                "name": pool.name,
                "diameter_mm": float(pool.diameter_mm),
                "symmetric": bool(pool.symmetric),
                "centre_mm": [float(v) for v in pool.centre_mm],
            }
        )
    _atomic_savez(out_dir / "objects.npz", arrays)
    (out_dir / "objects.json").write_text(json.dumps(table, indent=1))


def load_objects(samples_dir: str | Path) -> dict[int, ObjectPool]:
    """The surface pools of a samples folder, by object id."""
    samples_dir = Path(samples_dir)
    table = json.loads((samples_dir / "objects.json").read_text())
    pools = {}
    with np.load(samples_dir / "objects.npz", allow_pickle=False) as z:
        for row in table:
            i = int(row["id"])
            pools[i] = ObjectPool(
                id=i,
                name=str(row["name"]),
                diameter_mm=float(row["diameter_mm"]),
                symmetric=bool(row["symmetric"]),
                centre_mm=np.asarray(row["centre_mm"], np.float32),
                points_mm=z[f"{i}.points"],
                colors=z[f"{i}.colors"],
                normals=z[f"{i}.normals"],
            )
    return pools


def read_meta(samples_dir: str | Path) -> dict[str, Any]:
    """`meta.json` of a samples folder, checked for the format version."""
    path = Path(samples_dir) / "meta.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: not a samples folder (run `python -m training.samples` first)")
    meta = json.loads(path.read_text())
    if meta.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{path}: format_version {meta.get('format_version')}, expected {FORMAT_VERSION}")
    return meta


def frame_from_bop(
    sample: Any, hole_filling: bool = True, max_depth_mm: float = 4000.0, measured_depth: MeasuredDepth = "kept"
) -> FrameSample:
    """Pre-process one BOP frame (a `training.bop.BopSample`): hole filling, back-projection and
    a per-point instance label from each instance's visible mask.

    measured_depth: "kept" fills only the pixels without a measurement, as the estimator does for
    checkpoints with that setting; "smoothed" lets the completion move measured pixels too (what
    sample folders before this option held: their points sat 5-20 mm nearer the camera than the
    ground-truth poses put the objects, and occluders spread over the masks' edges).
    """
    depth = np.asarray(sample.depth_mm, np.float32)
    if hole_filling:
        depth = fill_depth_holes(depth, max_depth_mm=max_depth_mm, keep_measured=measured_depth == "kept")
    cloud = backproject(depth, sample.K, 1.0, sample.rgb)
    keep = cloud.points_mm[:, 2] <= max_depth_mm
    points, colors, pixels = cloud.points_mm[keep], cloud.colors[keep], cloud.pixels[keep]
    label_image = np.full(depth.shape, -1, np.int16)
    instances = list(sample.instances)
    for k, inst in enumerate(instances):
        label_image[np.asarray(inst.mask_visib, bool)] = k
    labels = label_image[pixels[:, 0], pixels[:, 1]]
    n_inst = len(instances)
    return FrameSample(
        points_mm=points,
        colors=np.round(colors * 255.0).astype(np.uint8),
        labels=labels,
        obj_ids=np.array([inst.obj_id for inst in instances], np.int32),
        R=np.array([np.asarray(i.R, np.float32).reshape(3, 3) for i in instances], np.float32).reshape(n_inst, 3, 3),
        t=np.array([np.asarray(i.t, np.float32).reshape(3) for i in instances], np.float32).reshape(n_inst, 3),
        visib_fract=np.array([inst.visib_fract for inst in instances], np.float32),
        K=np.asarray(sample.K, np.float64),
    )


def object_pools(models_dir: str | Path, pool_points: int, seed: int) -> list[ObjectPool]:
    """Dense surface pools of every object of a BOP models folder (seeded); names as the
    catalogue gives them (models_info.json `name` fields, else `obj_<id:06d>`): training reads ids."""
    from fcgf6d.objects import load_catalogue, sample_surface

    rng = np.random.default_rng(seed)
    pools = []
    for obj in load_catalogue(models_dir):
        points, colors, normals = sample_surface(obj, pool_points, rng)
        centre = np.asarray(obj.bbox_min_mm, np.float32) + 0.5 * np.asarray(obj.extents_mm, np.float32)
        pools.append(ObjectPool(obj.id, obj.name, float(obj.diameter_mm), bool(obj.symmetric), centre, points, colors, normals))
    return pools


def convert_split(
    split_dir: str | Path,
    out_dir: str | Path,
    models_dir: str | Path,
    pool_points: int = 20_000,
    seed: int = 0,
    hole_filling: bool = True,
    max_depth_mm: float = 4000.0,
    max_frames: int | None = None,
    progress: bool = False,
    measured_depth: MeasuredDepth = "kept",
) -> Path:
    """Convert a BOP split (as read by `training.bop.BopSplit`) into a samples folder.

    Frames already converted are kept (the index is rewritten), so an interrupted conversion
    can be rerun. Returns `out_dir`.
    """
    from training.bop import BopSplit

    out = Path(out_dir)
    if (out / "meta.json").is_file():
        # Resuming keeps the frames written so far: they must have been made the same way.
        before = json.loads((out / "meta.json").read_text())
        made = (before.get("hole_filling"), before.get("measured_depth", "smoothed"))
        if made != (hole_filling, measured_depth):
            raise ValueError(
                f"{out} holds frames made with hole_filling={made[0]}, measured_depth={made[1]!r}; "
                f"asked for hole_filling={hole_filling}, measured_depth={measured_depth!r}: write to a new folder"
            )
    (out / "frames").mkdir(parents=True, exist_ok=True)
    write_objects(out, object_pools(models_dir, pool_points, seed))
    reader = BopSplit(split_dir)
    indices: Any = range(min(len(reader), max_frames or len(reader)))
    if progress:
        from tqdm import tqdm

        indices = tqdm(indices, desc="samples", unit="frame")
    frames = []
    for index in indices:
        sample = reader[index]
        name = f"{int(sample.scene_id):06d}_{int(sample.im_id):06d}.npz"
        path = out / "frames" / name
        if path.is_file():
            frame = load_frame(path)
        else:
            frame = frame_from_bop(sample, hole_filling, max_depth_mm, measured_depth)
            write_frame(path, frame)
        counts = np.bincount(frame.labels[frame.labels >= 0].astype(np.int64), minlength=len(frame.obj_ids))
        frames.append(
            {
                "file": f"frames/{name}",
                "scene_id": int(sample.scene_id),
                "im_id": int(sample.im_id),
                "instances": [
                    {"obj_id": int(o), "visib_fract": float(v), "points": int(c)}
                    for o, v, c in zip(frame.obj_ids, frame.visib_fract, counts, strict=True)
                ],
            }
        )
    meta = {
        "format_version": FORMAT_VERSION,
        "split": str(split_dir),
        "models": str(models_dir),
        "pool_points": pool_points,
        "seed": seed,
        "hole_filling": hole_filling,
        "measured_depth": measured_depth,
        "max_depth_mm": max_depth_mm,
        "frames": frames,
    }
    tmp = out / "meta.json.tmp"
    tmp.write_text(json.dumps(meta, indent=1))
    os.replace(tmp, out / "meta.json")
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m training.samples", description=__doc__.splitlines()[0])
    parser.add_argument("--split", required=True, help="BOP split folder (scene folders inside)")
    parser.add_argument("--out", required=True, help="samples folder to write")
    parser.add_argument("--models", required=True, help="BOP models folder (obj_*.ply, models_info.json)")
    parser.add_argument("--pool-points", type=int, default=20_000, help="surface pool size per object")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--max-depth-mm", type=float, default=4000.0)
    parser.add_argument("--no-hole-filling", action="store_true")
    parser.add_argument(
        "--smoothed-depth", action="store_true", help="let hole filling move measured pixels too (how sample folders were made before)"
    )
    parser.add_argument("--max-frames", type=int, default=None)
    args = parser.parse_args(argv)
    out = convert_split(
        args.split,
        args.out,
        args.models,
        args.pool_points,
        args.seed,
        not args.no_hole_filling,
        args.max_depth_mm,
        args.max_frames,
        progress=True,
        measured_depth="smoothed" if args.smoothed_depth else "kept",
    )
    meta = read_meta(out)
    n_inst = sum(len(f["instances"]) for f in meta["frames"])
    print(f"{out}: {len(meta['frames'])} frames, {n_inst} instances")


if __name__ == "__main__":
    main()
