"""The estimator's matching -> RANSAC -> confidence -> instance search on a rendered frame.

The scene network is bypassed: scene features are an oracle (random Fourier features of each
point's model-frame coordinate under its instance's ground-truth pose; random features for
everything else) and the object cache holds the same function of the model points. What is
tested is everything after the network: boxes, matching, registration, the pose convention,
several instances, confidence and "not in view".
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fcgf6d.bundle import ModelBundle, ObjectEntry, PreprocessConfig
from fcgf6d.estimator import Detection, EstimatorConfig, Frame, PoseEstimator, SceneFeatures, points_in_boxes
from fcgf6d.metrics import add_or_adds
from fcgf6d.nets import UNetConfig, build_unet
from fcgf6d.objects import LMO_NAMES, load_catalogue, sample_surface
from paths import LMO_MODELS

pytestmark = pytest.mark.unit

FEATURE_DIM = 32


def _fourier(points_mm: np.ndarray, basis: np.ndarray) -> np.ndarray:
    proj = points_mm @ basis.T
    return np.concatenate([np.sin(proj), np.cos(proj)], axis=1).astype(np.float32) / np.sqrt(FEATURE_DIM / 2)


@pytest.fixture(scope="module")
def scene():
    """A 640x480 frame where one object appears twice, and its catalogue."""
    from training.synth.config import DepthNoiseConfig, LayoutConfig, SynthConfig, ViewConfig
    from training.synth.writer import render_scene

    catalogue = load_catalogue(LMO_MODELS, names=LMO_NAMES, object_ids=[1, 5, 6, 8, 9])
    # Full LM-O resolution with mild depth noise: the oracle features are exact, so what limits
    # the poses here is the geometry the estimator sees, not the network.
    cfg = SynthConfig(
        view=ViewConfig(shadows=False),
        frames_per_scene=1,
        layout=LayoutConfig(objects_per_scene=(3, 3), second_instance_prob=1.0),
        depth=DepthNoiseConfig(axial_base_mm=0.5, axial_quad_per_mm=0.5e-6),
    )
    for scene_id in range(20):
        (frame,) = render_scene(catalogue, cfg, 11, scene_id, nthreads=1)
        ids = [i.obj_id for i in frame.instances if i.visib_fract > 0.5]
        twice = [o for o in set(ids) if ids.count(o) == 2]
        if twice:
            return frame, catalogue, twice[0]
    pytest.fail("no rendered layout had two well-visible instances of one object")


def _oracle(frame, catalogue, rng: np.random.Generator):
    """A bundle whose object caches are Fourier features of the model points, and a function
    giving the matching oracle scene features of a prepared frame."""
    basis = rng.normal(scale=1.0 / 15.0, size=(FEATURE_DIM // 2, 3))
    preprocess = PreprocessConfig(voxel_mm=4.0, scene_points=20000, object_points=3000, hole_filling=True)
    objects = {}
    for obj in catalogue:
        points, colors, normals = sample_surface(obj, preprocess.object_points, rng)
        objects[obj.id] = ObjectEntry(
            id=obj.id,
            name=obj.name,
            diameter_mm=obj.diameter_mm,
            symmetric=obj.symmetric,
            points_mm=torch.from_numpy(points),
            colors=torch.from_numpy(colors),
            normals=torch.from_numpy(normals),
            features=torch.from_numpy(_fourier(points.astype(np.float64), basis)),
            symmetries_discrete=np.asarray(obj.symmetries_discrete).reshape(-1, 4, 4),
        )
    net_cfg = UNetConfig(
        arch="custom", block="basic", layers=(1,) * 8, planes=(8,) * 8, init_dim=8, in_channels=3, out_channels=FEATURE_DIM, first_kernel=3
    )
    bundle = ModelBundle(
        name="oracle",
        version="1",
        scene_net=build_unet(net_cfg).eval(),
        network=net_cfg,
        preprocess=preprocess,
        objects=objects,
        device=torch.device("cpu"),
        manifest={},
    )

    def scene_features(prepared, hide: set[int] = frozenset()) -> torch.Tensor:
        feats = rng.normal(size=(len(prepared.points_mm), FEATURE_DIM)).astype(np.float32) / np.sqrt(FEATURE_DIM)
        rows, cols = prepared.pixels[:, 0], prepared.pixels[:, 1]
        for inst in frame.instances:
            if inst.obj_id in hide:
                continue
            inside = np.asarray(inst.mask_visib)[rows, cols]
            model = (prepared.points_mm[inside].astype(np.float64) - np.asarray(inst.t_m2c)) @ np.asarray(inst.R_m2c)
            feats[inside] = _fourier(model, basis)
        return torch.from_numpy(feats)

    return bundle, scene_features


def _errors(poses, frame, bundle, obj_id):
    """ADD(S) of each returned pose against the nearest ground-truth instance, mm."""
    gts = [i for i in frame.instances if i.obj_id == obj_id]
    entry = bundle.objects[obj_id]
    points = entry.points_mm.numpy().astype(np.float64)
    return [min(add_or_adds(points, np.asarray(g.R_m2c), np.asarray(g.t_m2c), p.R, p.t, entry.symmetric) for g in gts) for p in poses]


@pytest.mark.slow
def test_several_instances_are_all_found(scene) -> None:
    frame, catalogue, twice = scene
    bundle, oracle = _oracle(frame, catalogue, np.random.default_rng(0))
    estimator = PoseEstimator(bundle, EstimatorConfig(ransac_iterations=3000))
    prepared = estimator.prepare(Frame(frame.rgb, frame.depth_mm, np.asarray(frame.K), 1.0), estimator.request([twice], max_instances=3))
    poses, not_found, timings = estimator.solve(prepared, oracle(prepared))
    assert not_found == []
    assert [p.instance for p in poses] == [0, 1], "exactly the two instances, the third search stops"
    errors = _errors(poses, frame, bundle, twice)
    assert max(errors) < 0.1 * bundle.objects[twice].diameter_mm, errors
    # Two different instances, not the same one twice.
    assert np.linalg.norm(poses[0].t - poses[1].t) > 0.3 * bundle.objects[twice].diameter_mm
    assert all(0.5 < p.confidence <= 1.0 for p in poses)
    assert timings["registration"] > 0


def test_detection_box_restricts_the_search_to_one_instance(scene) -> None:
    frame, catalogue, twice = scene
    bundle, oracle = _oracle(frame, catalogue, np.random.default_rng(1))
    estimator = PoseEstimator(bundle, EstimatorConfig(ransac_iterations=3000))
    target = max((i for i in frame.instances if i.obj_id == twice), key=lambda i: i.visib_fract)
    x, y, w, h = target.bbox_visib
    request = estimator.request([twice], [Detection(twice, (x, y, w, h))], max_instances=2)
    prepared = estimator.prepare(Frame(frame.rgb, frame.depth_mm, np.asarray(frame.K), 1.0), request)
    poses, _, _ = estimator.solve(prepared, oracle(prepared))
    assert len(poses) == 1
    assert np.linalg.norm(poses[0].t - np.asarray(target.t_m2c)) < 0.1 * bundle.objects[twice].diameter_mm


def test_object_not_in_view_gets_a_low_confidence(scene) -> None:
    frame, catalogue, twice = scene
    bundle, oracle = _oracle(frame, catalogue, np.random.default_rng(2))
    estimator = PoseEstimator(bundle, EstimatorConfig(ransac_iterations=3000))
    prepared = estimator.prepare(Frame(frame.rgb, frame.depth_mm, np.asarray(frame.K), 1.0), estimator.request())
    feats = oracle(prepared, hide={twice})  # the object's points look like clutter now
    poses, not_found, _ = estimator.solve(prepared, feats, estimator.request([twice]))
    assert not_found == [twice] or poses[0].confidence < estimator.reported_threshold
    # A present object in the same frame is still found with a high confidence.
    present = next(i.obj_id for i in frame.instances if i.obj_id != twice and i.visib_fract > 0.5)
    poses, _, _ = estimator.solve(prepared, feats, estimator.request([present]))
    assert poses and poses[0].confidence > estimator.reported_threshold


@pytest.mark.slow
def test_verifying_several_hypotheses_never_lowers_the_confidence(scene) -> None:
    """hypotheses=8 draws the same hypotheses as hypotheses=1 (same seed) and more, and keeps
    the most confident of its distinct best ones: on this frame no object loses confidence."""
    frame, catalogue, twice = scene
    bundle, oracle = _oracle(frame, catalogue, np.random.default_rng(4))
    one = PoseEstimator(bundle, EstimatorConfig(ransac_iterations=3000))
    several = PoseEstimator(bundle, EstimatorConfig(ransac_iterations=3000, hypotheses=8))
    ids = sorted({i.obj_id for i in frame.instances if i.visib_fract > 0.3})
    prepared = one.prepare(Frame(frame.rgb, frame.depth_mm, np.asarray(frame.K), 1.0), one.request(ids))
    feats = oracle(prepared)
    single, _, _ = one.solve(prepared, feats)
    verified, _, _ = several.solve(prepared, feats)
    assert [p.object_id for p in verified] == [p.object_id for p in single]
    for a, b in zip(single, verified):
        assert b.confidence >= a.confidence - 1e-9, (a.object_id, a.confidence, b.confidence)
    errors = [_errors([p], frame, bundle, p.object_id)[0] for p in verified]
    assert np.mean([e < 0.1 * bundle.objects[p.object_id].diameter_mm for e, p in zip(errors, verified)]) >= 0.75


@pytest.mark.slow
def test_objects_solved_in_threads_give_the_serial_answer(scene) -> None:
    """solve_threads=3 searches the objects concurrently: the same poses (to the rounding of
    multi-threaded reductions), confidences and not-found list as one thread, in the same order,
    and every stage timing still reported."""
    frame, catalogue, twice = scene
    bundle, oracle = _oracle(frame, catalogue, np.random.default_rng(5))
    serial = PoseEstimator(bundle, EstimatorConfig(ransac_iterations=2000, hypotheses=4))
    threaded = PoseEstimator(bundle, EstimatorConfig(ransac_iterations=2000, hypotheses=4, solve_threads=3))
    ids = [obj.id for obj in catalogue]
    request = serial.request(ids, max_instances=2, min_confidence=0.3, refine=True)
    prepared = serial.prepare(Frame(frame.rgb, frame.depth_mm, np.asarray(frame.K), 1.0), request)
    feats = oracle(prepared, hide={catalogue[0].id})  # one object reads as absent
    expected = serial.solve(prepared, feats)
    got = threaded.solve(prepared, feats)
    assert len(expected[0]) >= 3
    assert [(p.object_id, p.instance) for p in got[0]] == [(p.object_id, p.instance) for p in expected[0]]
    for a, b in zip(expected[0], got[0]):
        np.testing.assert_allclose(a.R, b.R, atol=1e-9)
        np.testing.assert_allclose(a.t, b.t, atol=1e-6)
        assert a.confidence == pytest.approx(b.confidence, abs=1e-9)
    assert got[1] == expected[1]
    checked = {"look_alikes"} if any(len(bundle.look_alikes(i)) for i in ids) else set()  # the can has one
    assert set(got[2]) == {"registration", "refine"} | checked and got[2]["registration"] > 0


def test_unknown_object_and_bad_arguments_raise(scene) -> None:
    frame, catalogue, _ = scene
    bundle, oracle = _oracle(frame, catalogue, np.random.default_rng(3))
    estimator = PoseEstimator(bundle)
    first = catalogue[0].id
    prepared = estimator.prepare(Frame(frame.rgb, frame.depth_mm, np.asarray(frame.K), 1.0), estimator.request([first]))
    feats = oracle(prepared)
    with pytest.raises(KeyError, match="unknown object id 42"):
        estimator.request([42])
    with pytest.raises(KeyError, match="unknown object id 42"):
        estimator.request([first], [Detection(42, (0.0, 0.0, 10.0, 10.0))])
    with pytest.raises(ValueError, match="max_instances"):
        estimator.request(max_instances=0)
    with pytest.raises(ValueError, match="min_confidence"):
        estimator.request(min_confidence=1.5)
    with pytest.raises(ValueError, match="rows"):
        estimator.solve(prepared, feats[:10])
    # A request the scene was not prepared for: another object, or a box it was not cut for.
    with pytest.raises(ValueError, match="not part of the prepared request"):
        estimator.solve(prepared, feats, estimator.request([catalogue[1].id]))
    with pytest.raises(ValueError, match="were not prepared"):
        estimator.solve(prepared, feats, estimator.request([first], [Detection(first, (0.0, 0.0, 10.0, 10.0))]))


def _box_of_most_visible(frame, obj_id: int) -> Detection:
    """The visible box of the frame's most visible instance of `obj_id`."""
    target = max((i for i in frame.instances if i.obj_id == obj_id), key=lambda i: i.visib_fract)
    return Detection(obj_id, tuple(float(v) for v in target.bbox_visib))


def _crop_bundle(bundle: ModelBundle) -> ModelBundle:
    import dataclasses

    pre = bundle.preprocess.model_copy(update={"crop_factor": 0.75})
    return dataclasses.replace(bundle, preprocess=pre)


def test_detection_crops_are_voxelised_from_the_full_resolution_cloud(scene) -> None:
    """A crop holds every occupied voxel of its sphere, as training crops do, not the ~1/10 of
    them that survive the frame's V_S sample."""
    from fcgf6d.geometry import backproject, fill_depth_holes, voxelize

    frame, catalogue, twice = scene
    bundle, oracle = _oracle(frame, catalogue, np.random.default_rng(5))
    det = _box_of_most_visible(frame, twice)
    rgbd = Frame(frame.rgb, frame.depth_mm, np.asarray(frame.K), 1.0)
    full = PoseEstimator(_crop_bundle(bundle), EstimatorConfig(ransac_iterations=3000))
    scene_full = full.prepare(rgbd, full.request([twice], [det]))
    (crop,) = scene_full.crops
    q = bundle.preprocess.voxel_mm

    # Independently: the full-resolution points of the sphere around the box points' median.
    cloud = backproject(fill_depth_holes(np.asarray(frame.depth_mm, np.float32), max_depth_mm=4000.0), rgbd.K)
    centre = np.median(cloud.points_mm[points_in_boxes(cloud.pixels, [det.bbox])], axis=0)
    radius = 0.75 * bundle.objects[twice].diameter_mm
    sphere = cloud.points_mm[((cloud.points_mm - centre) ** 2).sum(1) <= radius**2]
    assert len(crop.points_mm) == len(voxelize(sphere, q).representative) < bundle.preprocess.scene_points
    assert np.array_equal(crop.coords, np.floor(crop.points_mm / q).astype(np.int32))
    assert len(np.unique(crop.coords, axis=0)) == len(crop.coords)
    # The frame's own sample (an unboxed object asked for, searched in it) holds far fewer of the sphere's voxels.
    sampler = PoseEstimator(_crop_bundle(bundle), EstimatorConfig(ransac_iterations=3000, proposals=False))
    whole = sampler.prepare(rgbd, sampler.request(None, [det]))
    in_sphere = ((whole.points_mm - centre) ** 2).sum(1) <= radius**2
    assert whole.has_whole and 0 < 4 * in_sphere.sum() < len(crop.points_mm), (len(crop.points_mm), in_sphere.sum())

    # The network input per crop follows the crop; the pose is found inside the full crop.
    feats = full.scene_features([scene_full])[0]
    assert [len(f) for f in feats.crops] == [len(crop.points_mm)]
    feats.crops = [oracle(crop)]
    poses, _, _ = full.solve(scene_full, feats)
    assert len(poses) == 1
    assert _errors(poses, frame, bundle, twice)[0] < 0.1 * bundle.objects[twice].diameter_mm


def test_a_frame_whose_objects_all_have_crops_sends_only_the_crops_through_the_network(scene) -> None:
    """Told the objects `solve` will be asked for, `prepare` leaves out the whole-scene sample
    when each has a crop: the crops (and so the poses) are the same as with it, the network sees
    only them, and `solve` refuses an object it was not prepared for."""
    frame, catalogue, twice = scene
    bundle, oracle = _oracle(frame, catalogue, np.random.default_rng(5))
    det = _box_of_most_visible(frame, twice)
    other = next(i for i in sorted(bundle.objects) if i != twice)
    rgbd = Frame(frame.rgb, frame.depth_mm, np.asarray(frame.K), 1.0)
    # Without proposals (the whole-scene sample is the search region of unboxed objects).
    estimator = PoseEstimator(_crop_bundle(bundle), EstimatorConfig(ransac_iterations=3000, proposals=False))

    both = estimator.prepare(rgbd, estimator.request(None, [det]))
    crops_only = estimator.prepare(rgbd, estimator.request([bundle.objects[twice].name], [det]))
    assert both.has_whole and len(both.points_mm) > 1000
    assert not crops_only.has_whole and crops_only.points_mm.shape == (0, 3) and crops_only.coords.shape == (0, 3)
    (crop,), (crop_alone,) = both.crops, crops_only.crops
    assert np.array_equal(crop.points_mm, crop_alone.points_mm) and np.array_equal(crop.coords, crop_alone.coords)
    assert crops_only.network_points == len(crop.points_mm) < both.network_points
    # An object without a box still needs the whole scene.
    assert estimator.prepare(rgbd, estimator.request([twice, other], [det])).has_whole

    feats_both = estimator.scene_features([both])[0]
    feats_alone = estimator.scene_features([crops_only, both])[0]  # batched with another frame
    assert feats_alone.whole.shape == (0, FEATURE_DIM)
    torch.testing.assert_close(feats_alone.crops[0], feats_both.crops[0], atol=1e-5, rtol=1e-4)

    feats_alone.crops = [oracle(crop_alone)]
    poses, _, _ = estimator.solve(crops_only, feats_alone)
    assert len(poses) == 1 and _errors(poses, frame, bundle, twice)[0] < 0.1 * bundle.objects[twice].diameter_mm
    with pytest.raises(ValueError, match=rf"objects \[{other}\] are not part of the prepared request"):
        estimator.solve(crops_only, feats_alone, estimator.request([twice, other], [det]))
    with pytest.raises(ValueError, match=rf"objects \[{twice}\] were prepared with boxes"):
        estimator.solve(crops_only, feats_alone, estimator.request([twice]))


def test_objects_without_a_box_are_searched_around_their_proposals(scene) -> None:
    """With proposals (the default) an unboxed object gets proposal crops instead of the
    whole-scene sample; the boxed object keeps its box crop, and the solve answers both."""
    frame, catalogue, twice = scene
    bundle, oracle = _oracle(frame, catalogue, np.random.default_rng(5))
    det = _box_of_most_visible(frame, twice)
    other = next(i.obj_id for i in sorted(frame.instances, key=lambda i: -i.visib_fract) if i.obj_id != twice)
    rgbd = Frame(frame.rgb, frame.depth_mm, np.asarray(frame.K), 1.0)
    estimator = _OracleCrops(_crop_bundle(bundle), EstimatorConfig(ransac_iterations=3000), oracle)
    mixed = estimator.prepare(rgbd, estimator.request([twice, other], [det]))
    assert not mixed.has_whole and mixed.proposals is not None and set(mixed.proposals) == {other}
    assert [c.object_id for c in mixed.crops] == [twice, other]  # the box crop first, then the best proposal
    assert mixed.crops[0].bbox == det.bbox
    feats = SceneFeatures(whole=torch.zeros((0, FEATURE_DIM)), crops=[oracle(c) for c in mixed.crops])
    poses, not_found, solved = estimator.solve(mixed, feats)
    timings = estimator.stage_timings(mixed, solved)
    assert "proposal_crops" in solved and "proposals" not in solved  # prepare timed the proposals
    assert list(timings)[:3] == ["preprocess", "proposals", "network"] and timings["proposals"] > 0
    found = {p.object_id: p for p in poses}
    assert twice in found and _errors([found[twice]], frame, bundle, twice)[0] < 0.1 * bundle.objects[twice].diameter_mm
    assert other in found or other in not_found


class _OracleCrops(PoseEstimator):
    """The estimator with the oracle in place of the scene network for the crops it cuts itself
    (fallback and proposal crops), as the tests above put it in place for the first pass."""

    def __init__(self, bundle: ModelBundle, cfg: EstimatorConfig, oracle) -> None:
        super().__init__(bundle, cfg)
        self.oracle = oracle

    def _cloud_features(self, clouds):
        return [self.oracle(cloud) for cloud in clouds]


def test_a_doubtful_crop_falls_back_to_crops_at_other_centres(scene) -> None:
    """A first crop whose features carry no signal (random) gives no pose or a doubtful one; with
    `fallback` the crops at the fallback centres (oracle features) find the object and replace
    it, their cut and network pass timed as `fallback`. A confident first pose is left alone."""
    frame, catalogue, twice = scene
    bundle, oracle = _oracle(frame, catalogue, np.random.default_rng(6))
    bundle = _crop_bundle(bundle)
    det = _box_of_most_visible(frame, twice)
    rgbd = Frame(frame.rgb, frame.depth_mm, np.asarray(frame.K), 1.0)
    diameter = bundle.objects[twice].diameter_mm
    answers = {}
    for fallback in (False, True):
        estimator = _OracleCrops(
            bundle, EstimatorConfig(ransac_iterations=3000, matching_top_k=1, hypotheses=1, sampling="uniform", fallback=fallback), oracle
        )
        prepared = estimator.prepare(rgbd, estimator.request([twice], [det]))
        assert (prepared.crop_source is not None) == fallback
        for first_pass in ("random", "oracle"):
            feats = estimator.scene_features([prepared])[0]  # the oracle, through _cloud_features
            if first_pass == "random":
                noise = np.random.default_rng(7).normal(size=(len(prepared.crops[0].points_mm), FEATURE_DIM))
                feats.crops = [torch.from_numpy((noise / np.sqrt(FEATURE_DIM)).astype(np.float32))]
            poses, _, timings = estimator.solve(prepared, feats)
            assert ("fallback" in timings) == fallback, timings
            answers[fallback, first_pass] = (poses[0] if poses else None, timings.get("fallback"))
    threshold = PoseEstimator(bundle).reported_threshold
    wrong, _ = answers[False, "random"]
    assert wrong is None or (wrong.confidence < threshold and _errors([wrong], frame, bundle, twice)[0] > 0.1 * diameter)
    rescued, fallback_ms = answers[True, "random"]
    assert rescued.confidence > threshold and _errors([rescued], frame, bundle, twice)[0] < 0.1 * diameter
    assert fallback_ms > 0.0
    (confident, _), (kept, untouched_ms) = answers[False, "oracle"], answers[True, "oracle"]
    assert confident.confidence > threshold and untouched_ms == 0.0
    # The same pose (the oracle's clutter features are fresh draws on each call).
    np.testing.assert_allclose(kept.R, confident.R, atol=1e-9)
    np.testing.assert_allclose(kept.t, confident.t, atol=1e-6)


def _count_policy_passes(estimator: PoseEstimator) -> list[list[int]]:
    """Record the object ids of each network pass the search policy makes after round 0."""
    passes: list[list[int]] = []
    network = estimator._cloud_features

    def counted(clouds):
        passes.append([c.object_id for c in clouds])
        return network(clouds)

    estimator.policy.network = counted
    return passes


@pytest.mark.parametrize("crop_passes", [1, 3])
def test_each_round_of_extra_crops_goes_through_in_crop_passes(scene, crop_passes: int) -> None:
    """The crops a round asks for (a doubtful box's fallback crops, an unsettled unboxed object's
    next proposal) go through the scene network together: one batched pass per round with
    `crop_passes` 1, at most that many consecutive passes otherwise (the searches overlap them)."""
    frame, catalogue, twice = scene
    bundle, oracle = _oracle(frame, catalogue, np.random.default_rng(8))
    det = _box_of_most_visible(frame, twice)
    other = next(i.obj_id for i in sorted(frame.instances, key=lambda i: -i.visib_fract) if i.obj_id != twice)
    rgbd = Frame(frame.rgb, frame.depth_mm, np.asarray(frame.K), 1.0)
    # Never settled (no confidence reaches 1): the unboxed object asks for its second proposal.
    # Mutual matching of random features gives the box no pose or a doubtful one: it falls back.
    cfg = EstimatorConfig(
        ransac_iterations=3000,
        matching_top_k=1,
        hypotheses=1,
        sampling="uniform",
        proposals_per_object=2,
        proposals_per_neutral_object=2,
        proposal_stop_confidence=1.0,
        crop_passes=crop_passes,
    )
    estimator = _OracleCrops(_crop_bundle(bundle), cfg, oracle)
    prepared = estimator.prepare(rgbd, estimator.request([twice, other], [det]))
    assert len(prepared.proposals[other]) == 2
    noise = np.random.default_rng(9).normal(size=(len(prepared.crops[0].points_mm), FEATURE_DIM))
    feats = SceneFeatures(
        whole=torch.zeros((0, FEATURE_DIM)),
        crops=[torch.from_numpy((noise / np.sqrt(FEATURE_DIM)).astype(np.float32)), oracle(prepared.crops[1])],
    )
    passes = _count_policy_passes(estimator)
    _, _, timings = estimator.solve(prepared, feats)
    fallback_crops = len(cfg.fallback_ray_quantiles) + len(cfg.fallback_depth_bands)
    assert 1 <= len(passes) <= crop_passes, passes  # fallback and the next proposal, in one round
    assert sorted(i for p in passes for i in p) == sorted([twice] * fallback_crops + [other]), passes
    assert timings["fallback"] > 0.0 and timings["proposal_crops"] > 0.0


def _unsettled_box_free_search(bundle, oracle, rgbd: Frame, asked: list[int], **settings):
    """The search of `asked` without boxes, 2 proposals each and nothing ever settled (stop at
    1.0), with the oracle for every crop: (prepared scene, regions, object ids per extra pass)."""
    # Few RANSAC iterations: nothing settles at 1.0 whatever the poses, and only the crops count here.
    cfg = EstimatorConfig(
        ransac_iterations=200, proposals_per_object=2, proposals_per_neutral_object=2, proposal_stop_confidence=1.0, **settings
    )
    estimator = _OracleCrops(_crop_bundle(bundle), cfg, oracle)
    prepared = estimator.prepare(rgbd, estimator.request(asked))
    feats = estimator.scene_features([prepared])[0]
    calls = _count_policy_passes(estimator)
    regions, _ = estimator.policy.search(prepared, feats, [(bundle.objects[i], None) for i in asked], 1, 0.0, False)
    return prepared, regions, calls


def test_later_proposals_need_colour_evidence(scene) -> None:
    """A later-ranked proposal whose colour score is below `proposal_min_score` is not searched:
    the unsettled object stops at its first crop, and no extra crop goes through the network."""
    frame, catalogue, twice = scene
    bundle, oracle = _oracle(frame, catalogue, np.random.default_rng(10))
    rgbd = Frame(frame.rgb, frame.depth_mm, np.asarray(frame.K), 1.0)
    asked = sorted({i.obj_id for i in frame.instances})
    passes: dict[float, int] = {}
    for min_score in (-1e9, 1e9):
        prepared, regions, calls = _unsettled_box_free_search(bundle, oracle, rgbd, asked, proposal_min_score=min_score)
        passes[min_score] = sum(len(objects) for objects in calls)
        searched = {oid: len(r) for oid, r in regions.items()}
        if min_score > 0:
            assert all(n == 1 for n in searched.values()), searched
    with_second = sum(1 for oid in asked if len(prepared.proposals[oid]) > 1)
    assert passes[-1e9] == with_second > 0 and passes[1e9] == 0, passes


def test_a_callers_nested_setting_keeps_the_checkpoints_other_tuned_fields(scene) -> None:
    """A checkpoint tunes `proposal.box_radius`; a caller that sets another proposal field (the
    service's POSE_ESTIMATOR__PROPOSAL__*) overrides only that field, not the whole section."""
    import dataclasses

    frame, catalogue, _ = scene
    bundle, _ = _oracle(frame, catalogue, np.random.default_rng(0))
    tuned = dataclasses.replace(bundle, manifest={"estimator": {"hypotheses": 4, "proposal": {"box_radius": 0.4, "chroma_bins": 16}}})
    cfg = PoseEstimator(tuned, EstimatorConfig.model_validate({"proposal": {"chroma_bins": 24}})).cfg
    assert (cfg.proposal.box_radius, cfg.proposal.chroma_bins, cfg.hypotheses) == (0.4, 24, 4)
    assert PoseEstimator(tuned).cfg.proposal.chroma_bins == 16


@pytest.mark.slow
def test_scene_exclusion_keeps_a_second_object_off_a_surface_that_a_first_one_explains(scene) -> None:
    """A twin (a catalogue entry with another object's model and features) poses exactly onto that
    object: without exclusion both answer the same pose; with `proposal_exclusion_share` the twin's
    pose there is excluded (a tie goes to the lower id), so the twin searches on and answers
    elsewhere or not at all, while the object keeps its answer."""
    import dataclasses

    frame, catalogue, twice = scene
    target = next(i.obj_id for i in sorted(frame.instances, key=lambda i: -i.visib_fract) if i.obj_id != twice)
    twin = 99
    rgbd = Frame(frame.rgb, frame.depth_mm, np.asarray(frame.K), 1.0)
    answers = {}
    for share in (None, 0.3):
        bundle, oracle = _oracle(frame, catalogue, np.random.default_rng(12))  # the same features both times
        bundle.objects[twin] = dataclasses.replace(bundle.objects[target], id=twin, name="twin")
        estimator = _OracleCrops(_crop_bundle(bundle), EstimatorConfig(ransac_iterations=3000, proposal_exclusion_share=share), oracle)
        prepared = estimator.prepare(rgbd, estimator.request([target, twin]))
        feats = estimator.scene_features([prepared])[0]
        poses, not_found, _ = estimator.solve(prepared, feats)
        answers[share] = ({p.object_id: p for p in poses}, not_found)
    diameter = bundle.objects[target].diameter_mm
    (alone, _), (excluded, not_found) = answers[None], answers[0.3]
    assert _errors([alone[target]], frame, bundle, target)[0] < 0.1 * diameter
    assert np.linalg.norm(alone[twin].t - alone[target].t) < 0.1 * diameter  # the twin on the object
    assert min(alone[target].confidence, alone[twin].confidence) >= 0.7  # both could settle their search
    assert np.allclose(excluded[target].R, alone[target].R) and np.allclose(excluded[target].t, alone[target].t)
    assert twin in not_found or np.linalg.norm(excluded[twin].t - excluded[target].t) > 0.5 * diameter


def test_proposals_per_instance_gives_an_object_asked_for_more_instances_more_proposals(scene) -> None:
    """With `proposals_per_instance` an object asked for k instances gets k times its proposals, the
    first ones the same as for one instance; other objects and the flag's absence change nothing."""
    frame, catalogue, twice = scene
    bundle, _ = _oracle(frame, catalogue, np.random.default_rng(13))
    rgbd = Frame(frame.rgb, frame.depth_mm, np.asarray(frame.K), 1.0)
    asked = sorted({i.obj_id for i in frame.instances})
    settings = dict(proposals_per_object=2, proposals_per_neutral_object=2)
    plain = PoseEstimator(_crop_bundle(bundle), EstimatorConfig(**settings, proposals_per_instance=False))
    scaled = PoseEstimator(_crop_bundle(bundle), EstimatorConfig(**settings, proposals_per_instance=True))
    one = scaled.prepare(rgbd, scaled.request(asked))
    unscaled = plain.prepare(rgbd, plain.request(asked, max_instances=3))
    per_object = scaled.prepare(rgbd, scaled.request(asked, instances={twice: 3}))
    everyone = scaled.prepare(rgbd, scaled.request(asked, max_instances=2))
    counts = {oid: len(p) for oid, p in one.proposals.items()}
    assert set(counts.values()) == {2}
    assert {oid: len(p) for oid, p in unscaled.proposals.items()} == counts
    assert {oid: len(p) for oid, p in per_object.proposals.items()} == {**counts, twice: 6}
    assert {oid: len(p) for oid, p in everyone.proposals.items()} == dict.fromkeys(counts, 4)
    first = [p.centre_mm for p in one.proposals[twice]]
    assert all(np.allclose(a, p.centre_mm) for a, p in zip(first, per_object.proposals[twice]))
