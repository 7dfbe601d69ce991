"""CLI: render a synthetic BOP split.

    python -m training.synth --models data/lmo/models --out data/synth_lmo \\
        --scenes 20 --frames-per-scene 25 --seed 0 [--objects 1,5,6] [--workers 2]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from training.synth.config import CameraConfig, SynthConfig
from training.synth.writer import render_split


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m training.synth", description=__doc__.split("\n")[1])
    p.add_argument("--models", required=True, type=Path, help="BOP models/ folder (PLY + models_info.json)")
    p.add_argument("--out", required=True, type=Path, help="output split folder")
    p.add_argument("--scenes", type=int, default=20)
    p.add_argument("--frames-per-scene", type=int, default=None, help="default: the config's (25)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--objects", type=str, default=None, help="comma-separated object ids (default: all)")
    p.add_argument("--workers", type=int, default=1, help="processes rendering scenes in parallel")
    p.add_argument("--config", type=Path, default=None, help="JSON file with a SynthConfig (overrides defaults)")
    p.add_argument("--camera", type=Path, default=None, help="BOP camera.json (default: the LM-O camera)")
    p.add_argument("--size", type=str, default=None, help="WxH: render at another resolution, same field of view")
    p.add_argument("--no-progress", action="store_true")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    data = json.loads(args.config.read_text()) if args.config else {}
    cfg = SynthConfig.model_validate(data)
    update: dict[str, object] = {}
    if args.frames_per_scene is not None:
        update["frames_per_scene"] = args.frames_per_scene
    camera = CameraConfig.from_bop_json(args.camera) if args.camera else cfg.camera
    if args.size:
        w, h = (int(x) for x in args.size.lower().split("x"))
        camera = camera.scaled(w, h)
    update["camera"] = camera
    cfg = SynthConfig.model_validate(
        {**cfg.model_dump(), **{k: v.model_dump() if hasattr(v, "model_dump") else v for k, v in update.items()}}
    )
    objects = [int(x) for x in args.objects.split(",")] if args.objects else None
    start = time.perf_counter()
    manifest = render_split(args.models, args.out, args.scenes, args.seed, cfg, objects, args.workers, progress=not args.no_progress)
    took = time.perf_counter() - start
    print(
        f"wrote {manifest['frames']} frames, {manifest['instances']} instances of objects "
        f"{manifest['object_ids']} to {args.out} in {took:.1f} s ({manifest['frames'] / took:.2f} frames/s)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
