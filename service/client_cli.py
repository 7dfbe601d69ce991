"""CLI of the client: `python -m service.client {estimate,objects,model,ready} --url URL ...`."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from service.client import PoseClient, PoseServiceError, load_intrinsics
from service.overlay import draw_overlay
from service.schemas import EstimateResponse

__all__ = ["format_poses", "main"]


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(header)]
    line = lambda cells: "  ".join(c.rjust(w) if i not in (1,) else c.ljust(w) for i, (c, w) in enumerate(zip(cells, widths)))  # noqa: E731
    return "\n".join([line(header), line(["-" * w for w in widths]), *(line(r) for r in rows)])


def format_poses(result: EstimateResponse) -> str:
    """An aligned table of the poses (t in mm, rotation as angle in degrees about an axis)."""
    rows = []
    for pose in result.poses:
        rvec, _ = cv2.Rodrigues(pose.rotation())
        angle = float(np.linalg.norm(rvec))
        axis = rvec.ravel() / angle if angle > 1e-9 else np.array([0.0, 0.0, 1.0])
        tx, ty, tz = pose.translation()
        rows.append(
            [
                str(pose.object_id),
                pose.object_name,
                str(pose.instance),
                f"{pose.confidence:.3f}",
                str(pose.inliers),
                f"{tx:.1f}",
                f"{ty:.1f}",
                f"{tz:.1f}",
                f"{np.degrees(angle):.1f}",
                "[" + ", ".join(f"{a:+.2f}" for a in axis) + "]",
            ]
        )
    header = ["id", "name", "inst", "conf", "inliers", "tx_mm", "ty_mm", "tz_mm", "rot_deg", "axis"]
    lines = [f"model {result.model.name}@{result.model.version}, image {result.image.width}x{result.image.height}"]
    lines.append(_table(header, rows) if rows else "no poses")
    if result.not_found:
        lines.append(f"not found: {', '.join(map(str, result.not_found))}")
    timings = result.timings_ms.model_dump(exclude_none=True)
    lines.append("timings ms: " + ", ".join(f"{k} {v:.1f}" if isinstance(v, float) else f"{k} {v}" for k, v in timings.items()))
    return "\n".join(lines)


def _objects_arg(text: str | None) -> list[int | str] | None:
    if text is None:
        return None
    return [int(p) if p.strip().lstrip("-").isdigit() else p.strip() for p in text.split(",") if p.strip()]


def _detections_arg(text: str | None) -> list[dict] | None:
    if text is None:
        return None
    return json.loads(Path(text[1:]).read_text() if text.startswith("@") else text)


def _estimate(client: PoseClient, args: argparse.Namespace) -> int:
    result = client.estimate(
        args.rgb,
        args.depth,
        args.intrinsics,
        depth_scale=args.depth_scale,
        objects=_objects_arg(args.objects),
        detections=_detections_arg(args.detections),
        max_instances=args.max_instances,
        min_confidence=args.min_confidence,
        refine=args.refine or None,
    )
    print(result.model_dump_json(indent=1) if args.json else format_poses(result))
    if args.overlay:
        bgr = cv2.imread(str(args.rgb), cv2.IMREAD_COLOR)
        if bgr is None:
            raise SystemExit(f"cannot read {args.rgb} to draw the overlay on")
        K, _ = load_intrinsics(args.intrinsics)
        points = {
            oid: np.asarray(client.object_points(oid, max_points=2000).points_mm, np.float64)
            for oid in sorted({p.object_id for p in result.poses})
        }
        canvas = draw_overlay(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), K, result.poses, points)
        if not cv2.imwrite(str(args.overlay), cv2.cvtColor(canvas, cv2.COLOR_RGB2BGR)):
            raise SystemExit(f"cannot write {args.overlay}")
        print(f"overlay written to {args.overlay}", file=sys.stderr)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m service.client", description="Client of the FCGF6D pose service")
    parser.add_argument("--url", default="http://127.0.0.1:8000", help="service base URL")
    parser.add_argument("--timeout", type=float, default=60.0, help="seconds per request")
    parser.add_argument("--retries", type=int, default=2, help="re-sends of a 503 answer after Retry-After")
    commands = parser.add_subparsers(dest="command", required=True)
    est = commands.add_parser("estimate", help="poses in one RGB-D frame")
    est.add_argument("--rgb", required=True, type=Path, help="PNG or JPEG")
    est.add_argument("--depth", required=True, type=Path, help="16-bit PNG")
    est.add_argument("--intrinsics", required=True, type=Path, help='JSON {"fx","fy","cx","cy"} or {"K"}; BOP camera.json works')
    est.add_argument("--depth-scale", type=float, help="mm per depth unit (default: the file's, else 1)")
    est.add_argument("--objects", help="comma-separated ids or names, e.g. 1,5,can")
    est.add_argument("--detections", help='JSON [{"object_id": 5, "bbox": [x, y, w, h]}] or @file.json')
    est.add_argument("--max-instances", type=int)
    est.add_argument("--min-confidence", type=float)
    est.add_argument("--refine", action="store_true", help="ICP refinement")
    est.add_argument("--overlay", type=Path, help="write the RGB frame with posed outlines here")
    est.add_argument("--json", action="store_true", help="print the JSON answer instead of a table")
    for name, text in (("objects", "the model's catalogue"), ("model", "the loaded model"), ("ready", "exit 0 when ready")):
        commands.add_parser(name, help=text)
    args = parser.parse_args(argv)
    # The CLI is interactive: let the server's Retry-After be honoured a couple of times.
    with PoseClient(args.url, timeout_s=args.timeout, retries=args.retries) as client:
        try:
            if args.command == "estimate":
                return _estimate(client, args)
            if args.command == "objects":
                objs = client.objects().objects
                print(
                    _table(
                        ["id", "name", "diameter_mm", "symmetric", "points"],
                        [[str(o.id), o.name, f"{o.diameter_mm:.1f}", str(o.symmetric), str(o.num_points)] for o in objs],
                    )
                )
                return 0
            if args.command == "model":
                print(client.model().model_dump_json(indent=1))
                return 0
            ready = client.ready()
            print("ready" if ready else "not ready")
            return 0 if ready else 1
        except PoseServiceError as exc:
            print(f"error {exc.status} {exc.code}: {exc.message} (request id {exc.request_id})", file=sys.stderr)
            return 1


if __name__ == "__main__":
    sys.exit(main())
