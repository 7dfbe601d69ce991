"""Render scenes and write them as a BOP split.

Layout of ``<out>/``::

    manifest.json, camera.json
    <scene_id:06d>/scene_camera.json, scene_gt.json, scene_gt_info.json
    <scene_id:06d>/scene_distractors.json (not BOP: per image the distractors' visible boxes [x, y, w, h])
    <scene_id:06d>/rgb/<im_id:06d>.png, depth/<im_id:06d>.png (uint16 mm, depth_scale 1.0)
    <scene_id:06d>/mask/<im_id:06d>_<inst:06d>.png, mask_visib/<im_id:06d>_<inst:06d>.png

Scene ``s`` draws everything from ``numpy.random.default_rng([seed, s])``, so a split is the
same bytes for the same seed and config whatever the number of workers.
"""

from __future__ import annotations

import json
import multiprocessing as mp
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from fcgf6d.objects import ObjectModel, load_catalogue
from training.synth.config import SynthConfig
from training.synth.layout import sample_layout
from training.synth.render import Frame, SceneRenderer, sample_view

__all__ = ["MANIFEST_NAME", "render_scene", "render_split", "write_scene"]

MANIFEST_NAME = "manifest.json"
FORMAT_VERSION = 1


def render_scene(catalogue: Sequence[ObjectModel], cfg: SynthConfig, seed: int, scene_id: int, nthreads: int = 0) -> Iterator[Frame]:
    """Yield ``cfg.frames_per_scene`` views of one random layout (deterministic in seed, scene_id).

    A view in which fewer than ``cfg.view.min_visible_objects`` instances are >= 10 % visible
    is redrawn (up to ``max_view_attempts`` times; the last draw is kept).
    """
    rng = np.random.default_rng([seed, scene_id])
    layout = sample_layout(catalogue, cfg.layout, rng, reach_mm=cfg.view.distance_mm[1])
    renderer = SceneRenderer(layout, cfg.camera, cfg.depth, shadows=cfg.view.shadows, nthreads=nthreads)
    need = min(cfg.view.min_visible_objects, len(layout.instances))
    for _ in range(cfg.frames_per_scene):
        for _attempt in range(cfg.view.max_view_attempts):
            frame = renderer.render(sample_view(layout, cfg.view, rng), rng, cfg.view.rgb_noise_std)
            if sum(inst.visib_fract >= 0.1 for inst in frame.instances) >= need:
                break
        yield frame


def _floats(a: np.ndarray) -> list[float]:
    return [float(x) for x in np.asarray(a, np.float64).ravel()]


def _dump(path: Path, data: dict[str, Any]) -> None:
    """BOP-style JSON: one line per image id, keys in id order."""
    lines = [f'  "{k}": {json.dumps(v)}' for k, v in data.items()]
    path.write_text("{\n" + ",\n".join(lines) + "\n}\n")


# Fast lossless PNG: the SUB filter with Huffman-only coding writes 3-4x faster than zlib's
# default at a similar size; masks are 1-bit PNGs (read back as 0 / 255).
_PNG_FAST = [
    cv2.IMWRITE_PNG_COMPRESSION,
    1,
    cv2.IMWRITE_PNG_FILTER,
    cv2.IMWRITE_PNG_FILTER_SUB,
    cv2.IMWRITE_PNG_STRATEGY,
    cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY,
]
_PNG_MASK = [cv2.IMWRITE_PNG_BILEVEL, 1]


def _imwrite(path: Path, image: np.ndarray, params: list[int]) -> None:
    if not cv2.imwrite(str(path), image, params):
        raise OSError(f"{path}: could not write image")


def _write_images(scene_dir: Path, im_id: int, frame: Frame) -> None:
    stem = f"{im_id:06d}"
    _imwrite(scene_dir / "rgb" / f"{stem}.png", cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR), _PNG_FAST)
    _imwrite(scene_dir / "depth" / f"{stem}.png", frame.depth_mm, _PNG_FAST)
    for k, inst in enumerate(frame.instances):
        _imwrite(scene_dir / "mask" / f"{stem}_{k:06d}.png", inst.mask.astype(np.uint8) * 255, _PNG_MASK)
        _imwrite(scene_dir / "mask_visib" / f"{stem}_{k:06d}.png", inst.mask_visib.astype(np.uint8) * 255, _PNG_MASK)


def write_scene(scene_dir: Path, frames: Iterator[Frame], on_frame: Callable[[], None] | None = None) -> dict[str, Any]:
    """Write the frames of one scene in BOP layout; returns counts {frames, instances, per_object}.

    PNG encoding (which releases the GIL) runs in a thread while the next frame renders.
    """
    for sub in ("rgb", "depth", "mask", "mask_visib"):
        (scene_dir / sub).mkdir(parents=True, exist_ok=True)
    cams: dict[str, Any] = {}
    gts: dict[str, Any] = {}
    infos: dict[str, Any] = {}
    distractors: dict[str, Any] = {}
    per_object: Counter[int] = Counter()
    n_inst = 0
    with ThreadPoolExecutor(max_workers=1) as pool:
        pending: Future[None] | None = None
        for im_id, frame in enumerate(frames):
            if pending is not None:
                pending.result()  # one frame in flight at most; re-raises write errors
            pending = pool.submit(_write_images, scene_dir, im_id, frame)
            cams[str(im_id)] = {
                "cam_K": _floats(frame.K),
                "depth_scale": 1.0,
                "cam_R_w2c": _floats(frame.R_w2c),
                "cam_t_w2c": _floats(frame.t_w2c),
            }
            gts[str(im_id)] = [
                {"cam_R_m2c": _floats(inst.R_m2c), "cam_t_m2c": _floats(inst.t_m2c), "obj_id": int(inst.obj_id)} for inst in frame.instances
            ]
            infos[str(im_id)] = [
                {
                    "bbox_obj": inst.bbox_obj,
                    "bbox_visib": inst.bbox_visib,
                    "px_count_all": inst.px_count_all,
                    "px_count_valid": inst.px_count_valid,
                    "px_count_visib": inst.px_count_visib,
                    "visib_fract": float(inst.visib_fract),
                }
                for inst in frame.instances
            ]
            distractors[str(im_id)] = [list(box) for box in frame.distractor_boxes]
            per_object.update(int(inst.obj_id) for inst in frame.instances)
            n_inst += len(frame.instances)
            if on_frame is not None:
                on_frame()
        if pending is not None:
            pending.result()
    _dump(scene_dir / "scene_camera.json", cams)
    _dump(scene_dir / "scene_gt.json", gts)
    _dump(scene_dir / "scene_gt_info.json", infos)
    _dump(scene_dir / "scene_distractors.json", distractors)
    return {"frames": len(cams), "instances": n_inst, "per_object": dict(per_object)}


# Worker-process state: the catalogue is loaded once per process.
_WORKER: dict[str, Any] = {}


def _init_worker(models_dir: str, object_ids: list[int] | None, cfg_json: str, seed: int, out: str) -> None:
    _WORKER.update(
        catalogue=load_catalogue(models_dir, object_ids=object_ids), cfg=SynthConfig.model_validate_json(cfg_json), seed=seed, out=Path(out)
    )


def _worker_scene(scene_id: int) -> tuple[int, dict[str, Any]]:
    w = _WORKER
    frames = render_scene(w["catalogue"], w["cfg"], w["seed"], scene_id, nthreads=1)
    return scene_id, write_scene(w["out"] / f"{scene_id:06d}", frames)


def render_split(
    models_dir: str | Path,
    out: str | Path,
    scenes: int,
    seed: int,
    cfg: SynthConfig | None = None,
    object_ids: Sequence[int] | None = None,
    workers: int = 1,
    progress: bool = True,
    desc: str | None = None,
) -> dict[str, Any]:
    """Render ``scenes`` scenes of ``cfg.frames_per_scene`` frames each into the BOP split ``out``.

    ``workers`` > 1 renders scenes in that many processes (each ray-casting single-threaded);
    ``desc`` labels the progress bar.
    Returns the manifest (also written to ``<out>/manifest.json``).
    """
    from tqdm import tqdm

    cfg = cfg or SynthConfig()
    if scenes < 1 or workers < 1:
        raise ValueError(f"scenes and workers must be >= 1, got {scenes}, {workers}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ids = None if object_ids is None else sorted({int(i) for i in object_ids})
    catalogue = load_catalogue(models_dir, object_ids=ids)
    bar = tqdm(total=scenes * cfg.frames_per_scene, unit="frame", disable=not progress, desc=desc)
    stats: dict[int, dict[str, Any]] = {}
    if workers == 1:
        for scene_id in range(scenes):
            frames = render_scene(catalogue, cfg, seed, scene_id)
            stats[scene_id] = write_scene(out / f"{scene_id:06d}", frames, on_frame=lambda: bar.update(1))
    else:
        ctx = mp.get_context("spawn")  # fork after Open3D/OpenMP start-up is unsafe
        init = (str(models_dir), ids, cfg.model_dump_json(), seed, str(out))
        with ctx.Pool(workers, initializer=_init_worker, initargs=init) as pool:
            for scene_id, st in pool.imap_unordered(_worker_scene, range(scenes)):
                stats[scene_id] = st
                bar.update(st["frames"])
    bar.close()
    per_object: Counter[int] = Counter()
    for st in stats.values():
        per_object.update({int(k): v for k, v in st["per_object"].items()})
    manifest = {
        "format": "bop",
        "generator": "training.synth",
        "format_version": FORMAT_VERSION,
        "seed": seed,
        "models_dir": str(models_dir),
        "object_ids": [o.id for o in catalogue],
        "scenes": scenes,
        "frames_per_scene": cfg.frames_per_scene,
        "frames": sum(st["frames"] for st in stats.values()),
        "instances": sum(st["instances"] for st in stats.values()),
        "instances_per_object": {str(k): per_object[k] for k in sorted(per_object)},
        "config": cfg.model_dump(mode="json"),
    }
    (out / MANIFEST_NAME).write_text(json.dumps(manifest, indent=2) + "\n")
    cam = cfg.camera
    (out / "camera.json").write_text(
        json.dumps(
            {"cx": cam.cx, "cy": cam.cy, "depth_scale": 1.0, "fx": cam.fx, "fy": cam.fy, "height": cam.height, "width": cam.width}, indent=2
        )
        + "\n"
    )
    return manifest
