"""Probe poses: a few recorded answers that a model version must reproduce when it is loaded.

A version's checksums prove that its files are the files published, not that they belong
together: a version whose scene and object networks were swapped (or whose object cache came from
other weights) verifies, loads, runs, and answers nonsense with low confidence. `training.publish`
therefore stores a few probes with each version: small crops of rendered frames, one object and
its box each, with the pose and confidence the version answered at publish time. The service's
warm-up (`service.warmup`) runs them and refuses a version whose answers disagree.

Files of a version: `probes.safetensors` (per probe i: `rgb_i` (H, W, 3) uint8, `depth_i` (H, W)
int32 mm) and `probes.json` (`{"probes": [{"object_id", "bbox", "K", "R", "t", "confidence"}],
"min_agreeing": n}`).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from fcgf6d.frames import Detection, Frame, PoseResult
from fcgf6d.metrics import add_or_adds

__all__ = [
    "AGREE_FRACTION",
    "PROBES_JSON",
    "PROBES_TENSORS",
    "Probe",
    "crop_frame",
    "probe_answer",
    "probe_disagreements",
    "probe_files",
    "read_probes",
]

PROBES_JSON = "probes.json"
PROBES_TENSORS = "probes.safetensors"
# A probe agrees when the answer lies within this fraction of the object's diameter (ADD(S)) of
# the recorded pose: the accuracy criterion itself, so a run-time setting that still finds the
# object (fewer RANSAC iterations, another seed) passes, and a broken network does not.
AGREE_FRACTION = 0.1


@dataclass(frozen=True)
class Probe:
    """frame: a crop of a rendered frame; bbox (x, y, w, h) pixels in it; R (3, 3), t (3,) mm:
    the pose answered at publish time, with its confidence."""

    frame: Frame
    object_id: int
    bbox: tuple[float, float, float, float]
    R: np.ndarray
    t: np.ndarray
    confidence: float


def crop_frame(
    frame: Frame, bbox: tuple[float, float, float, float], margin: float = 0.5
) -> tuple[Frame, tuple[float, float, float, float]]:
    """The part of `frame` around `bbox`, grown by `margin` x its size on each side (intrinsics
    shifted to match), and the box in the crop's pixels."""
    x, y, w, h = bbox
    height, width = frame.depth.shape
    x0, y0 = max(0, int(math.floor(x - margin * w))), max(0, int(math.floor(y - margin * h)))
    x1, y1 = min(width, int(math.ceil(x + w + margin * w))), min(height, int(math.ceil(y + h + margin * h)))
    K = np.asarray(frame.K, np.float64).copy()
    K[0, 2] -= x0
    K[1, 2] -= y0
    cropped = Frame(
        rgb=np.ascontiguousarray(frame.rgb[y0:y1, x0:x1]),
        depth=np.ascontiguousarray(frame.depth[y0:y1, x0:x1]),
        K=K,
        depth_scale=frame.depth_scale,
    )
    return cropped, (x - x0, y - y0, w, h)


def probe_files(probes: list[Probe], min_agreeing: int) -> dict[str, bytes]:
    """The two files of `probes` for a version (see the module docstring)."""
    from safetensors.torch import save

    tensors: dict[str, torch.Tensor] = {}
    entries = []
    for i, probe in enumerate(probes):
        depth_mm = np.round(np.asarray(probe.frame.depth, np.float64) * probe.frame.depth_scale)
        tensors[f"rgb_{i}"] = torch.from_numpy(np.array(probe.frame.rgb, np.uint8, copy=True))  # crops may share a frame
        tensors[f"depth_{i}"] = torch.from_numpy(depth_mm.astype(np.int32))
        entries.append(
            {
                "object_id": int(probe.object_id),
                "bbox": [float(v) for v in probe.bbox],
                "K": np.asarray(probe.frame.K, np.float64).tolist(),
                "R": np.asarray(probe.R, np.float64).tolist(),
                "t": np.asarray(probe.t, np.float64).tolist(),
                "confidence": float(probe.confidence),
            }
        )
    doc = {"probes": entries, "min_agreeing": int(min_agreeing), "agree_fraction": AGREE_FRACTION}
    return {PROBES_TENSORS: save(tensors), PROBES_JSON: json.dumps(doc, indent=1).encode()}


def read_probes(tensors: dict[str, torch.Tensor], doc: dict[str, Any]) -> tuple[list[Probe], int]:
    """(probes, how many must agree) from a version's two probe files.

    Raises:
        ValueError: the files do not fit together.
    """
    probes = []
    for i, entry in enumerate(doc.get("probes", [])):
        if f"rgb_{i}" not in tensors or f"depth_{i}" not in tensors:
            raise ValueError(f"{PROBES_TENSORS} lacks rgb_{i} or depth_{i} for probe {i} of {PROBES_JSON}")
        rgb, depth = tensors[f"rgb_{i}"].numpy(), tensors[f"depth_{i}"].numpy()
        if rgb.ndim != 3 or rgb.shape[2] != 3 or depth.shape != rgb.shape[:2]:
            raise ValueError(f"probe {i}: rgb {tuple(rgb.shape)} and depth {tuple(depth.shape)} do not fit (H, W, 3) / (H, W)")
        frame = Frame(rgb=rgb.astype(np.uint8), depth=np.clip(depth, 0, 65535).astype(np.uint16), K=np.asarray(entry["K"], np.float64))
        probes.append(
            Probe(
                frame=frame,
                object_id=int(entry["object_id"]),
                bbox=tuple(float(v) for v in entry["bbox"]),  # type: ignore[arg-type]
                R=np.asarray(entry["R"], np.float64),
                t=np.asarray(entry["t"], np.float64),
                confidence=float(entry["confidence"]),
            )
        )
    return probes, int(doc.get("min_agreeing", len(probes)))


def probe_answer(estimator: Any, probe: Probe) -> PoseResult | None:
    """The estimator's pose for the probe's object in its box (None: not found)."""
    result = estimator.estimate(
        probe.frame, objects=[probe.object_id], detections=[Detection(probe.object_id, probe.bbox)], max_instances=1
    )
    return next((p for p in result.poses if p.object_id == probe.object_id), None)


def probe_disagreements(estimator: Any, probes: list[Probe]) -> list[str]:
    """One line per probe whose answer is not within `AGREE_FRACTION` of its diameter (ADD(S))
    of the recorded pose, or whose object is not in the estimator's catalogue."""
    problems = []
    for i, probe in enumerate(probes):
        entry = estimator.bundle.objects.get(probe.object_id)
        if entry is None:
            problems.append(f"probe {i}: object {probe.object_id} is not in the catalogue")
            continue
        pose = probe_answer(estimator, probe)
        if pose is None:
            problems.append(f"probe {i} ({entry.name}): no pose (recorded confidence {probe.confidence:.2f})")
            continue
        points = entry.points_mm.detach().cpu().numpy().astype(np.float64)
        error = add_or_adds(points, probe.R, probe.t, np.asarray(pose.R), np.asarray(pose.t), entry.symmetric) / entry.diameter_mm
        if not error <= AGREE_FRACTION:
            problems.append(
                f"probe {i} ({entry.name}): the pose is {error:.2f} diameters from the recorded one "
                f"(confidence {pose.confidence:.2f}, recorded {probe.confidence:.2f})"
            )
    return problems
