"""Confidence calibration (training.calibrate) with the bundled production model on a fresh render."""

from __future__ import annotations

import numpy as np
import pytest

from fcgf6d.estimator import EstimatorConfig, Frame, PoseEstimator
from fcgf6d.registration import FEATURE_NAMES, FEATURE_SIGNS, ConfidenceModel
from fcgf6d.registration.outline import NO_EVIDENCE
from model_store import ModelStore, default_root
from training.bop import BopSplit
from training.calibrate import SAMPLE_KINDS, calibrate, collect_samples, score_samples
from training.evaluate import load_bundle_from_store

pytestmark = [pytest.mark.model, pytest.mark.slow]

BOXED = ("true_box", "confused_box", "clutter_box")


@pytest.fixture(scope="module")
def production():
    return PoseEstimator(load_bundle_from_store(ModelStore(default_root()), "lmo@production", "cpu"))


@pytest.fixture(scope="module")
def boxed_samples(production, one_frame_split):
    return collect_samples(production, one_frame_split, seed=3, kinds=BOXED)


def test_samples_are_reproducible_from_their_seed(production, one_frame_split, boxed_samples) -> None:
    again = collect_samples(production, one_frame_split, seed=3, kinds=BOXED)
    assert [(s.kind, s.right) for s in again] == [(s.kind, s.right) for s in boxed_samples]
    np.testing.assert_allclose([s.features for s in again], [s.features for s in boxed_samples])
    assert {s.kind for s in boxed_samples} <= set(BOXED) and all(len(s.features) == len(FEATURE_NAMES) for s in boxed_samples)


def test_samples_hold_every_feature_while_the_service_computes_only_its_models(production, one_frame_split, boxed_samples) -> None:
    """The outline check runs for calibration whatever the served model scores; the service runs
    it only when its confidence model names it (else the feature holds its no-evidence 0.5)."""
    column = FEATURE_NAMES.index("outline_continuity")
    assert any(s.features[column] != NO_EVIDENCE for s in boxed_samples)
    sample = BopSplit(one_frame_split)[0]
    poses = production.estimate(Frame(rgb=sample.rgb, depth=sample.depth_mm, K=sample.K, depth_scale=1.0)).poses
    assert poses
    if "outline_continuity" in production.confidence_model.feature_names:
        assert any(p.evidence[column] != NO_EVIDENCE for p in poses)
    else:
        assert all(p.evidence[column] == NO_EVIDENCE for p in poses)


def test_decoy_boxes_score_below_the_threshold_and_true_boxes_above(production, boxed_samples) -> None:
    threshold = production.reported_threshold
    scores = production.confidence_model.predict(np.array([s.features for s in boxed_samples]))
    decoys = [p for s, p in zip(boxed_samples, scores) if s.kind in ("confused_box", "clutter_box") and not s.right]
    right = [p for s, p in zip(boxed_samples, scores) if s.kind == "true_box" and s.right]
    assert decoys and right
    assert np.mean(np.array(decoys) < threshold) >= 0.9, decoys
    assert np.mean(np.array(right) >= threshold) >= 0.8, right


def test_the_fit_is_reproducible_and_reports_each_kind(production, one_frame_split, tmp_path) -> None:
    """Two fits on the same split and seed give the same model; the report counts every kind."""
    bundle = production.bundle
    cache = tmp_path / "cache"
    first = calibrate(bundle, [one_frame_split], seed=5, cache=cache)
    assert list(cache.iterdir())  # the samples were kept
    second = calibrate(bundle, [one_frame_split], seed=5, cache=cache)
    assert ConfidenceModel.model_validate(first["model"]) == ConfidenceModel.model_validate(second["model"])
    report = first["calibration"]["fit"]
    assert set(report["per_kind"]) <= set(SAMPLE_KINDS) and "true_box" in report["per_kind"]
    assert report["samples"] == sum(k["samples"] for k in report["per_kind"].values())
    assert 0.5 <= report["roc_auc"] <= 1.0
    # Monotone: every weight kept speaks for its feature's side; the rest are listed as left out.
    model = ConfidenceModel.model_validate(first["model"])
    assert all(w * FEATURE_SIGNS[n] >= 0 for n, w in zip(model.feature_names, model.weights))
    assert sorted(first["calibration"]["left_out"] + list(model.feature_names)) == sorted(FEATURE_NAMES)


def test_a_bundle_with_another_confidence_shares_its_networks(production) -> None:
    bundle = production.bundle
    section = {"model": ConfidenceModel.default().model_dump(mode="json"), "threshold": 0.5}
    other = bundle.with_confidence(section)
    assert other.scene_net is bundle.scene_net and other.objects is bundle.objects
    assert other.manifest["confidence"] == section and bundle.manifest["confidence"] != section
    assert PoseEstimator(other).confidence_model == ConfidenceModel.default()
    with pytest.raises(ValueError, match="confidence section"):
        bundle.with_confidence({"weights": [1.0]})


def test_score_samples_counts_confident_wrong_answers() -> None:
    from training.calibrate import Sample

    model = ConfidenceModel(feature_names=("surface_agreement",), weights=(10.0,), bias=-5.0)
    row = lambda agree: tuple(agree if n == "surface_agreement" else 0.0 for n in FEATURE_NAMES)  # noqa: E731
    samples = [Sample(row(0.9), True, "true_box"), Sample(row(0.9), False, "confused_box"), Sample(row(0.1), False, "no_box")]
    report = score_samples(model, samples)
    assert report["recall"] == 1.0 and report["false_positive_rate"] == 0.5 and report["roc_auc"] == 0.75
    assert report["per_kind"]["confused_box"]["confident_wrong"] == 1 and report["per_kind"]["no_box"]["confident_wrong"] == 0


def test_a_kept_ranking_chooses_the_poses_and_the_fitted_model_reports_them(production, one_frame_split) -> None:
    """A section with a "ranking" and `choose_by_reported` off: the search (and so every pose) is
    the ranking confidence's, the reported confidence is the section's model on each pose's
    evidence, and the outline evidence is computed because the reporting model scores it."""
    reporter = ConfidenceModel(feature_names=("surface_agreement", "outline_continuity"), weights=(8.0, -6.0), bias=-3.0)
    ranking = {"model": production.ranking_model.model_dump(mode="json"), "threshold": production.ranking_threshold}
    ranked_only = EstimatorConfig(choose_by_reported=False)
    split = PoseEstimator(
        production.bundle.with_confidence({"model": reporter.model_dump(mode="json"), "threshold": 0.5, "ranking": ranking}), ranked_only
    )
    assert split.ranking_model == production.ranking_model and split.confidence_model == reporter
    sample = BopSplit(one_frame_split)[0]
    frame = Frame(rgb=sample.rgb, depth=sample.depth_mm, K=sample.K, depth_scale=1.0)
    plain = {p.object_id: p for p in PoseEstimator(production.bundle, ranked_only).estimate(frame).poses}
    poses = split.estimate(frame).poses
    assert [p.object_id for p in poses] == sorted(plain)
    for pose in poses:
        np.testing.assert_allclose(pose.R, plain[pose.object_id].R)
        np.testing.assert_allclose(pose.t, plain[pose.object_id].t)
        assert pose.confidence == pytest.approx(reporter(pose.evidence))
    assert any(p.evidence[FEATURE_NAMES.index("outline_continuity")] != NO_EVIDENCE for p in poses)
    # The caller's floor is on the reported score: the poses below it are not found.
    floor = float(np.median([p.confidence for p in poses]))
    result = split.estimate(frame, min_confidence=floor)
    assert all(p.confidence >= floor for p in result.poses)
    below = {p.object_id for p in poses if p.confidence < floor}
    assert below and set(result.not_found) == below | (set(production.bundle.objects) - set(plain))
    # Choosing by the reported confidence (the default), every answer still carries it.
    chosen = PoseEstimator(split.bundle).estimate(frame).poses
    assert chosen and all(p.confidence == pytest.approx(reporter(p.evidence)) for p in chosen)


def test_calibrate_keeps_the_ranking_its_samples_were_chosen_by(production, one_frame_split, tmp_path) -> None:
    bundle = production.bundle
    kept = calibrate(bundle, [one_frame_split], seed=5, cache=tmp_path)
    assert ConfidenceModel.model_validate(kept["ranking"]["model"]) == production.ranking_model
    assert kept["ranking"]["threshold"] == production.ranking_threshold
    fitted = calibrate(bundle, [one_frame_split], seed=5, cache=tmp_path, ranking="fitted")
    assert "ranking" not in fitted and fitted["model"] == kept["model"]
    # Recalibrating a bundle that already has a ranking keeps that ranking, not its reporter (and
    # reuses the samples: the cache is keyed by the ranking that chose them).
    again = calibrate(bundle.with_confidence(kept), [one_frame_split], seed=5, cache=tmp_path)
    assert len(list(tmp_path.iterdir())) == 1
    assert again["ranking"] == kept["ranking"]
    with pytest.raises(ValueError, match="ranking"):
        calibrate(bundle, [one_frame_split], seed=5, cache=tmp_path, ranking="new")


def test_random_boxes_lie_in_the_image_and_follow_their_seed() -> None:
    from training.calibrate import _random_boxes

    boxes = _random_boxes(np.random.default_rng(4), (480, 640), 50)
    assert boxes == _random_boxes(np.random.default_rng(4), (480, 640), 50)
    for x, y, w, h in boxes:
        assert 40 <= w <= 200 and 40 <= h <= 200
        assert 0 <= x and x + w <= 640 and 0 <= y and y + h <= 480


def test_calibration_under_other_search_settings_collects_its_own_samples(production, one_frame_split, tmp_path) -> None:
    """`estimator_settings` calibrate under the search a version will publish: its samples are
    cached apart from the checkpoint's own search (the cache is keyed by the settings too)."""
    bundle = production.bundle
    calibrate(bundle, [one_frame_split], seed=5, cache=tmp_path)
    other = {"hypotheses": production.cfg.hypotheses + 1}  # any search other than production's
    narrow = calibrate(bundle, [one_frame_split], seed=5, cache=tmp_path, estimator_settings=other)
    assert len(list(tmp_path.iterdir())) == 2
    assert narrow["calibration"]["fit"]["samples"] > 0


def test_the_outline_of_chosen_poses_alone_equals_the_outline_of_every_candidate(production, one_frame_split) -> None:
    """Where only the reported confidence scores the outline, it is computed for the chosen
    poses alone: the same poses, evidence and confidences as computing it for every candidate."""
    if (
        "outline_continuity" in production.ranking_model.feature_names
        or "outline_continuity" not in production.confidence_model.feature_names
    ):
        pytest.skip("production's ranking scores the outline itself, or nothing does")
    assert production.policy.outline_for_report and not production.policy.outline
    every = PoseEstimator(production.bundle, production.cfg.model_copy(update={"evidence_features": "all"}))
    sample = BopSplit(one_frame_split)[0]
    frame = Frame(rgb=sample.rgb, depth=sample.depth_mm, K=sample.K, depth_scale=1.0)
    chosen_only, all_candidates = production.estimate(frame).poses, every.estimate(frame).poses
    assert [p.object_id for p in chosen_only] == [p.object_id for p in all_candidates] and chosen_only
    for a, b in zip(chosen_only, all_candidates):
        np.testing.assert_allclose(a.R, b.R)
        np.testing.assert_allclose(a.evidence, b.evidence)
        assert a.confidence == pytest.approx(b.confidence)
