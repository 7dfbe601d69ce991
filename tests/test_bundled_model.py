"""The bundled model (`model_store/bundled`, lmo@production) is valid, small, and finds poses.

The accuracy check renders fresh frames with a seed used by no training, calibration or test
split, and runs the estimator the service uses with the ground-truth boxes as detection prior
(the setting the bundled model was trained and calibrated for).
"""

from __future__ import annotations

import numpy as np
import pytest

from fcgf6d.estimator import Detection, EstimatorConfig, Frame, PoseEstimator
from fcgf6d.metrics import add_or_adds
from fcgf6d.objects import LMO_NAMES, load_catalogue
from model_store import ModelStore, default_root
from paths import LMO_MODELS
from training.evaluate import gt_box, load_bundle_from_store

REF = "lmo@production"
FRESH_SEED = 4242  # training 500, calibration 2000, held-out test 1000


@pytest.fixture(scope="module")
def bundle():
    return load_bundle_from_store(ModelStore(default_root()), REF, "cpu")


def test_bundled_store_verifies_and_is_small() -> None:
    store = ModelStore(default_root())
    manifest = store.verify(REF)
    assert manifest["name"] == "lmo"
    assert sum(f["size"] for f in manifest["files"].values()) < 50 * 2**20
    # The manifest says how to reproduce it and how good it was on the held-out split.
    assert "training.train" in manifest["training"]["command"] and "training.publish" in manifest["command"]
    assert manifest["metrics"]["summary"]["ADD(S)-0.1d"] > 0
    assert manifest["confidence"]["calibration"]["samples"] > 0


@pytest.fixture(scope="module")
def fresh_frames() -> list:
    """8 frames rendered with a seed no split uses (640x480, all 8 LM-O objects)."""
    from training.synth.config import SynthConfig
    from training.synth.writer import render_scene

    catalogue = load_catalogue(LMO_MODELS, names=LMO_NAMES)
    cfg = SynthConfig(frames_per_scene=1)
    return [frame for scene_id in range(8) for frame in render_scene(catalogue, cfg, FRESH_SEED, scene_id, nthreads=1)]


def _solve_instances(bundle, estimator: PoseEstimator, frame, pad: float = 0.0) -> list[tuple[bool, float | None]]:
    """(ADD(S) < 0.1 d, confidence; None without a pose) for each instance (visib >= 0.5) of `frame`, each solved in
    its own box: the ground-truth visible box, widened by `pad` x its size on every side."""
    instances = [i for i in frame.instances if i.visib_fract >= 0.5]
    height, width = frame.depth_mm.shape
    detections = []
    for inst in instances:
        x, y, w, h = gt_box(np.asarray(inst.mask_visib))
        x0, y0 = max(0.0, x - pad * w), max(0.0, y - pad * h)
        detections.append(Detection(inst.obj_id, (x0, y0, min(width, x + w + pad * w) - x0, min(height, y + h + pad * h) - y0)))
    scene = estimator.prepare(Frame(frame.rgb, frame.depth_mm, np.asarray(frame.K), 1.0), detections)
    feats = estimator.scene_features([scene])[0]
    results = []
    for inst, det in zip(instances, detections):
        poses, _, _ = estimator.solve(scene, feats, objects=[inst.obj_id], detections=[det])
        if not poses:
            results.append((False, None))
            continue
        entry = bundle.objects[inst.obj_id]
        err = add_or_adds(entry.points_mm.numpy().astype(np.float64), np.asarray(inst.R_m2c), np.asarray(inst.t_m2c),
                          poses[0].R, poses[0].t, entry.symmetric)
        results.append((bool(err < 0.1 * entry.diameter_mm), poses[0].confidence))
    return results


def test_recentred_crops_recover_objects_a_wide_box_pulls_the_crop_off(fresh_frames) -> None:
    """`lmo@9` re-centres each detection crop on its first pose (`recentre`). Boxes widened by
    30 % per side hold more background, which pulls the box median, and so the crop, off the
    object; the second crop, centred on the posed model as in training, finds more of them.
    (Production's networks were trained on jittered crops and leave `recentre` off.)"""
    bundle = load_bundle_from_store(ModelStore(default_root()), "lmo@9", "cpu")
    assert PoseEstimator(bundle).cfg.recentre
    estimators = {
        name: PoseEstimator(bundle, EstimatorConfig(recentre=name == "recentre", fallback=False)) for name in ("recentre", "plain")
    }
    rates = {
        name: float(np.mean([ok for frame in fresh_frames for ok, _ in _solve_instances(bundle, est, frame, pad=0.3)]))
        for name, est in estimators.items()
    }
    # Measured 28 vs 26 of the 31 instances with lmo@8's networks (no fallback crops either way).
    assert rates["recentre"] > rates["plain"], rates


def test_fallback_crops_only_ever_replace_doubtful_poses_with_more_confident_ones(bundle, fresh_frames) -> None:
    """Production falls back (`fallback`): a crop whose pose is below the calibrated threshold is
    searched again at other centres. Every confident pose is the one found without it, no
    confidence drops, no right pose turns wrong, and doubtful ones become confident."""
    production = PoseEstimator(bundle)
    assert production.cfg.fallback
    without = PoseEstimator(bundle, EstimatorConfig(fallback=False))
    on = [r for frame in fresh_frames for r in _solve_instances(bundle, production, frame)]
    off = [r for frame in fresh_frames for r in _solve_instances(bundle, without, frame)]
    threshold = production.instance_threshold
    assert len(on) == len(off) >= 25
    raised = 0
    for (ok_on, conf_on), (ok_off, conf_off) in zip(on, off):
        if conf_off is not None and conf_off >= threshold:
            assert (ok_on, conf_on) == (ok_off, conf_off)
            continue
        assert conf_off is None or (conf_on is not None and conf_on >= conf_off)
        assert ok_on or not ok_off
        raised += conf_on is not None and conf_on >= threshold
    # Measured on these 31 instances: lmo@12 has two doubtful poses, 0.06 -> 0.11 (still doubtful)
    # and 0.47 -> 0.71, 30 right either way; lmo@10 0.04 -> 0.15 and 0.33 -> 0.84, 29 right.
    assert raised >= 1, (on, off)


def test_extra_crops_keep_the_full_cloud_and_report_their_stages_only_when_on(bundle, fresh_frames) -> None:
    """With recentre or fallback the prepared scene keeps the full-resolution cloud for the extra
    crops, and the timings gain a `recentre` / `fallback` stage for each that is on; with both off
    neither (the memory and the keys stay out)."""
    frame = fresh_frames[0]
    inst = next(i for i in frame.instances if i.visib_fract >= 0.5)
    detections = [Detection(inst.obj_id, gt_box(np.asarray(inst.mask_visib)))]
    for recentre, fallback in ((True, False), (False, True), (False, False)):
        estimator = PoseEstimator(bundle, EstimatorConfig(recentre=recentre, fallback=fallback))
        scene = estimator.prepare(Frame(frame.rgb, frame.depth_mm, np.asarray(frame.K), 1.0), detections, objects=[inst.obj_id])
        assert (scene.crop_source is not None) == (recentre or fallback)
        _, _, timings = estimator.solve(scene, estimator.scene_features([scene])[0], objects=[inst.obj_id], detections=detections)
        assert ("recentre" in timings) == recentre and ("fallback" in timings) == fallback, timings
        if recentre:
            assert timings["recentre"] > 0.0


def test_bundled_model_finds_poses_on_fresh_renders(bundle, fresh_frames) -> None:
    """Production finds most poses on fresh renders, and its full-resolution crops do better than
    crops of the frame's sample (what lmo@1-4 served) on the same frames and boxes."""
    import dataclasses

    sampled_bundle = dataclasses.replace(bundle, preprocess=bundle.preprocess.model_copy(update={"crop_resolution": "sampled"}))
    estimators = {"full": PoseEstimator(bundle), "sampled": PoseEstimator(sampled_bundle)}
    results = {mode: [r for frame in fresh_frames for r in _solve_instances(bundle, est, frame)] for mode, est in estimators.items()}
    rate = {mode: float(np.mean([ok for ok, _ in found])) for mode, found in results.items()}
    # Measured 0.97 (full, 30 of 31) with lmo@12; 0.94 (full) and 0.68 (sampled) on these 31 instances with lmo@8, 0.84 and 0.71 with
    # lmo@7, 0.90 and 0.65 with lmo@6 (10,000 RANSAC hypotheses), 0.81 and 0.61 with lmo@5;
    # random features give ~0.
    assert len(results["full"]) >= 25 and rate["full"] >= MIN_SUCCESS, rate
    assert rate["full"] > rate["sampled"], rate
    good = [c for ok, c in results["full"] if ok]
    bad = [c for ok, c in results["full"] if not ok and c is not None]
    if good and bad:
        assert np.mean(good) > np.mean(bad), "the confidence ranks correct poses above wrong ones"


MIN_SUCCESS = 0.75  # production; a regression of about 5 of the 31 instances fails


def test_older_versions_keep_the_preprocessing_their_metrics_were_measured_on(bundle) -> None:
    """Manifests written before `crop_resolution` existed (lmo@1-4) serve crops of the frame's
    V_S sample, and those before `measured_depth` (lmo@1-5) the smoothed depth, as their recorded
    metrics and calibration were measured; production says "full" and "kept"."""
    store = ModelStore(default_root())
    assert "crop_resolution" not in store.verify("lmo@4")["preprocess"]
    assert load_bundle_from_store(store, "lmo@4", "cpu").preprocess.crop_resolution == "sampled"
    assert "measured_depth" not in store.verify("lmo@5")["preprocess"]
    old = load_bundle_from_store(store, "lmo@5", "cpu").preprocess
    assert (old.crop_resolution, old.measured_depth) == ("full", "smoothed")
    assert store.verify(REF)["preprocess"]["measured_depth"] == "kept"
    assert (bundle.preprocess.crop_resolution, bundle.preprocess.measured_depth) == ("full", "kept")


def test_calibration_counts_absent_objects_as_negatives(bundle, tmp_path) -> None:
    """Calibration adds the whole-scene poses of the objects missing from each frame, all as
    negatives: without them the confidence never sees a pose laid over clutter."""
    from training.publish import absent_object_evidence, calibrate_confidence
    from training.synth.config import SynthConfig
    from training.synth.writer import render_split

    cfg = SynthConfig.model_validate({"frames_per_scene": 2})
    cfg = SynthConfig.model_validate({**cfg.model_dump(), "camera": cfg.camera.scaled(320, 240).model_dump()})
    render_split(LMO_MODELS, tmp_path / "split", scenes=1, seed=FRESH_SEED, cfg=cfg, object_ids=[1, 5, 6, 9],
                 workers=1, progress=False)
    absent = absent_object_evidence(bundle, tmp_path / "split")
    # 4 of the 8 objects are missing from both frames; a search may also come back empty.
    assert 0 < len(absent) <= 8 and all(len(e) == 6 for e in absent)
    section = calibrate_confidence(bundle, tmp_path / "split", prior="gt")
    calibration = section["calibration"]
    assert calibration["absent_object_negatives"] == len(absent)  # seeded: the same poses again
    assert calibration["samples"] - calibration["positives"] >= len(absent)
    without = calibrate_confidence(bundle, tmp_path / "split", prior="gt", absent_negatives=False)["calibration"]
    assert without["absent_object_negatives"] == 0
    assert without["samples"] == calibration["samples"] - len(absent)


def test_evaluate_cli_applies_estimator_overrides_and_refuses_bad_ones(tmp_path, capsys) -> None:
    """`python -m training.evaluate --estimator JSON` runs with the settings given over the
    checkpoint's tuned ones (its records say so); a malformed or unknown setting exits with a
    usage error before anything is loaded."""
    import json

    from training.evaluate import main
    from training.synth.config import SynthConfig
    from training.synth.writer import render_split

    cfg = SynthConfig.model_validate({"frames_per_scene": 1})
    cfg = SynthConfig.model_validate({**cfg.model_dump(), "camera": cfg.camera.scaled(320, 240).model_dump()})
    render_split(LMO_MODELS, tmp_path / "split", scenes=1, seed=FRESH_SEED + 1, cfg=cfg, object_ids=[5, 8, 9],
                 workers=1, progress=False)
    out = tmp_path / "eval.json"
    assert main(["--model", REF, "--split", str(tmp_path / "split"), "--prior", "gt", "--threads", "1",
                 "--estimator", '{"ransac_iterations": 400, "hypotheses": 2}', "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    tuned = ModelStore(default_root()).read_manifest(REF)["estimator"]
    assert report["estimator"] == {**report["estimator"], **tuned, "ransac_iterations": 400, "hypotheses": 2}
    assert report["rows"][-1]["object"] == "mean" and len(report["records"]) >= 2
    # Unseen matches are a part of the wrong ones.
    assert all(0.0 <= r["unseen_share"] <= 1.0 - r["inlier_ratio"] + 1e-9 for r in report["records"])
    assert "| mean |" in capsys.readouterr().out
    for bad, message in [("[1]", "not a JSON object"), ("{bad", "Expecting"), ('{"ransac_iters": 5}', "ransac_iters")]:
        with pytest.raises(SystemExit) as exit_info:
            main(["--model", REF, "--split", str(tmp_path / "split"), "--estimator", bad])
        assert exit_info.value.code == 2
        assert message in capsys.readouterr().err


def test_republishing_a_version_keeps_its_networks_and_preprocessing(tmp_path, capsys) -> None:
    """`training.publish --from-version` makes a new version from a published one's networks:
    byte-identical weights, the same preprocessing and training record (plus where it came
    from), the new estimator settings, and the same object cache (recomputed with its seed).
    Bad sources and flag mixes exit with a usage error and publish nothing."""
    from safetensors.torch import load as load_safetensors

    from training.publish import main, publish_version

    source = ModelStore(default_root())
    target = ModelStore(tmp_path / "store")
    version = publish_version(source, REF, LMO_MODELS, target, "lmo", estimator={"ransac_iterations": 3000})
    old, new = source.verify(REF), target.verify(f"lmo@{version}")
    for name in ("scene_net.safetensors", "object_net.safetensors"):
        assert new["files"][name]["sha256"] == old["files"][name]["sha256"]
    assert new["preprocess"] == old["preprocess"] and new["config"] == old["config"] and new["seed"] == old["seed"]
    assert new["training"] == {**old["training"], "republished_from": f"lmo@{old['version']}"}
    assert new["estimator"] == {"ransac_iterations": 3000}
    old_cache = load_safetensors(source.read_bytes(REF, "objects.safetensors"))
    new_cache = load_safetensors(target.read_bytes(f"lmo@{version}", "objects.safetensors"))
    assert old_cache.keys() == new_cache.keys()
    for key, tensor in old_cache.items():
        assert np.allclose(tensor.numpy(), new_cache[key].numpy(), atol=1e-5), key

    for argv, message in [
        (["--from-version", "lmo@nosuch"], "nosuch"),
        (["--from-version", "lmo@1", "--run", "runs/x"], "not allowed with"),
        (["--from-version", "lmo@1", "--train-command", "x"], "--train-command"),
        (["--from-version", "lmo@1", "--estimator", '{"hypotheses": 0}'], "hypotheses"),
    ]:
        with pytest.raises(SystemExit) as exit_info:
            main([*argv, "--models", str(LMO_MODELS), "--store", str(tmp_path / "store")])
        assert exit_info.value.code == 2
        assert message in capsys.readouterr().err
    assert target.list_versions("lmo") == [version]
