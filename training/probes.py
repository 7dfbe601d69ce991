"""Choosing a version's probe poses at publish time (`fcgf6d.probes` says what they are for).

Frames are rendered from the catalogue with their own seed; each well-visible instance is posed
with its true box by the candidate bundle, and kept as a probe when the pose is right (ADD(S)
within 0.1 d of the truth), confident (at least the calibrated threshold) and reproduced by a
second search with another RANSAC seed, so that the service's warm-up can expect it back.
"""

from __future__ import annotations

import math

import numpy as np

from fcgf6d.bundle import ModelBundle
from fcgf6d.estimator import EstimatorConfig, PoseEstimator
from fcgf6d.metrics import add_or_adds
from fcgf6d.objects import ObjectModel
from fcgf6d.probes import AGREE_FRACTION, Probe, crop_frame, probe_answer

__all__ = ["PROBE_SEED", "choose_probes", "min_agreeing"]

PROBE_SEED = 4040  # render seed of the probe frames; no training, calibration or held-out split uses it
MAX_FRAMES = 6


def choose_probes(bundle: ModelBundle, catalogue: list[ObjectModel], count: int = 3, seed: int = PROBE_SEED) -> list[Probe]:
    """Up to `count` probes of distinct objects (fewer when the bundle poses fewer right).

    Raises:
        ValueError: `count` < 1.
    """
    if count < 1:
        raise ValueError(f"count must be >= 1, got {count}")
    from fcgf6d.estimator import Frame
    from training.synth.config import SynthConfig
    from training.synth.writer import render_scene

    tuned = bundle.manifest.get("estimator") or {}
    first = PoseEstimator(bundle)
    again = PoseEstimator(bundle, EstimatorConfig.model_validate({**tuned, "seed": first.cfg.seed + 1}))
    threshold = first.reported_threshold
    points = {e.id: e.points_mm.cpu().numpy().astype(np.float64) for e in bundle.objects.values()}
    cfg = SynthConfig.model_validate({"frames_per_scene": 1})
    probes: list[Probe] = []
    for scene_id in range(MAX_FRAMES):
        (rendered,) = render_scene(catalogue, cfg, seed, scene_id, nthreads=1)
        frame = Frame(rgb=rendered.rgb, depth=rendered.depth_mm, K=np.asarray(rendered.K, np.float64))
        for inst in sorted(rendered.instances, key=lambda i: -i.visib_fract):
            entry = bundle.objects.get(int(inst.obj_id))
            if entry is None or inst.visib_fract < 0.8 or any(p.object_id == entry.id for p in probes):
                continue
            x, y, w, h = (float(v) for v in inst.bbox_visib)
            crop, box = crop_frame(frame, (x, y, w, h))
            candidate = Probe(crop, entry.id, box, np.eye(3), np.zeros(3), 0.0)
            pose = probe_answer(first, candidate)
            if pose is None or pose.confidence < threshold:
                continue
            error = add_or_adds(points[entry.id], np.asarray(inst.R_m2c), np.asarray(inst.t_m2c), pose.R, pose.t, entry.symmetric)
            if not error <= 0.1 * entry.diameter_mm:
                continue
            repeat = probe_answer(again, candidate)
            agrees = repeat is not None and add_or_adds(points[entry.id], pose.R, pose.t, repeat.R, repeat.t, entry.symmetric) <= (
                AGREE_FRACTION * entry.diameter_mm
            )
            if not agrees:
                continue
            probes.append(Probe(crop, entry.id, box, np.asarray(pose.R), np.asarray(pose.t), float(pose.confidence)))
            if len(probes) == count:
                return probes
    return probes


def min_agreeing(count: int) -> int:
    """Probes that must agree at load: two thirds, rounded up (one unlucky search is not a broken version)."""
    return max(1, math.ceil(2 * count / 3))
