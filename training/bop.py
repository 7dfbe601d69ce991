"""Reader for BOP dataset splits (LM-O / YCB-V test, train_pbr, and splits written by training.synth).

A split folder holds ``<scene_id:06d>/`` scene folders with ``scene_camera.json`` (``cam_K``,
``depth_scale``), ``scene_gt.json``, optionally ``scene_gt_info.json``, and the images
``rgb/`` (or ``gray/``) ``<im_id:06d>.png|.jpg``, ``depth/<im_id:06d>.png`` and
``mask_visib/<im_id:06d>_<gt_idx:06d>.png``. The index (JSON files) is read when the split is
opened; images are read only when a frame is loaded, so a torch Dataset can wrap `BopSplit`.

CLI: ``python -m training.bop --split PATH`` prints a summary of the split.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

__all__ = ["BopFormatError", "BopInstance", "BopSample", "BopSplit"]


class BopFormatError(ValueError):
    """A BOP file is missing or malformed; the message names the file."""


@dataclass(frozen=True)
class BopInstance:
    """One annotated object instance of a frame.

    R (3, 3) float64 and t (3,) float64 mm: model -> camera. mask_visib (H, W) bool (None when
    masks were not loaded). gt_index is the instance's position in scene_gt.json (mask file name).
    visib_fract is NaN when the split has no scene_gt_info.json. bbox_visib [x, y, w, h] or None.
    """

    obj_id: int
    R: np.ndarray
    t: np.ndarray
    mask_visib: np.ndarray | None
    visib_fract: float
    gt_index: int = 0
    bbox_visib: list[int] | None = None


@dataclass(frozen=True)
class BopSample:
    """One frame: rgb (H, W, 3) uint8, depth_mm (H, W) float32 (0 = none), K (3, 3) float64.
    distractor_boxes: [x, y, w, h] of the distractor shapes in view (`training.synth` splits
    write them to scene_distractors.json; empty for other splits)."""

    scene_id: int
    im_id: int
    rgb: np.ndarray
    depth_mm: np.ndarray
    K: np.ndarray
    instances: list[BopInstance]
    distractor_boxes: list[list[int]] = field(default_factory=list)


def _load_json(path: Path) -> Any:
    if not path.is_file():
        raise BopFormatError(f"{path}: missing BOP file")
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise BopFormatError(f"{path}: not valid JSON ({exc})") from exc


def _array(entry: dict[str, Any], key: str, shape: tuple[int, ...], path: Path, where: str) -> np.ndarray:
    try:
        return np.asarray(entry[key], dtype=np.float64).reshape(shape)
    except (KeyError, TypeError, ValueError) as exc:
        raise BopFormatError(f"{path}: {where}: '{key}' missing or not {shape} numbers") from exc


def _imread(path: Path, flags: int) -> np.ndarray:
    if not path.is_file():
        raise BopFormatError(f"{path}: missing image")
    image = cv2.imread(str(path), flags)
    if image is None:
        raise BopFormatError(f"{path}: unreadable image")
    return image


@dataclass(frozen=True)
class _Frame:
    scene_id: int
    im_id: int
    K: np.ndarray
    depth_scale: float
    gt: list[dict[str, Any]]  # kept instances: obj_id, R, t, visib_fract, gt_index, bbox_visib
    distractor_boxes: list[list[int]]


class BopSplit:
    """Index of a BOP split; ``split[i]`` loads frame ``i`` as a `BopSample`.

    Args:
        root: the split folder (e.g. ``lmo/test`` or a ``training.synth`` output).
        obj_ids: keep only instances of these objects (default: all).
        min_visib_fract: keep only instances at least this visible (needs scene_gt_info.json).
        keep_empty: keep frames left without instances by the filters.
        load_masks: read mask_visib images (the instance masks are None otherwise).
        scene_ids: read only these scenes.
    """

    def __init__(
        self,
        root: str | Path,
        obj_ids: Sequence[int] | None = None,
        min_visib_fract: float = 0.0,
        keep_empty: bool = False,
        load_masks: bool = True,
        scene_ids: Sequence[int] | None = None,
    ):
        self.root = Path(root)
        if not self.root.is_dir():
            raise BopFormatError(f"{self.root}: split folder not found")
        self.load_masks = load_masks
        wanted = None if obj_ids is None else {int(i) for i in obj_ids}
        scene_dirs = sorted(p for p in self.root.iterdir() if p.is_dir() and p.name.isdigit())
        if scene_ids is not None:
            keep = {int(s) for s in scene_ids}
            scene_dirs = [p for p in scene_dirs if int(p.name) in keep]
        if not scene_dirs:
            raise BopFormatError(f"{self.root}: no scene folders (<scene_id:06d>/) in the split")
        self._frames: list[_Frame] = []
        self._scene_dirs: dict[int, Path] = {}
        for scene_dir in scene_dirs:
            self._index_scene(scene_dir, wanted, min_visib_fract, keep_empty)

    def _index_scene(self, scene_dir: Path, wanted: set[int] | None, min_visib: float, keep_empty: bool) -> None:
        scene_id = int(scene_dir.name)
        self._scene_dirs[scene_id] = scene_dir
        cam_path, gt_path, info_path = (scene_dir / n for n in ("scene_camera.json", "scene_gt.json", "scene_gt_info.json"))
        cams, gts = _load_json(cam_path), _load_json(gt_path)
        infos = _load_json(info_path) if info_path.is_file() else None
        distractor_path = scene_dir / "scene_distractors.json"
        distractors = _load_json(distractor_path) if distractor_path.is_file() else {}
        if infos is None and min_visib > 0:
            raise BopFormatError(f"{info_path}: missing, but min_visib_fract > 0 needs it")
        for key in sorted(gts, key=int):
            if key not in cams:
                raise BopFormatError(f"{cam_path}: no entry for image {key} listed in {gt_path.name}")
            cam = cams[key]
            K = _array(cam, "cam_K", (3, 3), cam_path, f"image {key}")
            depth_scale = float(cam.get("depth_scale", 1.0))
            info = infos.get(key) if infos is not None else None
            if infos is not None and (info is None or len(info) != len(gts[key])):
                raise BopFormatError(f"{info_path}: image {key} does not list the {len(gts[key])} instances of scene_gt.json")
            kept = []
            for idx, entry in enumerate(gts[key]):
                where = f"image {key} instance {idx}"
                if "obj_id" not in entry:
                    raise BopFormatError(f"{gt_path}: {where}: 'obj_id' missing")
                obj_id = int(entry["obj_id"])
                visib = float(info[idx].get("visib_fract", np.nan)) if info is not None else float("nan")
                if (wanted is not None and obj_id not in wanted) or (min_visib > 0 and not visib >= min_visib):
                    continue
                kept.append(
                    {
                        "obj_id": obj_id,
                        "R": _array(entry, "cam_R_m2c", (3, 3), gt_path, where),
                        "t": _array(entry, "cam_t_m2c", (3,), gt_path, where),
                        "visib_fract": visib,
                        "gt_index": idx,
                        "bbox_visib": info[idx].get("bbox_visib") if info is not None else None,
                    }
                )
            if kept or keep_empty:
                boxes = [[int(v) for v in box] for box in distractors.get(key, [])]
                self._frames.append(_Frame(scene_id, int(key), K, depth_scale, kept, boxes))

    def __len__(self) -> int:
        return len(self._frames)

    @property
    def keys(self) -> list[tuple[int, int]]:
        """(scene_id, im_id) of every indexed frame, in load order."""
        return [(f.scene_id, f.im_id) for f in self._frames]

    def object_ids(self) -> list[int]:
        """Sorted ids of the objects with at least one kept instance."""
        return sorted({g["obj_id"] for f in self._frames for g in f.gt})

    def _image_path(self, scene_dir: Path, im_id: int) -> tuple[Path, bool]:
        for folder, gray in (("rgb", False), ("gray", True)):
            for ext in (".png", ".jpg", ".jpeg", ".tif"):
                path = scene_dir / folder / f"{im_id:06d}{ext}"
                if path.is_file():
                    return path, gray
        raise BopFormatError(f"{scene_dir / 'rgb' / f'{im_id:06d}.png'}: missing image (no rgb/ or gray/ png/jpg)")

    def __getitem__(self, index: int) -> BopSample:
        if not -len(self) <= index < len(self):
            raise IndexError(f"frame index {index} out of range for {len(self)} frames")
        frame = self._frames[index]
        scene_dir = self._scene_dirs[frame.scene_id]
        path, gray = self._image_path(scene_dir, frame.im_id)
        image = _imread(path, cv2.IMREAD_GRAYSCALE if gray else cv2.IMREAD_COLOR)
        rgb = np.repeat(image[..., None], 3, axis=2) if gray else cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
        depth_path = scene_dir / "depth" / f"{frame.im_id:06d}.png"
        depth = _imread(depth_path, cv2.IMREAD_ANYDEPTH)
        if depth.ndim != 2 or depth.shape != rgb.shape[:2]:
            raise BopFormatError(f"{depth_path}: depth {depth.shape} does not match the image {rgb.shape[:2]}")
        instances = []
        for g in frame.gt:
            mask = None
            if self.load_masks:
                mask_path = scene_dir / "mask_visib" / f"{frame.im_id:06d}_{g['gt_index']:06d}.png"
                mask = _imread(mask_path, cv2.IMREAD_GRAYSCALE) > 0
                if mask.shape != depth.shape:
                    raise BopFormatError(f"{mask_path}: mask {mask.shape} does not match the depth {depth.shape}")
            instances.append(BopInstance(g["obj_id"], g["R"].copy(), g["t"].copy(), mask, g["visib_fract"], g["gt_index"], g["bbox_visib"]))
        depth_mm = depth.astype(np.float32) * np.float32(frame.depth_scale)
        return BopSample(frame.scene_id, frame.im_id, rgb, depth_mm, frame.K.copy(), instances, [list(b) for b in frame.distractor_boxes])

    def load(self, scene_id: int, im_id: int) -> BopSample:
        """Load a frame by its BOP ids."""
        try:
            index = self.keys.index((int(scene_id), int(im_id)))
        except ValueError:
            raise KeyError(f"no frame scene {scene_id} image {im_id} in {self.root}") from None
        return self[index]

    def __iter__(self) -> Iterator[BopSample]:
        for i in range(len(self)):
            yield self[i]

    def summary(self) -> dict[str, Any]:
        """Counts of the index (no images read): scenes, frames, instances per object, visibility."""
        per_obj = Counter(g["obj_id"] for f in self._frames for g in f.gt)
        visib = np.array([g["visib_fract"] for f in self._frames for g in f.gt], np.float64)
        return {
            "root": str(self.root),
            "scenes": len({f.scene_id for f in self._frames}),
            "frames": len(self),
            "instances": int(sum(per_obj.values())),
            "instances_per_object": {str(k): per_obj[k] for k in sorted(per_obj)},
            "mean_visib_fract": float(np.nanmean(visib)) if visib.size and np.isfinite(visib).any() else None,
        }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m training.bop", description="Summarise a BOP split.")
    p.add_argument("--split", required=True, type=Path)
    p.add_argument("--objects", type=str, default=None, help="comma-separated object ids")
    p.add_argument("--min-visib", type=float, default=0.0)
    p.add_argument("--read", type=int, default=1, help="also load this many frames and report image stats")
    args = p.parse_args(argv)
    objects = [int(x) for x in args.objects.split(",")] if args.objects else None
    split = BopSplit(args.split, obj_ids=objects, min_visib_fract=args.min_visib)
    summary = split.summary()
    for i in range(min(args.read, len(split))):
        s = split[i]
        valid = s.depth_mm[s.depth_mm > 0]
        summary.setdefault("loaded", []).append(
            {
                "scene_id": s.scene_id,
                "im_id": s.im_id,
                "size": list(s.rgb.shape[:2]),
                "depth_valid_fract": round(float(valid.size / s.depth_mm.size), 4),
                "depth_range_mm": [float(valid.min()), float(valid.max())] if valid.size else None,
                "fx": float(s.K[0, 0]),
                "instances": len(s.instances),
            }
        )
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
