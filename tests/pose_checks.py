"""Checks of a bundled model on rendered frames that more than one test module makes."""

from __future__ import annotations

import numpy as np

from fcgf6d.estimator import Detection, Frame, PoseEstimator
from fcgf6d.metrics import add_or_adds
from training.evaluate import gt_box


def solve_boxed_instances(bundle, estimator: PoseEstimator, frame) -> list[tuple[bool, float | None]]:
    """(ADD(S) < 0.1 d, confidence; None without a pose) for each instance (visib >= 0.5) of
    `frame`, each solved in its ground-truth visible box."""
    instances = [i for i in frame.instances if i.visib_fract >= 0.5]
    detections = [Detection(inst.obj_id, gt_box(np.asarray(inst.mask_visib))) for inst in instances]
    request = estimator.request(sorted({d.object_id for d in detections}), detections)
    scene = estimator.prepare(Frame(frame.rgb, frame.depth_mm, np.asarray(frame.K), 1.0), request)
    feats = estimator.scene_features([scene])[0]
    results = []
    for inst, det in zip(instances, detections):
        poses, _, _ = estimator.solve(scene, feats, request.part([inst.obj_id], [det]))
        if not poses:
            results.append((False, None))
            continue
        entry = bundle.objects[inst.obj_id]
        err = add_or_adds(
            entry.points_mm.numpy().astype(np.float64),
            np.asarray(inst.R_m2c),
            np.asarray(inst.t_m2c),
            poses[0].R,
            poses[0].t,
            entry.symmetric,
        )
        results.append((bool(err < 0.1 * entry.diameter_mm), poses[0].confidence))
    return results
