"""Production (`lmo@production` in `model_store/bundled`) by its properties, whatever version it is.

Nothing here names an old version or an exact number of one: retraining, republishing with a new
confidence model, or pruning old versions from the store keeps this module green as long as
production still does its job. The frames are rendered fresh with seeds used by no training,
calibration or test split, and the estimator is the one the service runs, with the checkpoint's
own settings and the ground-truth visible boxes as detections (what the model is calibrated for).
"""

from __future__ import annotations

import numpy as np
import pytest

from fcgf6d.estimator import Detection, EstimatorConfig, Frame, PoseEstimator
from fcgf6d.metrics import add_or_adds
from fcgf6d.objects import LMO_NAMES, load_catalogue
from model_store import ModelStore, default_root
from paths import LMO_MODELS
from pose_checks import solve_boxed_instances
from training.evaluate import gt_box, load_bundle_from_store

pytestmark = pytest.mark.model

REF = "lmo@production"
FRESH_SEED = 4242  # training 500-503, calibration 2000, held-out test 1000
ABSENT_SEED = 4243
MIN_FOUND = 0.85  # share of boxed instances (visib >= 0.5) within 0.1 d; lmo@12: 30 of 31
MIN_CONFIDENT_RIGHT = 0.9  # share of poses at or above the threshold that are right; lmo@12: 1.0
MAX_ABSENT_CONFIDENT = 0.25  # share of absent-object poses at or above the threshold; lmo@12: 3 of 32
PRESENT = (1, 5, 6, 9)  # the objects of the absent-object frames; 8, 10, 11, 12 are never in them


@pytest.fixture(scope="module")
def bundle():
    return load_bundle_from_store(ModelStore(default_root()), REF, "cpu")


@pytest.fixture(scope="module")
def production(bundle) -> PoseEstimator:
    """The estimator as the service builds it: the checkpoint's tuned settings over the defaults."""
    return PoseEstimator(bundle)


def test_production_verifies_is_small_and_says_how_it_was_made() -> None:
    store = ModelStore(default_root())
    manifest = store.verify(REF)
    assert manifest["name"] == "lmo"
    assert sum(f["size"] for f in manifest["files"].values()) < 50 * 2**20
    # How to reproduce it, and how good it was on the held-out split.
    assert "training.train" in manifest["training"]["command"] and "training.publish" in manifest["command"]
    calibration = manifest["confidence"]["calibration"]
    assert manifest["metrics"]["split"] not in calibration.get("splits", [calibration.get("split")])
    assert manifest["metrics"]["summary"]["ADD(S)-0.1d"] >= MIN_FOUND
    fit = manifest["confidence"]["calibration"]["fit"]  # training.calibrate's report
    assert fit["samples"] > fit["right"] > 0 and fit["per_kind"]["no_box"]["samples"] > fit["per_kind"]["no_box"]["right"]
    assert manifest["confidence"]["calibration"]["real_negatives"]["decoy_boxes"]["answers"] > 0
    assert 0.0 < manifest["confidence"]["threshold"] < 1.0
    # Production serves full-resolution crops on measured depth, as its networks were trained.
    assert (manifest["preprocess"]["crop_resolution"], manifest["preprocess"]["measured_depth"]) == ("full", "kept")


@pytest.fixture(scope="module")
def fresh_frames() -> list:
    """8 frames rendered with a seed no split uses (640x480, all 8 LM-O objects)."""
    from training.synth.config import SynthConfig
    from training.synth.writer import render_scene

    catalogue = load_catalogue(LMO_MODELS, names=LMO_NAMES)
    cfg = SynthConfig(frames_per_scene=1)
    return [frame for scene_id in range(8) for frame in render_scene(catalogue, cfg, FRESH_SEED, scene_id, nthreads=1)]


def test_only_objects_with_look_alikes_are_checked_and_the_check_keeps_right_poses(bundle, fresh_frames) -> None:
    """Production's look-alikes: none for the declared-symmetric eggbox and glue or the ape; the
    colour check runs (and is timed) only for objects that have some, and on fresh frames it
    turns no right pose wrong."""
    counts = {oid: len(bundle.look_alikes(oid)) for oid in bundle.objects}
    assert counts[10] == counts[11] == counts[1] == 0, counts
    assert counts[5] == 1, counts  # the can, turned half about its axis
    frame = fresh_frames[0]
    instances = [i for i in frame.instances if i.visib_fract >= 0.5]
    detections = [Detection(i.obj_id, gt_box(np.asarray(i.mask_visib))) for i in instances]
    answers = {}
    for margin in (0.1, None):
        estimator = PoseEstimator(bundle, EstimatorConfig(look_alike_margin=margin))
        result = estimator.estimate(Frame(frame.rgb, frame.depth_mm, np.asarray(frame.K), 1.0), detections=detections)
        checked = any(counts[d.object_id] for d in detections) and margin is not None
        assert ("look_alikes" in result.timings_ms) == checked, result.timings_ms
        answers[margin] = {p.object_id: p for p in result.poses}
    for inst in instances:
        entry = bundle.objects[inst.obj_id]
        points = entry.points_mm.numpy().astype(np.float64)
        R, t = np.asarray(inst.R_m2c), np.asarray(inst.t_m2c)
        right = {
            m: add_or_adds(points, R, t, a[inst.obj_id].R, a[inst.obj_id].t, entry.symmetric) < 0.1 * entry.diameter_mm
            for m, a in answers.items()
            if inst.obj_id in a
        }
        assert right.get(0.1, False) or not right.get(None, False), (inst.obj_id, right)


def test_warm_up_computes_every_objects_look_alikes_before_serving(bundle) -> None:
    """The service's warm-up leaves each object's look-alike turns in the bundle, so that no
    object's first request computes them (0.1-0.3 s each on the 2-core CPU); with the check off
    it computes none."""
    import dataclasses

    from service.warmup import warm_up

    for margin, expected in ((0.1, set(bundle.objects)), (None, set())):
        fresh = dataclasses.replace(bundle)  # the same model with an empty look-alike cache
        assert fresh._look_alikes == {}
        assert warm_up(PoseEstimator(fresh, EstimatorConfig(look_alike_margin=margin))) > 0
        assert set(fresh._look_alikes) == expected, sorted(fresh._look_alikes)
        for oid in expected:
            np.testing.assert_array_equal(fresh._look_alikes[oid], bundle.look_alikes(oid))


@pytest.fixture(scope="module")
def production_results(bundle, production, fresh_frames) -> list[tuple[bool, float | None]]:
    return [r for frame in fresh_frames for r in solve_boxed_instances(bundle, production, frame)]


@pytest.mark.slow
def test_production_finds_boxed_objects_within_a_tenth_of_their_diameter(production_results) -> None:
    """On fresh renders production poses most boxed instances within 0.1 d (ADD(S))."""
    found = [ok for ok, _ in production_results]
    assert len(found) >= 25, "the fresh frames hold at least 25 instances at visib >= 0.5"
    assert np.mean(found) >= MIN_FOUND, f"{sum(found)} of {len(found)} within 0.1 d"


def test_confident_poses_are_right_and_the_confidence_ranks_them(production, production_results) -> None:
    """A pose at or above the calibrated threshold is right nearly always, and right poses score
    higher than wrong ones on average (when production gets any wrong)."""
    threshold = production.reported_threshold
    confident = [ok for ok, conf in production_results if conf is not None and conf >= threshold]
    assert len(confident) >= 0.7 * len(production_results), "most right poses clear the threshold"
    assert np.mean(confident) >= MIN_CONFIDENT_RIGHT, (threshold, production_results)
    right = [conf for ok, conf in production_results if ok and conf is not None]
    wrong = [conf for ok, conf in production_results if not ok and conf is not None]
    assert min(right) >= 0.0 and max(right) <= 1.0
    assert not wrong or np.mean(right) > np.mean(wrong), (right, wrong)


@pytest.fixture(scope="module")
def absent_frames() -> list:
    """4 fresh frames holding only objects 1, 5, 6 and 9 (the other four are absent)."""
    from training.synth.config import SynthConfig
    from training.synth.writer import render_scene

    catalogue = [o for o in load_catalogue(LMO_MODELS, names=LMO_NAMES) if o.id in PRESENT]
    cfg = SynthConfig(frames_per_scene=1)
    return [frame for scene_id in range(4) for frame in render_scene(catalogue, cfg, ABSENT_SEED, scene_id, nthreads=1)]


@pytest.mark.slow
def test_absent_objects_get_a_confidence_below_the_threshold(bundle, production, absent_frames) -> None:
    """An object that is not in the frame, asked for in a present object's box (a detector's
    confusion) or in the whole frame (no box), comes back below the calibrated threshold nearly
    always: its answer is not an object."""
    absent = [entry.id for entry in bundle.objects.values() if entry.id not in PRESENT]
    assert absent, "the catalogue has objects outside the frames"
    threshold = production.reported_threshold
    confidences: list[float] = []
    for index, frame in enumerate(absent_frames):
        image = Frame(frame.rgb, frame.depth_mm, np.asarray(frame.K), 1.0)
        inst = max(frame.instances, key=lambda i: i.visib_fract)
        confused = [Detection(obj_id, gt_box(np.asarray(inst.mask_visib))) for obj_id in absent]
        boxed = production.request(absent, confused)
        scene = production.prepare(image, boxed)
        feats = production.scene_features([scene])[0]
        for det in confused:
            poses, _, _ = production.solve(scene, feats, boxed.part([det.object_id], [det]))
            confidences += [p.confidence for p in poses] or [0.0]
        if index < 2:  # the box-free search costs each object its proposal crops
            box_free = production.request(absent)
            scene = production.prepare(image, box_free)
            feats = production.scene_features([scene])[0]
            for obj_id in absent:
                poses, _, _ = production.solve(scene, feats, box_free.part([obj_id]))
                confidences += [p.confidence for p in poses] or [0.0]
    assert len(confidences) == len(absent) * (len(absent_frames) + 2)
    confident = sum(c >= threshold for c in confidences)
    assert confident <= MAX_ABSENT_CONFIDENT * len(confidences), (threshold, confidences)
    assert float(np.median(confidences)) < threshold / 2, confidences


@pytest.mark.slow
def test_fallback_crops_only_ever_replace_doubtful_poses_with_more_confident_ones(
    bundle, production, fresh_frames, production_results
) -> None:
    """Where production falls back (`fallback`), a crop whose pose is below the threshold is
    searched again at other centres: a confident pose is the one found without it, no confidence
    drops, and no right pose turns wrong."""
    if not production.cfg.fallback:
        pytest.skip("production serves without fallback crops")
    without = PoseEstimator(bundle, EstimatorConfig(fallback=False))
    on = production_results
    off = [r for frame in fresh_frames for r in solve_boxed_instances(bundle, without, frame)]
    threshold = production.reported_threshold
    assert len(on) == len(off) >= 25
    checked_confident = 0
    for (ok_on, conf_on), (ok_off, conf_off) in zip(on, off):
        if conf_off is not None and conf_off >= threshold:
            assert (ok_on, conf_on) == (ok_off, conf_off)
            checked_confident += 1
            continue
        assert conf_off is None or (conf_on is not None and conf_on >= conf_off)
        assert ok_on or not ok_off
    assert checked_confident >= 0.7 * len(on)


def test_fallback_crops_keep_the_full_cloud_and_report_their_stage_only_when_on(bundle, fresh_frames) -> None:
    """With fallback the prepared scene keeps the full-resolution cloud for the extra crops and
    the timings have a `fallback` stage; without it neither (the memory and the key stay out)."""
    frame = fresh_frames[0]
    inst = next(i for i in frame.instances if i.visib_fract >= 0.5)
    detections = [Detection(inst.obj_id, gt_box(np.asarray(inst.mask_visib)))]
    for fallback in (True, False):
        estimator = PoseEstimator(bundle, EstimatorConfig(fallback=fallback))
        scene = estimator.prepare(Frame(frame.rgb, frame.depth_mm, np.asarray(frame.K), 1.0), estimator.request([inst.obj_id], detections))
        assert (scene.crop_source is not None) == fallback
        _, _, timings = estimator.solve(scene, estimator.scene_features([scene])[0])
        assert ("fallback" in timings) == fallback, timings


@pytest.mark.slow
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
    render_split(LMO_MODELS, tmp_path / "split", scenes=1, seed=FRESH_SEED + 1, cfg=cfg, object_ids=[5, 8, 9], workers=1, progress=False)
    out = tmp_path / "eval.json"
    assert (
        main(
            [
                "--model",
                REF,
                "--split",
                str(tmp_path / "split"),
                "--prior",
                "gt",
                "--threads",
                "1",
                "--estimator",
                '{"ransac_iterations": 400, "hypotheses": 2}',
                "--json",
                str(out),
            ]
        )
        == 0
    )
    report = json.loads(out.read_text())
    tuned = ModelStore(default_root()).read_manifest(REF)["estimator"]
    # The effective settings: the manifest's tuned ones (nested ones such as `proposal` too) under
    # the CLI's overrides.
    expected = EstimatorConfig.model_validate({**tuned, "ransac_iterations": 400, "hypotheses": 2}).model_dump(mode="json")
    assert report["estimator"] == {**report["estimator"], **expected}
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
        (["--from-version", REF, "--run", "runs/x"], "not allowed with"),
        (["--from-version", REF, "--train-command", "x"], "--train-command"),
        (["--from-version", REF, "--estimator", '{"hypotheses": 0}'], "hypotheses"),
        (["--from-version", REF, "--split-metrics", "free=runs/x"], "--split-metrics goes with --eval-split"),
        (["--from-version", REF, "--eval-split", "runs/x", "--split-metrics", "free"], "expected NAME=SPLIT"),
    ]:
        with pytest.raises(SystemExit) as exit_info:
            main([*argv, "--models", str(LMO_MODELS), "--store", str(tmp_path / "store")])
        assert exit_info.value.code == 2
        assert message in capsys.readouterr().err
    assert target.list_versions("lmo") == [version]


@pytest.mark.slow
def test_a_publish_records_each_held_out_split_and_the_card_shows_them(tmp_path, one_frame_split) -> None:
    """`split_metrics` evaluates more held-out splits beside the upright one, with the same
    priors, into `metrics.splits`; the model card has a per-object table for each."""
    from training.model_card import render_card
    from training.publish import publish_version

    source, target = ModelStore(default_root()), ModelStore(tmp_path / "store")
    with pytest.raises(ValueError, match="needs eval_split"):
        publish_version(source, REF, LMO_MODELS, target, "lmo", split_metrics={"free": one_frame_split}, probes=0)
    version = publish_version(
        source,
        REF,
        LMO_MODELS,
        target,
        "lmo",
        carry_metrics=False,
        confidence=source.read_manifest(REF)["confidence"],
        eval_split=one_frame_split,
        split_metrics={"free": one_frame_split},
        eval_priors=("gt",),
        max_frames=1,
        probes=0,
    )
    metrics = target.read_manifest(f"lmo@{version}")["metrics"]
    free = metrics["splits"]["free"]
    assert free["split"] == str(one_frame_split) and set(free["by_prior"]) == {"gt"}
    # The same split, the same networks and search: the same numbers as the upright metrics.
    timeless = lambda summary: {k: v for k, v in summary.items() if k != "ms/object"}  # noqa: E731
    assert timeless(free["by_prior"]["gt"]["summary"]) == timeless(metrics["by_prior"]["gt"]["summary"])
    card = render_card({"lmo": {version: target.read_manifest(f"lmo@{version}")}}, {"lmo": {"production": version}}, {})
    assert f"Held-out split `free` (`{one_frame_split}`), prior `gt`:" in card


@pytest.mark.slow
def test_the_device_thread_and_the_search_pool_change_no_answer(bundle, fresh_frames) -> None:
    """The service's way (round 0's passes through a device thread in `crop_passes` parts, the
    searches in two threads as each part comes back) gives the poses, confidences and not-found
    ids of the one-pass, one-thread search, with boxes and without (to float rounding: a crop's
    features depend on the pass it went through by ~3e-7)."""
    from fcgf6d.passes import DeviceQueue

    serial = PoseEstimator(bundle, EstimatorConfig(solve_threads=1, crop_passes=1))
    overlapped = PoseEstimator(bundle, EstimatorConfig(solve_threads=2, crop_passes=3))
    queue = DeviceQueue(torch_threads=1)
    overlapped.use_threads(queue)
    checked = 0
    for frame in fresh_frames[:2]:
        rgbd = Frame(frame.rgb, frame.depth_mm, np.asarray(frame.K), 1.0)
        boxes = [Detection(i.obj_id, gt_box(np.asarray(i.mask_visib))) for i in frame.instances if i.visib_fract >= 0.5]
        for objects, detections in ((sorted({d.object_id for d in boxes}), boxes), ([1, 5, 8, 9], [])):
            answers = []
            for estimator, precomputed in ((serial, True), (overlapped, False)):
                scene = estimator.prepare(rgbd, estimator.request(objects, detections))
                feats = estimator.scene_features([scene])[0] if precomputed else None
                poses, not_found, timings = estimator.solve(scene, feats)
                answers.append((poses, not_found))
            (one, missed), (other, missed_too) = answers
            assert [(p.object_id, p.instance) for p in one] == [(p.object_id, p.instance) for p in other] and missed == missed_too
            for a, b in zip(one, other):  # features of crops passed apart differ by ~3e-7 (summation order)
                assert abs(a.confidence - b.confidence) < 1e-4
                np.testing.assert_allclose(a.R, b.R, atol=1e-5)
                np.testing.assert_allclose(a.t, b.t, atol=1e-2)
            assert timings["network"] > 0 and timings["batch_size"] == 1  # the overlapped solve timed its own passes
            checked += len(one)
    queue.close()
    assert checked >= 8


class CountingPasses:
    """The device thread, counting what each solve submits to it."""

    runs_aside = True

    def __init__(self, queue) -> None:
        self.queue, self.plain, self.speculative = queue, 0, []

    def submit(self, network, clouds, owner=None, speculative=False):
        future = self.queue.submit(network, clouds, owner, speculative)
        if speculative:
            self.speculative.append(future)
        else:
            self.plain += 1
        return future


def test_proposal_crops_sent_ahead_change_no_answer_and_replace_the_rounds_own_passes(bundle, fresh_frames) -> None:
    """Box-free on the device thread, the next proposal crop of each unsettled object goes
    through a speculative pass while the round searches: the answers are those of the search
    without it, and the later rounds take their crops from those passes instead of their own."""
    from fcgf6d.passes import DeviceQueue

    queue = DeviceQueue(torch_threads=1)
    counts, answers = [], []
    for ahead in (False, True):
        estimator = PoseEstimator(bundle, EstimatorConfig(prefetch_proposals=ahead))
        passes = CountingPasses(queue)
        estimator.use_threads(passes)
        frame = fresh_frames[0]
        answers.append(estimator.estimate(Frame(frame.rgb, frame.depth_mm, np.asarray(frame.K), 1.0), objects=[1, 5, 8, 9]))
        counts.append(passes)
    queue.close()
    without, with_ahead = answers
    assert [(p.object_id, p.instance) for p in without.poses] == [(p.object_id, p.instance) for p in with_ahead.poses]
    assert without.not_found == with_ahead.not_found
    for a, b in zip(without.poses, with_ahead.poses):
        assert abs(a.confidence - b.confidence) < 1e-4
        np.testing.assert_allclose(a.R, b.R, atol=1e-5)
        np.testing.assert_allclose(a.t, b.t, atol=1e-2)
    assert not counts[0].speculative
    ran = [f for f in counts[1].speculative if f.done() and not f.cancelled()]
    assert ran and counts[1].plain < counts[0].plain  # later rounds used the passes sent ahead
    assert with_ahead.timings_ms["proposal_crops"] > 0


def test_the_estimator_defaults_are_productions() -> None:
    """One place per default: production's manifest sets nothing that `EstimatorConfig` does not
    already default to, and publishing records only what differs from the defaults."""
    from fcgf6d.estimator_config import changed_settings

    manifest = ModelStore(default_root()).verify(REF)
    assert changed_settings(manifest.get("estimator") or {}) == {}
    assert changed_settings({"hypotheses": 8, "proposal": {"box_radius": 0.4, "chroma_bins": 24}}) == {"proposal": {"chroma_bins": 24}}
