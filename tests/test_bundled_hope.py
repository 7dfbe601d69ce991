"""The second bundled model, `hope@production` (the four textured HOPE objects, onboarded at the
`standard` budget), by its properties: it verifies, it is calibrated, its recorded held-out
metrics meet the goals it was shipped on, and on frames rendered fresh (a seed no split used,
half of the objects turned at random) it finds the objects in their boxes, label side included.
"""

from __future__ import annotations

import numpy as np
import pytest

from fcgf6d.estimator import Detection, Frame, PoseEstimator
from fcgf6d.metrics import add_or_adds
from fcgf6d.objects import load_catalogue
from model_store import ModelStore, default_root
from paths import HOPE_MODELS
from training.evaluate import gt_box, load_bundle_from_store

pytestmark = pytest.mark.model

REF = "hope@production"
FRESH_SEED = 4344  # onboarding: train 1, calibration 2000, held-out 1000 and 1001
NAMES = {1: "alphabet_soup", 2: "bbq_sauce", 11: "ketchup", 16: "mustard"}
MIN_FOUND = 0.7  # share of boxed instances (visib >= 0.5) within 0.1 d; hope@4: 19 of 25


@pytest.fixture(scope="module")
def bundle():
    return load_bundle_from_store(ModelStore(default_root()), REF, "cpu")


def test_hope_verifies_is_calibrated_and_met_its_goals() -> None:
    manifest = ModelStore(default_root()).verify(REF)
    assert manifest["name"] == "hope"
    confidence = manifest["confidence"]
    assert "ranking" in confidence and "colour_agreement" in confidence["ranking"]["model"]["feature_names"]
    negatives = confidence["calibration"]["real_negatives"]
    assert all(negatives[kind]["confident"] == 0 for kind in ("decoy_boxes", "random_boxes", "no_boxes"))
    summary = {prior: metrics["summary"]["ADD(S)-0.1d"] for prior, metrics in manifest["metrics"]["by_prior"].items()}
    assert summary["gt"] >= 0.85 and summary["none"] >= 0.75, summary


def test_hope_names_its_objects(bundle) -> None:
    assert {oid: entry.name for oid, entry in bundle.objects.items()} == NAMES


def test_hope_poses_fresh_frames_in_their_boxes(bundle) -> None:
    from training.synth.config import LayoutConfig, SynthConfig
    from training.synth.writer import render_scene

    catalogue = load_catalogue(HOPE_MODELS, names=NAMES)
    cfg = SynthConfig(frames_per_scene=1, layout=LayoutConfig(free_rotation_prob=0.5))
    frames = [frame for scene_id in range(6) for frame in render_scene(catalogue, cfg, FRESH_SEED, scene_id, nthreads=1)]
    estimator = PoseEstimator(bundle)
    right = []
    for frame in frames:
        instances = [i for i in frame.instances if i.visib_fract >= 0.5]
        for inst in instances:
            box = gt_box(np.asarray(inst.mask_visib))
            result = estimator.estimate(
                Frame(frame.rgb, frame.depth_mm, np.asarray(frame.K), 1.0), detections=[Detection(inst.obj_id, box)], objects=[inst.obj_id]
            )
            if not result.poses:
                right.append(False)
                continue
            entry = bundle.objects[inst.obj_id]
            err = add_or_adds(
                entry.points_mm.numpy().astype(np.float64),
                np.asarray(inst.R_m2c),
                np.asarray(inst.t_m2c),
                result.poses[0].R,
                result.poses[0].t,
                False,
            )
            right.append(bool(err < 0.1 * entry.diameter_mm))
    assert len(right) >= 8
    assert np.mean(right) >= MIN_FOUND, right
