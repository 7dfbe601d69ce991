"""Benchmark: how our renders' depth and colour compare with a real sensor's (issue 32).

For the real YCB-V frames in `data/real_ycbv` and for frames of the project's renderer it
measures, per frame:
- missing depth: the share of pixels without depth, overall, at image edges (Canny on the grey
  image, dilated by 2 px: object outlines, where real sensors lose depth), at dark pixels (grey
  < 40) and at bright ones (grey > 235, specular or white);
- depth noise against the largest plane (Open3D RANSAC, 15 mm), as the robust standard deviation
  (1.4826 x MAD) of the residuals of its inliers after a least-squares refit, and the plane's
  median depth (Kinect-like noise grows with depth squared);
- colour: mean brightness and saturation (HSV, 0-1) and white balance (mean R / G, B / G).

    python bench/sensor_stats.py                     # table
    python bench/sensor_stats.py --renders 8 --json sensor.json
    python bench/sensor_stats.py --config training/configs/synth_sensor_real.json   # another sensor model
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from fcgf6d.geometry import backproject  # noqa: E402
from fcgf6d.metrics import format_table  # noqa: E402
from records import record, write_records  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
REAL = REPO / "data" / "real_ycbv"


def frame_stats(rgb: np.ndarray, depth_mm: np.ndarray, K: np.ndarray, seed: int = 0) -> dict[str, float]:
    """The statistics above for one frame: rgb (H, W, 3) uint8, depth_mm (H, W) float32 (0 =
    missing), K (3, 3)."""
    import open3d as o3d

    if rgb.shape[:2] != depth_mm.shape:
        raise ValueError(f"rgb {rgb.shape} and depth {depth_mm.shape} differ in size")
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    missing = depth_mm <= 0
    edges = cv2.dilate(cv2.Canny(grey, 50, 150), np.ones((5, 5), np.uint8)) > 0
    dark, bright = grey < 40, grey > 235

    def share(mask: np.ndarray) -> float:
        return float(missing[mask].mean()) if mask.any() else float("nan")

    cloud = backproject(depth_mm, K, 1.0)
    points = cloud.points_mm[cloud.points_mm[:, 2] < 4000].astype(np.float64)
    o3d.utility.random.seed(seed)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    _, inliers = pcd.segment_plane(distance_threshold=15.0, ransac_n=3, num_iterations=500)
    on_plane = points[np.asarray(inliers)]
    centre = on_plane.mean(0)
    normal = np.linalg.svd(on_plane - centre, full_matrices=False)[2][-1]  # least-squares refit
    residual = (on_plane - centre) @ normal
    noise = 1.4826 * float(np.median(np.abs(residual - np.median(residual))))
    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV).astype(np.float64)
    mean_rgb = rgb.reshape(-1, 3).astype(np.float64).mean(0)
    return {
        "missing": float(missing.mean()),
        "missing_at_edges": share(edges),
        "missing_elsewhere": share(~edges),
        "missing_dark": share(dark),
        "missing_bright": share(bright),
        "plane_noise_mm": noise,
        "plane_depth_mm": float(np.median(on_plane[:, 2])),
        "brightness": float(hsv[..., 2].mean() / 255),
        "saturation": float(hsv[..., 1].mean() / 255),
        "r_over_g": float(mean_rgb[0] / mean_rgb[1]),
        "b_over_g": float(mean_rgb[2] / mean_rgb[1]),
    }


def real_frames() -> list[tuple[str, np.ndarray, np.ndarray, np.ndarray]]:
    """(name, rgb, depth_mm, K) of every frame in `data/real_ycbv` (BOP layout, `training.bop`)."""
    from training.bop import BopSplit

    split = BopSplit(REAL / "test", keep_empty=True, load_masks=False)
    return [(f"real {s.scene_id:06d}/{s.im_id}", s.rgb, s.depth_mm, s.K) for s in (split[i] for i in range(len(split)))]


def rendered_frames(count: int, seed: int, config: Path | None = None) -> list[tuple[str, np.ndarray, np.ndarray, np.ndarray]]:
    """(name, rgb, depth_mm, K) of `count` frames of the project's renderer (LM-O objects), in
    its default training configuration or with a `SynthConfig` JSON file laid over it."""
    import json

    from fcgf6d.objects import LMO_NAMES, load_catalogue
    from training.synth.config import SynthConfig
    from training.synth.writer import render_scene

    catalogue = load_catalogue(REPO / "data" / "lmo" / "models", names=LMO_NAMES)
    cfg = SynthConfig.model_validate({**(json.loads(config.read_text()) if config else {}), "frames_per_scene": 1})
    frames = []
    for scene_id in range(count):
        (frame,) = render_scene(catalogue, cfg, seed, scene_id, nthreads=1)
        frames.append((f"render {seed}/{scene_id}", frame.rgb, frame.depth_mm.astype(np.float32), np.asarray(frame.K, np.float64)))
    return frames


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--renders", type=int, default=6, help="rendered frames to measure")
    parser.add_argument("--seed", type=int, default=7070, help="render seed (no split uses it)")
    parser.add_argument("--config", type=Path, default=None, help="SynthConfig JSON for the renders (default: the training defaults)")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    rows, records = [], []
    groups: dict[str, list[dict[str, float]]] = {"real": [], "render": []}
    for name, rgb, depth, K in real_frames() + rendered_frames(args.renders, args.seed, args.config):
        stats = frame_stats(rgb, depth, K)
        groups[name.split()[0]].append(stats)
        rows.append({"frame": name, **stats})
    for source, values in groups.items():
        finite = {k: [v[k] for v in values if np.isfinite(v[k])] for k in (values[0] if values else {})}
        mean = {k: float(np.mean(vals)) if vals else float("nan") for k, vals in finite.items()}  # nan: no such pixel in any frame
        rows.append({"frame": f"mean of {len(values)} {source}", **mean})
        params = {"source": source, "frames": len(values), "config": str(args.config) if args.config and source == "render" else None}
        records += [record("sensor_stats", params, k, v) for k, v in mean.items() if np.isfinite(v)]
    print(format_table(rows, floatfmt=".3f"))
    if args.json:
        write_records(args.json, records)
    return 0


if __name__ == "__main__":
    sys.exit(main())
