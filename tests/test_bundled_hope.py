"""The second bundled model, `hope@production` (the four textured HOPE objects, onboarded at the
`standard` budget), by its properties: it verifies, it is calibrated, its recorded held-out
metrics meet the goals it was shipped on, and on frames rendered fresh (a seed no split used,
half of the objects turned at random) it finds the objects in their boxes, label side included.
"""

from __future__ import annotations

import numpy as np
import pytest

from fcgf6d.estimator import PoseEstimator
from fcgf6d.objects import load_catalogue
from model_store import ModelStore, default_root
from paths import HOPE_MODELS
from pose_checks import solve_boxed_instances
from training.evaluate import load_bundle_from_store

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
    right = [found for frame in frames for found, _ in solve_boxed_instances(bundle, estimator, frame)]
    assert len(right) >= 8
    assert np.mean(right) >= MIN_FOUND, right
