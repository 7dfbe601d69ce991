"""Preview one frame of a BOP split: RGB | colourised depth | visible masks, side by side.

python -m training.synth.preview --split data/synth_lmo --scene 0 --image 0 --out frame.png [--scale 0.5]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

from training.bop import BopSample, BopSplit

__all__ = ["preview_image"]


def preview_image(sample: BopSample, scale: float = 0.5, depth_range_mm: tuple[float, float] | None = None) -> np.ndarray:
    """(h, 3 w, 3) uint8 RGB strip of the frame; missing depth is black, each instance a hue."""
    rgb = sample.rgb
    depth = sample.depth_mm
    valid = depth > 0
    lo, hi = depth_range_mm or ((np.percentile(depth[valid], 1), np.percentile(depth[valid], 99)) if valid.any() else (0, 1))
    norm = np.clip((depth - lo) / max(hi - lo, 1e-6), 0, 1)
    depth_rgb = cv2.cvtColor(cv2.applyColorMap((norm * 255).astype(np.uint8), cv2.COLORMAP_TURBO), cv2.COLOR_BGR2RGB)
    depth_rgb[~valid] = 0
    masks = (rgb * 0.25).astype(np.uint8)
    for k, inst in enumerate(sample.instances):
        if inst.mask_visib is None:
            continue
        hue = np.uint8([[[int(180 * ((k * 0.618034) % 1.0)), 220, 255]]])
        colour = cv2.cvtColor(hue, cv2.COLOR_HSV2RGB)[0, 0]
        masks[inst.mask_visib] = (0.35 * rgb[inst.mask_visib] + 0.65 * colour).astype(np.uint8)
    strip = np.concatenate([rgb, depth_rgb, masks], axis=1)
    if scale != 1.0:
        strip = cv2.resize(strip, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    return strip


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m training.synth.preview", description=__doc__.split("\n")[0])
    p.add_argument("--split", required=True, type=Path)
    p.add_argument("--scene", type=int, default=0)
    p.add_argument("--image", type=int, default=0)
    p.add_argument("--out", required=True, type=Path)
    p.add_argument("--scale", type=float, default=0.5)
    args = p.parse_args(argv)
    sample = BopSplit(args.split, scene_ids=[args.scene], keep_empty=True).load(args.scene, args.image)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    strip = preview_image(sample, args.scale)
    if not cv2.imwrite(str(args.out), cv2.cvtColor(strip, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 9]):
        raise OSError(f"{args.out}: could not write image")
    print(f"wrote {args.out} ({strip.shape[1]}x{strip.shape[0]}, {args.out.stat().st_size // 1024} KB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
