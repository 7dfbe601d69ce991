"""fcgf6d.registration: RANSAC backends, refit, ICP, visible-surface evidence, confidence model."""

from __future__ import annotations


import numpy as np
import open3d as o3d
import pytest
import torch
from scipy.spatial.transform import Rotation

from fcgf6d.objects import ObjectModel, load_catalogue, sample_surface
from fcgf6d.registration import (
    FEATURE_NAMES,
    ConfidenceModel,
    RegistrationConfig,
    confidence_features,
    kabsch,
    point_spacing_mm,
    refine_icp,
    refit_batch,
    register,
    register_hypotheses,
    roc_auc,
    visible_surface_agreement,
)
from fcgf6d.registration.ransac_torch import (
    _distinct,
    _inlier_counts,
    _truncated_costs,
    ransac_torch,
)
from fcgf6d.registration.residuals import hypothesis_coefficients, residual_features, weighted_moments
from fcgf6d.registration.sampling import compatible_triples
from paths import LMO_MODELS

pytestmark = pytest.mark.unit

K_LMO = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])
BACKENDS = ["torch", "open3d"]


def _rotation_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(Rotation.from_matrix(a @ b.T).magnitude()))


@pytest.fixture(scope="module")
def ape() -> ObjectModel:
    return load_catalogue(LMO_MODELS, object_ids=[1])[0]


@pytest.fixture(scope="module")
def ape_points(ape: ObjectModel) -> tuple[np.ndarray, np.ndarray]:
    points, _, normals = sample_surface(ape, 2048, np.random.default_rng(0))
    return points.astype(np.float64), normals.astype(np.float64)


@pytest.fixture(scope="module")
def pose() -> tuple[np.ndarray, np.ndarray]:
    return Rotation.from_euler("xyz", [30, -20, 60], degrees=True).as_matrix(), np.array([20.0, -10.0, 600.0])


def _render_depth(obj: ObjectModel, R: np.ndarray, t: np.ndarray, K: np.ndarray, h: int = 480, w: int = 640) -> np.ndarray:
    """(H, W) float32 z-depth in mm of the posed mesh (0 = background), by ray casting."""
    mesh = o3d.t.geometry.TriangleMesh()
    mesh.vertex.positions = o3d.core.Tensor((obj.vertices.astype(np.float64) @ R.T + t).astype(np.float32))
    mesh.triangle.indices = o3d.core.Tensor(obj.faces.astype(np.int32))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(mesh)
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    # Directions with z = 1, so the hit distance is the z-depth.
    d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones((h, w))], axis=-1)
    rays = np.concatenate([np.zeros_like(d), d], axis=-1).astype(np.float32)
    hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    return np.where(np.isfinite(hit), hit, 0.0).astype(np.float32)


def _correspondences(
    src: np.ndarray, R: np.ndarray, t: np.ndarray, n_pairs: int, inlier_ratio: float, noise_mm: float, seed: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Scene = posed src + noise; pairs: the first inlier_ratio share correct, the rest random."""
    rng = np.random.default_rng(seed)
    dst = src @ R.T + t + rng.normal(0.0, noise_mm, src.shape)
    obj_idx = rng.choice(len(src), n_pairs, replace=False)
    scene_idx = obj_idx.copy()
    n_in = int(round(inlier_ratio * n_pairs))
    scene_idx[n_in:] = rng.integers(0, len(src), n_pairs - n_in)
    return dst, np.stack([obj_idx, scene_idx], 1), np.arange(n_in)


# ---------------------------------------------------------------------------------------------
# RANSAC + refit


@pytest.mark.parametrize("backend", BACKENDS)
def test_exact_recovery_from_perfect_correspondences(backend: str, ape_points, pose) -> None:
    src, _ = ape_points
    R, t = pose
    dst, pairs, _ = _correspondences(src, R, t, 300, 1.0, 0.0, seed=1)
    reg = register(src, dst, pairs, RegistrationConfig(backend=backend, max_iterations=1000))
    assert reg.ok and reg.inlier_count == 300 and reg.inlier_ratio == 1.0
    assert np.abs(reg.R - R).max() < 1e-6
    assert np.abs(reg.t - t).max() < 1e-4
    assert reg.rmse_mm < 1e-6
    assert reg.R.dtype == np.float64 and reg.t.shape == (3,)


@pytest.mark.parametrize("backend", BACKENDS)
def test_recovery_with_half_outliers(backend: str, ape_points, pose) -> None:
    src, _ = ape_points
    R, t = pose
    dst, pairs, true_inliers = _correspondences(src, R, t, 400, 0.5, 0.3, seed=2)
    reg = register(src, dst, pairs, RegistrationConfig(backend=backend, max_iterations=5000, seed=3))
    assert reg.ok
    assert _rotation_deg(reg.R, R) < 1.0
    assert np.linalg.norm(reg.t - t) < 1.0
    # Nearly all true inliers found; random outliers land within 4 mm only by chance.
    found = set(reg.inlier_pairs.tolist())
    assert len(found & set(true_inliers.tolist())) >= 0.97 * len(true_inliers)
    assert reg.inlier_count <= len(true_inliers) + 10
    assert 0 < reg.rmse_mm < 4.0
    assert reg.iterations < 5000  # stopped early at 50 % inliers


def test_backends_agree_on_easy_case(ape_points, pose) -> None:
    src, _ = ape_points
    R, t = pose
    dst, pairs, _ = _correspondences(src, R, t, 500, 0.3, 0.5, seed=4)
    results = [register(src, dst, pairs, RegistrationConfig(backend=b, max_iterations=20000)) for b in BACKENDS]
    assert all(r.ok for r in results)
    a, b = results
    assert _rotation_deg(a.R, b.R) < 0.2 and np.linalg.norm(a.t - b.t) < 0.2
    assert abs(a.inlier_count - b.inlier_count) <= 2


def test_hypotheses_keep_a_runner_up_that_the_depth_image_prefers(ape_points, pose, rendered) -> None:
    """The most-inlier pose is a wrong one that is not in the depth image; the true pose has
    fewer inliers. Both come back, the wrong one first; the visible-surface evidence of the
    confidence ranks the true one higher."""
    src, normals = ape_points
    R, t = pose
    R_wrong = Rotation.from_euler("y", 120, degrees=True).as_matrix() @ R
    t_wrong = t + np.array([60.0, 0.0, 0.0])
    rng = np.random.default_rng(8)
    dst_true = src @ R.T + t + rng.normal(0, 0.3, src.shape)
    dst_wrong = src @ R_wrong.T + t_wrong + rng.normal(0, 0.3, src.shape)
    dst = np.vstack([dst_true, dst_wrong, rng.uniform(dst_true.min(0), dst_true.max(0), src.shape)])
    n = len(src)
    pick = rng.choice(n, 600, replace=False)
    pairs = np.concatenate(
        [
            np.stack([pick[:150], pick[:150]], 1),  # true pose: 150 inliers
            np.stack([pick[150:400], n + pick[150:400]], 1),  # wrong pose: 250 inliers
            np.stack([pick[400:], 2 * n + rng.integers(0, n, 200)], 1),  # outliers
        ]
    )
    cfg = RegistrationConfig(max_iterations=20000, seed=1, hypotheses=4)
    found = register_hypotheses(src, dst, pairs, cfg)
    assert 2 <= len(found) <= 4 and all(r.ok for r in found)
    assert _rotation_deg(found[0].R, R_wrong) < 1.0 and found[0].inlier_count >= 240
    true_hits = [i for i, r in enumerate(found) if _rotation_deg(r.R, R) < 1.0 and np.linalg.norm(r.t - t) < 1.0]
    assert len(true_hits) == 1 and 140 <= found[true_hits[0]].inlier_count <= 160
    # The first one is what register() returns, a one-hypothesis search (to rounding: the
    # refits run batched, and a GEMM's rounding depends on the batch size).
    single = register(src, dst, pairs, cfg)
    np.testing.assert_allclose(single.R, found[0].R, atol=1e-12)
    np.testing.assert_allclose(single.t, found[0].t, atol=1e-9)
    assert single.inlier_count == found[0].inlier_count
    assert len(register_hypotheses(src, dst, pairs, cfg.model_copy(update={"hypotheses": 1}))) == 1
    # Distinct: no two returned poses move the object points by less than the inlier distance.
    for i, a in enumerate(found):
        for b in found[i + 1 :]:
            assert np.max(np.linalg.norm(src @ (a.R - b.R).T + (a.t - b.t), axis=1)) >= cfg.inlier_distance_mm
    model = ConfidenceModel.default()
    conf = [float(model(confidence_features(r, src, normals, r.R, r.t, rendered, K_LMO, tol_mm=4.0))) for r in found]
    assert conf[true_hits[0]] == max(conf) > conf[0] + 0.2, conf
    # Open3D gives its single pose.
    assert len(register_hypotheses(src, dst, pairs, cfg.model_copy(update={"backend": "open3d"}))) == 1


def test_pool_suppression_keeps_the_cheapest_of_each_pose() -> None:
    """Three poses, each drawn several times with mm-sized scatter: one member per pose survives,
    the cheapest of its copies, in cost order; the limit caps the pool."""
    rng = np.random.default_rng(0)
    centres = [(Rotation.from_euler("z", a, degrees=True).as_matrix(), np.array([a, 0.0, 0.0])) for a in (0.0, 40.0, 90.0)]
    rot, trans, costs = [], [], []
    for pose_index, (R, t) in enumerate(centres):
        for copy in range(5):
            jitter = Rotation.from_rotvec(rng.normal(0, 0.002, 3)).as_matrix()
            rot.append(jitter @ R)
            trans.append(t + rng.normal(0, 0.3, 3))
            costs.append(10.0 * (pose_index + 1) + copy)  # pose 0 cheapest; copy 0 cheapest of each
    rot_t, trans_t = torch.tensor(np.array(rot)), torch.tensor(np.array(trans))
    cost_t = torch.tensor(costs, dtype=torch.float64)
    kept = _distinct(cost_t, rot_t, trans_t, radius=30.0, min_shift=8.0, limit=10)
    assert kept.tolist() == [0, 5, 10]
    assert _distinct(cost_t, rot_t, trans_t, radius=30.0, min_shift=8.0, limit=2).tolist() == [0, 5]
    # No suppression radius: every hypothesis is distinct, in cost order.
    assert _distinct(cost_t, rot_t, trans_t, radius=30.0, min_shift=0.0, limit=100).tolist() == sorted(range(15), key=costs.__getitem__)


def test_torch_backend_is_deterministic_and_takes_tensors(ape_points, pose) -> None:
    src, _ = ape_points
    R, t = pose
    dst, pairs, _ = _correspondences(src, R, t, 400, 0.1, 0.5, seed=5)
    cfg = RegistrationConfig(backend="torch", max_iterations=20000, seed=7, batch_size=512)
    a = register(src, dst, pairs, cfg)
    b = register(torch.from_numpy(src).float(), torch.from_numpy(dst).float(), torch.from_numpy(pairs), cfg)
    assert a.ok and b.ok
    np.testing.assert_array_equal(a.inlier_pairs, b.inlier_pairs)
    np.testing.assert_allclose(a.R, b.R, atol=1e-5)
    assert _rotation_deg(a.R, R) < 1.0 and np.linalg.norm(a.t - t) < 1.0


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("n_pairs", [0, 1, 2])
def test_too_few_pairs_fail_softly(backend: str, n_pairs: int) -> None:
    src = np.random.default_rng(0).normal(size=(10, 3)) * 50
    pairs = np.stack([np.arange(n_pairs), np.arange(n_pairs)], 1).reshape(-1, 2)
    reg = register(src, src + 5.0, pairs, RegistrationConfig(backend=backend))
    assert not reg.ok
    np.testing.assert_array_equal(reg.R, np.eye(3))
    np.testing.assert_array_equal(reg.t, np.zeros(3))
    assert reg.inlier_count == 0 and len(reg.inlier_pairs) == 0


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("shape", ["point", "line"])
def test_degenerate_geometry_fails_softly(backend: str, shape: str) -> None:
    rng = np.random.default_rng(1)
    if shape == "point":
        src = np.tile([[10.0, 20.0, 30.0]], (50, 1))
    else:  # collinear: the rotation about the line is undetermined
        src = np.outer(rng.uniform(-50, 50, 50), [1.0, 2.0, -1.0])
    dst = src + np.array([1.0, 2.0, 500.0])
    pairs = np.stack([np.arange(50), np.arange(50)], 1)
    reg = register(src, dst, pairs, RegistrationConfig(backend=backend, max_iterations=500))
    assert not reg.ok
    np.testing.assert_array_equal(reg.R, np.eye(3))


def test_bad_shapes_raise() -> None:
    pts = np.zeros((5, 3))
    with pytest.raises(ValueError, match="src_points_mm"):
        register(np.zeros((5, 2)), pts, np.zeros((3, 2), int), RegistrationConfig())
    with pytest.raises(ValueError, match="pairs"):
        register(pts, pts, np.zeros((3, 3), int), RegistrationConfig())
    with pytest.raises(ValueError, match="outside"):
        register(pts, pts, np.array([[0, 0], [1, 5], [2, 2]]), RegistrationConfig())


def test_inlier_counts_by_matrix_product_match_direct() -> None:
    g = torch.Generator().manual_seed(0)
    src = torch.randn(300, 3, generator=g) * 40
    dst = src + torch.randn(300, 3, generator=g) * 3
    # Near-identity hypotheses give counts in a useful range.
    rot = torch.from_numpy(Rotation.from_rotvec(np.random.default_rng(0).normal(0, 0.02, (64, 3))).as_matrix()).float()
    trans = torch.randn(64, 3, generator=g)
    buffer = torch.empty(7 * 300)
    counts = _inlier_counts(hypothesis_coefficients(rot, trans), residual_features(src, dst), 16.0, 7, buffer)
    direct = ((src @ rot.transpose(1, 2) + trans[:, None] - dst).square().sum(2) < 16.0).sum(1)
    assert (counts - direct).abs().max() <= 1  # float32 rounding may flip a residual at 4 mm
    assert (counts == direct).float().mean() > 0.9 and direct.max() > 50
    costs = _truncated_costs(hypothesis_coefficients(rot, trans), residual_features(src, dst), 16.0, 5, buffer)
    direct_costs = (src @ rot.transpose(1, 2) + trans[:, None] - dst).square().sum(2).clamp(max=16.0).sum(1)
    torch.testing.assert_close(costs, direct_costs, rtol=1e-4, atol=0.5)


def test_refit_corrects_a_hypothesis_off_by_degrees(ape_points, pose) -> None:
    # A 3-point fit can be degrees off while every inlier still lies within 4 mm; the
    # least-squares refit on those inliers must pull it back even if a marginal inlier drops.
    src, _ = ape_points
    R, t = pose
    dst, pairs, _ = _correspondences(src, R, t, 300, 0.6, 0.3, seed=8)
    s, d = src[pairs[:, 0]], dst[pairs[:, 1]]
    off = Rotation.from_rotvec([0.0, 0.0, np.radians(2.0)]).as_matrix() @ R
    rots, transs, inliers = refit_batch(s, d, off[None], t[None], 4.0, iterations=5)
    rot, trans, inlier = rots[0], transs[0], inliers[0]
    assert _rotation_deg(rot, R) < 0.1 and np.linalg.norm(trans - t) < 0.2
    assert inlier.sum() >= 175


def test_refit_batch_refits_each_pose_as_if_alone(ape_points, pose) -> None:
    # A batch of starts (near the truth, degrees off, a pose with too few inliers) gives each pose
    # what refitting it alone gives: no pose's inliers leak into another's solve.
    src, _ = ape_points
    R, t = pose
    dst, pairs, _ = _correspondences(src, R, t, 400, 0.5, 0.5, seed=9)
    s, d = src[pairs[:, 0]], dst[pairs[:, 1]]
    tilts = [0.5, 2.0, -3.0, 40.0]
    rots = np.stack([Rotation.from_rotvec([0.0, np.radians(a), 0.0]).as_matrix() @ R for a in tilts])
    transs = np.stack([t, t + [1.0, 0.0, 0.0], t, t + [0.0, 80.0, 0.0]])
    rot_b, trans_b, inlier_b = refit_batch(s, d, rots, transs, 4.0, iterations=5)
    assert rot_b.shape == (4, 3, 3) and trans_b.shape == (4, 3) and inlier_b.shape == (4, 400)
    for i in range(4):
        rot_1, trans_1, inlier_1 = refit_batch(s, d, rots[i : i + 1], transs[i : i + 1], 4.0, iterations=5)
        np.testing.assert_allclose(rot_b[i], rot_1[0], atol=1e-12)
        np.testing.assert_allclose(trans_b[i], trans_1[0], atol=1e-9)
        assert (inlier_b[i] == inlier_1[0]).all()
    for i in range(3):  # the near starts converge onto the truth, with the correct pairs as inliers
        assert _rotation_deg(rot_b[i], R) < 0.2 and np.linalg.norm(trans_b[i] - t) < 0.5
        assert inlier_b[i, :200].mean() > 0.95
    # The far start has (almost) no inliers: it is returned as it came.
    assert inlier_b[3].sum() < 3
    np.testing.assert_allclose(rot_b[3], rots[3], atol=1e-12)
    np.testing.assert_allclose(trans_b[3], transs[3], atol=1e-9)
    with pytest.raises(ValueError, match=r"\(B, 3, 3\)"):
        refit_batch(s, d, rots[0], transs[0], 4.0, iterations=5)


@pytest.mark.parametrize("inlier_ratio", [0.1, 0.3])
def test_lazy_refits_keep_the_poses_of_refitting_every_candidate(ape_points, pose, inlier_ratio: float) -> None:
    # register_hypotheses refits the first 1.5 x hypotheses candidates, the rest only when too
    # few are ok and distinct: the same poses as refitting all of RANSAC's candidates at once.
    # Both cases need the second batch: at 0.1 it finds its 8 there, at 0.3 fewer than 8 at all.
    src, _ = ape_points
    R, t = pose
    dst, pairs, _ = _correspondences(src, R, t, 600, inlier_ratio, 0.5, seed=4)
    cfg = RegistrationConfig(hypotheses=8, max_iterations=1500)
    s, d = src[pairs[:, 0]], dst[pairs[:, 1]]
    found = ransac_torch(torch.as_tensor(s, dtype=torch.float32), torch.as_tensor(d, dtype=torch.float32), cfg)
    starts_R, starts_t = found.candidates_R.double().numpy(), found.candidates_t.double().numpy()
    assert len(starts_R) > 12
    rots, transs, inliers = refit_batch(s, d, starts_R, starts_t, cfg.inlier_distance_mm, cfg.refit_iterations)
    expected: list[tuple[np.ndarray, np.ndarray]] = []
    needed = 0  # candidates looked at until the 8th pose (or all of them)
    for rot, trans, inlier in zip(rots, transs, inliers):
        if len(expected) == 8:
            break
        needed += 1
        distinct = all(np.max(np.linalg.norm(s @ (rot - r).T + (trans - tt), axis=1)) >= cfg.inlier_distance_mm for r, tt in expected)
        if inlier.sum() >= cfg.min_inliers and distinct:
            expected.append((rot, trans))
    got = register_hypotheses(src, dst, pairs, cfg)
    assert len(got) == len(expected) >= 1
    for reg, (rot, trans) in zip(got, expected):
        np.testing.assert_allclose(reg.R, rot, atol=1e-12)
        np.testing.assert_allclose(reg.t, trans, atol=1e-9)
    assert needed > 12  # the first batch of refits did not suffice


def test_weighted_moments_match_direct_sums() -> None:
    g = torch.Generator().manual_seed(1)
    src, dst = torch.randn(50, 3, generator=g, dtype=torch.float64), torch.randn(50, 3, generator=g, dtype=torch.float64)
    weights = (torch.rand(4, 50, generator=g, dtype=torch.float64) > 0.5).to(torch.float64)
    n, sum_src, sum_dst, sum_src_dst = weighted_moments(weights, residual_features(src, dst))
    torch.testing.assert_close(n, weights.sum(1))
    torch.testing.assert_close(sum_src, weights @ src)
    torch.testing.assert_close(sum_dst, weights @ dst)
    torch.testing.assert_close(sum_src_dst, torch.einsum("bk,ki,kj->bij", weights, src, dst))


def test_ransac_torch_without_valid_hypothesis() -> None:
    pts = torch.zeros(20, 3)
    found = ransac_torch(pts, pts, RegistrationConfig(max_iterations=300))
    assert found.count == 0 and found.iterations == 300


def test_kabsch_weighted_and_proper() -> None:
    rng = np.random.default_rng(3)
    R = Rotation.random(random_state=3).as_matrix()
    src = rng.normal(size=(40, 3)) * 30
    dst = src @ R.T + [5.0, -3.0, 100.0]
    dst[30:] += rng.normal(size=(10, 3)) * 50  # outliers, weight 0
    w = np.r_[np.ones(30), np.zeros(10)]
    rot, trans = kabsch(torch.from_numpy(src)[None], torch.from_numpy(dst)[None], torch.from_numpy(w)[None])
    np.testing.assert_allclose(rot[0].numpy(), R, atol=1e-10)
    np.testing.assert_allclose(trans[0].numpy(), [5.0, -3.0, 100.0], atol=1e-8)
    # A mirrored target must still give a proper rotation (det +1), not the reflection.
    mirrored = src * np.array([1.0, 1.0, -1.0])
    rot, _ = kabsch(torch.from_numpy(src)[None], torch.from_numpy(mirrored)[None])
    assert np.linalg.det(rot[0].numpy()) == pytest.approx(1.0)


# ---------------------------------------------------------------------------------------------
# ICP and visible-surface evidence


@pytest.fixture(scope="module")
def rendered(ape: ObjectModel, pose) -> np.ndarray:
    R, t = pose
    return _render_depth(ape, R, t, K_LMO)


def _depth_points(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    rows, cols = np.nonzero(depth > 0)
    z = depth[rows, cols].astype(np.float64)
    return np.stack([(cols - K[0, 2]) * z / K[0, 0], (rows - K[1, 2]) * z / K[1, 1], z], axis=1)


def test_icp_converges_from_small_perturbation(ape_points, pose, rendered) -> None:
    src, normals = ape_points
    R, t = pose
    scene = _depth_points(rendered, K_LMO)
    clutter = np.random.default_rng(4).uniform([-300, -300, 400], [300, 300, 900], (5000, 3))
    start_R = Rotation.from_euler("xyz", [2.0, -1.5, 1.0], degrees=True).as_matrix() @ R
    start_t = t + np.array([2.0, -2.0, 3.0])
    result = refine_icp(src, normals, np.vstack([scene, clutter]), start_R, start_t, max_distance_mm=5.0, iterations=30)
    assert _rotation_deg(result.R, R) < 0.5 < _rotation_deg(start_R, R)
    assert np.linalg.norm(result.t - t) < 0.5
    assert result.fitness > 0.7
    # Nothing near the object: the pose comes back unchanged with fitness 0.
    far = refine_icp(src, normals, clutter[:2] + 5000.0, start_R, start_t, max_distance_mm=5.0)
    assert far.fitness == 0.0 and np.array_equal(far.R, start_R)


def test_visible_surface_agreement_high_for_true_pose(ape_points, pose, rendered) -> None:
    src, normals = ape_points
    R, t = pose
    agree, violation, n_visible = visible_surface_agreement(src, normals, R, t, rendered, K_LMO, tol_mm=4.0)
    assert agree > 0.95 and violation < 0.03
    assert 300 < n_visible < len(src)  # about the camera-facing half
    # The model's point spacing, computed once by a caller, gives the same answer.
    spacing = point_spacing_mm(src)
    assert 0.5 < spacing < 5.0
    assert visible_surface_agreement(src, normals, R, t, rendered, K_LMO, 4.0, spacing) == (agree, violation, n_visible)
    agree_no_normals, _, _ = visible_surface_agreement(src, None, R, t, rendered, K_LMO, tol_mm=4.0)
    assert agree_no_normals > 0.85  # the model z-buffer alone removes most hidden points


@pytest.mark.parametrize(
    "delta",
    [
        ("closer", np.eye(3), np.array([0.0, 0.0, -20.0])),
        ("sideways", np.eye(3), np.array([15.0, 0.0, 0.0])),
        ("rotated", Rotation.from_euler("x", 90, degrees=True).as_matrix(), np.zeros(3)),
    ],
    ids=lambda d: d[0],
)
def test_visible_surface_agreement_low_for_wrong_pose(delta, ape_points, pose, rendered) -> None:
    src, normals = ape_points
    R, t = pose
    _, dR, dt = delta
    agree, violation, n_visible = visible_surface_agreement(src, normals, dR @ R, t + dt, rendered, K_LMO, tol_mm=4.0)
    assert agree < 0.5 and n_visible > 100
    if delta[0] == "closer":
        assert violation > 0.9  # the whole model floats in front of the measured surface


def test_visible_surface_agreement_edge_cases(ape_points, pose) -> None:
    src, normals = ape_points
    R, t = pose
    empty = np.zeros((480, 640), np.float32)
    assert visible_surface_agreement(src, normals, R, t, empty, K_LMO, 4.0) == (0.0, 0.0, 0)
    behind = visible_surface_agreement(src, normals, R, t * np.array([1, 1, -1]), empty, K_LMO, 4.0)
    assert behind == (0.0, 0.0, 0)
    with pytest.raises(ValueError, match="depth_mm"):
        visible_surface_agreement(src, normals, R, t, empty[0], K_LMO, 4.0)


def test_confidence_features_order_and_values(ape_points, pose, rendered) -> None:
    src, normals = ape_points
    R, t = pose
    dst, pairs, _ = _correspondences(src, R, t, 300, 0.5, 0.3, seed=6)
    reg = register(src, dst, pairs, RegistrationConfig(max_iterations=2000))
    good = confidence_features(reg, src, normals, reg.R, reg.t, rendered, K_LMO, tol_mm=4.0)
    bad = confidence_features(reg, src, normals, reg.R, reg.t + [0, 0, -20], rendered, K_LMO, tol_mm=4.0)
    assert good.shape == (len(FEATURE_NAMES),) and good.dtype == np.float64
    named = dict(zip(FEATURE_NAMES, good))
    assert named["log_inlier_count"] == pytest.approx(np.log1p(reg.inlier_count))
    assert named["inlier_ratio"] == pytest.approx(reg.inlier_ratio)
    assert 0 <= named["rmse_rel"] < 0.5
    assert named["surface_agreement"] > 0.9 > dict(zip(FEATURE_NAMES, bad))["surface_agreement"]
    halved = confidence_features(reg, src, normals, reg.R, reg.t, rendered, K_LMO, tol_mm=4.0, n_pairs=2 * len(pairs))
    assert halved[1] == pytest.approx(good[1] / 2)


# ---------------------------------------------------------------------------------------------
# Confidence model


def test_logistic_fit_separates_separable_data() -> None:
    rng = np.random.default_rng(5)
    x = rng.normal(size=(300, len(FEATURE_NAMES)))
    margin = x[:, 0] + 0.5 * x[:, 3]
    x = x[np.abs(margin) > 0.2]  # separable with a margin
    y = (x[:, 0] + 0.5 * x[:, 3] > 0).astype(float)
    x[:, 5] = 3.0  # a constant feature must not break the standardisation
    model = ConfidenceModel.fit(x, y, l2=1e-3)
    p = model.predict(x)
    assert ((p > 0.5) == (y > 0.5)).all()
    assert roc_auc(p, y) == 1.0
    assert 0.0 <= model(x[0]) <= 1.0 and isinstance(model(x[0]), float)
    assert np.all(np.isfinite(model.weights)) and model.weights[0] > 0 and model.weights[3] > 0
    # Serialisable and reloadable as a typed config.
    again = ConfidenceModel.model_validate_json(model.model_dump_json())
    np.testing.assert_allclose(again.predict(x), p)


def test_logistic_fit_recovers_calibrated_probabilities() -> None:
    rng = np.random.default_rng(6)
    x = rng.normal(size=(4000, 2))
    y = (rng.random(4000) < 1 / (1 + np.exp(-(1.5 * x[:, 0] - 1.0 * x[:, 1] + 0.5)))).astype(float)
    model = ConfidenceModel.fit(x, y, l2=1e-4, feature_names=("inlier_ratio", "rmse_rel"))
    np.testing.assert_allclose(model.weights, [1.5, -1.0], atol=0.15)
    assert model.bias == pytest.approx(0.5, abs=0.15)


def test_monotone_fit_leaves_out_a_feature_whose_weight_contradicts_it() -> None:
    """Visible points that, by a quirk of the sample, come with wrong poses get a negative weight
    in a plain fit: a pose seen through fewer points would score higher. The monotone fit leaves
    that feature out and keeps the others with their signs."""
    rng = np.random.default_rng(7)
    n = 2000
    agreement = rng.uniform(0, 1, n)
    y = (rng.random(n) < 1 / (1 + np.exp(-(8 * agreement - 4)))).astype(float)
    visible = np.where(y > 0, rng.normal(5.0, 0.3, n), rng.normal(5.6, 0.3, n))  # the quirk
    violation = np.where(y > 0, rng.uniform(0, 0.1, n), rng.uniform(0, 0.4, n))
    x = np.column_stack([agreement, violation, visible])
    names = ("surface_agreement", "free_space_violation", "log_visible_points")
    plain = ConfidenceModel.fit(x, y, feature_names=names)
    assert plain.weights[2] < 0
    monotone = ConfidenceModel.fit(x, y, feature_names=names, monotone=True)
    assert monotone.feature_names == names[:2]
    assert monotone.weights[0] > 0 > monotone.weights[1]
    # A sign-consistent fit is the plain one.
    consistent = ConfidenceModel.fit(x[:, :2], y, feature_names=names[:2], monotone=True)
    np.testing.assert_allclose(consistent.weights, ConfidenceModel.fit(x[:, :2], y, feature_names=names[:2]).weights)


def test_confidence_model_validation() -> None:
    with pytest.raises(ValueError, match="weights"):
        ConfidenceModel(weights=(1.0, 2.0), bias=0.0)
    model = ConfidenceModel(weights=tuple([0.0] * len(FEATURE_NAMES)), bias=0.0)
    assert model(np.zeros(len(FEATURE_NAMES))) == 0.5
    with pytest.raises(ValueError, match="features"):
        model(np.zeros(3))
    with pytest.raises(ValueError, match="both classes"):
        ConfidenceModel.fit(np.zeros((4, len(FEATURE_NAMES))), np.ones(4))


def test_default_model_ranks_clean_above_bad_poses() -> None:
    model = ConfidenceModel.default()
    assert model.feature_names == FEATURE_NAMES[:6]  # the geometric features (GEOMETRIC_FEATURE_NAMES)
    clean = np.array([np.log1p(30), 0.2, 0.4, 0.8, 0.02, np.log1p(400)])
    on_clutter = np.array([np.log1p(7), 0.01, 0.6, 0.2, 0.3, np.log1p(400)])
    assert model(clean) > 0.8 and model(on_clutter) < 0.05


def test_roc_auc_hand_cases() -> None:
    # Positives 0.35 and 0.8 against negatives 0.1 and 0.4: 3 of 4 orderings right.
    assert roc_auc(np.array([0.1, 0.4, 0.35, 0.8]), np.array([0, 0, 1, 1])) == 0.75
    assert roc_auc(np.array([0.5, 0.5, 0.5]), np.array([0, 1, 1])) == 0.5  # ties count half
    assert roc_auc(np.array([3.0, 2.0, 1.0]), np.array([1, 0, 0])) == 1.0
    assert roc_auc(np.array([3.0, 2.0, 1.0]), np.array([0, 1, 1])) == 0.0
    with pytest.raises(ValueError, match="both"):
        roc_auc(np.array([1.0, 2.0]), np.array([1, 1]))


# ---------------------------------------------------------------------------------------------
# Compatibility-guided sampling


def _corresponded(ape_points, pose, n_pairs: int, ratio: float, seed: int) -> tuple[torch.Tensor, torch.Tensor, int]:
    """(K, 3) float32 corresponded source and destination points; the first n_true are correct."""
    src, _ = ape_points
    dst, pairs, true_inliers = _correspondences(src, *pose, n_pairs, ratio, 0.5, seed=seed)
    as_tensor = lambda a: torch.as_tensor(a, dtype=torch.float32)  # noqa: E731
    return as_tensor(src[pairs[:, 0]]), as_tensor(dst[pairs[:, 1]]), len(true_inliers)


def test_compatible_triples_are_pairwise_compatible(ape_points, pose) -> None:
    s, d, _ = _corresponded(ape_points, pose, 1500, 0.1, seed=11)
    triples = compatible_triples(s, d, 4000, 6.0, 8.0, torch.Generator().manual_seed(0))
    assert triples.ndim == 2 and triples.shape[1] == 3 and 0 < len(triples) <= 4000
    for a, b in [(0, 1), (1, 2), (0, 2)]:
        len_s = (s[triples[:, a]] - s[triples[:, b]]).norm(dim=1)
        len_d = (d[triples[:, a]] - d[triples[:, b]]).norm(dim=1)
        assert float((len_s - len_d).abs().max()) <= 6.0 + 1e-3
        assert float(len_s.min()) >= 8.0 - 1e-3 and float(len_d.min()) >= 8.0 - 1e-3
    again = compatible_triples(s, d, 4000, 6.0, 8.0, torch.Generator().manual_seed(0))
    assert torch.equal(triples, again)
    with pytest.raises(ValueError, match=r"\(K, 3\)"):
        compatible_triples(s[:, :2], d, 10, 6.0, 8.0, torch.Generator())


def test_compatible_sampling_draws_far_more_all_correct_triples(ape_points, pose) -> None:
    """At 3 % correct pairs a uniform triple is all-correct with p = 2.7e-5; guided draws must do
    far better, which is what makes RANSAC work at the inlier ratios of weak features."""
    s, d, n_true = _corresponded(ape_points, pose, 2000, 0.03, seed=12)
    triples = compatible_triples(s, d, 20000, 8.0, 8.0, torch.Generator().manual_seed(1))
    share = float((triples < n_true).all(1).float().mean())
    assert share > 10 * 0.03**3  # measured 22x


def test_compatible_sampling_recovers_pose_uniform_misses(ape_points, pose) -> None:
    src, _ = ape_points
    R, t = pose
    dst, pairs, _ = _correspondences(src, R, t, 2000, 0.03, 0.5, seed=12)
    for seed in range(3):
        cfg = RegistrationConfig(max_iterations=3000, inlier_distance_mm=4.0, seed=seed)
        guided = register(src, dst, pairs, cfg.model_copy(update={"sampling": "compatible"}))
        assert guided.ok and _rotation_deg(guided.R, R) < 1.0 and np.linalg.norm(guided.t - t) < 1.0
        assert guided.inlier_count >= 55
    # The same budget drawn uniformly holds ~0.08 all-correct triples: it finds some pose that
    # is not the right one.
    uniform = register(src, dst, pairs, RegistrationConfig(max_iterations=3000, inlier_distance_mm=4.0, seed=0, sampling="uniform"))
    assert not (uniform.ok and _rotation_deg(uniform.R, R) < 1.0)
