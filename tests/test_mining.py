"""Positive and hardest-negative mining respect their distance thresholds."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from training.mining import cloud_diameter, hardest_negatives, mine_positives, safety_radii

pytestmark = pytest.mark.unit


def _rotation(rng: np.random.Generator) -> np.ndarray:
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


def test_positives_follow_pose_and_drop_far_ones() -> None:
    rng = np.random.default_rng(0)
    obj = rng.uniform(-50, 50, size=(200, 3))
    R, t = _rotation(rng), np.array([10.0, -20.0, 800.0])
    obj_cam = obj @ R.T + t
    # Scene voxel k sits at object point k, displaced by 0..8 mm along a random direction.
    offsets = np.linspace(0.0, 8.0, 200)
    dirs = rng.normal(size=(200, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    scene = obj_cam + dirs * offsets[:, None]
    mask = np.ones(200, bool)
    pairs = mine_positives(obj_cam, scene, mask, tau_p_mm=4.0, max_positives=1000, rng=rng)
    dist = np.linalg.norm(obj_cam[pairs[:, 0]] - scene[pairs[:, 1]], axis=1)
    assert pairs.shape[1] == 2 and pairs.dtype == np.int64
    assert np.all(dist < 4.0)
    # Every object point whose own voxel is within tau_P keeps a pair (to it or to a nearer one).
    assert set(np.flatnonzero(offsets < 3.9)) <= set(pairs[:, 0].tolist())
    assert not np.any(np.isin(pairs[:, 0], np.flatnonzero(offsets > 8.0)))


def test_positives_only_on_the_instance_mask_and_capped() -> None:
    rng = np.random.default_rng(1)
    obj_cam = rng.uniform(-30, 30, size=(500, 3)) + [0, 0, 600]
    on_mask = obj_cam + rng.normal(scale=0.5, size=obj_cam.shape)
    decoys = obj_cam + rng.normal(scale=0.05, size=obj_cam.shape)  # nearer, other instance
    scene = np.concatenate([decoys, on_mask])
    mask = np.r_[np.zeros(500, bool), np.ones(500, bool)]
    pairs = mine_positives(obj_cam, scene, mask, 4.0, max_positives=100, rng=np.random.default_rng(7))
    assert pairs.shape == (100, 2)
    assert np.all(mask[pairs[:, 1]])
    assert np.all(np.diff(pairs[:, 0]) > 0)  # distinct, sorted object indices
    again = mine_positives(obj_cam, scene, mask, 4.0, 100, np.random.default_rng(7))
    assert np.array_equal(pairs, again)  # seeded subsample


def test_positives_empty_mask() -> None:
    pairs = mine_positives(np.zeros((5, 3)), np.ones((4, 3)), np.zeros(4, bool), 4.0, 10, np.random.default_rng(0))
    assert pairs.shape == (0, 2)


def test_candidate_inside_safety_radius_is_never_the_hardest_negative() -> None:
    g = torch.Generator().manual_seed(0)
    anchors_f = torch.randn(64, 8, generator=g)
    anchors_p = torch.rand(64, 3, generator=g) * 200 + torch.tensor([0.0, 0.0, 900.0])
    # Candidate 2k is a spatial near-twin (within 5 mm) with the anchor's exact feature;
    # candidate 2k+1 is far away with a slightly different feature.
    near_p = anchors_p + torch.randn(64, 3, generator=g).clamp(-2, 2)
    far_p = anchors_p + 300.0
    cand_p = torch.stack([near_p, far_p], 1).reshape(-1, 3)
    cand_f = torch.stack([anchors_f, anchors_f + 0.3], 1).reshape(-1, 8)
    idx, valid = hardest_negatives(anchors_f, cand_f, anchors_p, cand_p, radius_mm=10.0)
    assert valid.all()
    near_dist = torch.linalg.norm(cand_p[idx] - anchors_p, dim=1)
    assert torch.all(near_dist > 10.0)
    # Without the safety radius the twins win.
    idx0, _ = hardest_negatives(anchors_f, cand_f, anchors_p, cand_p, radius_mm=0.0)
    assert torch.equal(idx0 % 2, torch.zeros_like(idx0))


def test_hardest_negatives_match_brute_force_and_chunking() -> None:
    g = torch.Generator().manual_seed(3)
    a_f, c_f = torch.randn(50, 16, generator=g), torch.randn(700, 16, generator=g)
    a_p, c_p = torch.rand(50, 3, generator=g) * 100, torch.rand(700, 3, generator=g) * 100
    radius = 30.0
    feat_d = torch.cdist(a_f.double(), c_f.double())
    feat_d[torch.cdist(a_p.double(), c_p.double()) <= radius] = float("inf")
    want = feat_d.argmin(1)
    for chunk in (1024, 1 << 22):
        idx, valid = hardest_negatives(a_f, c_f, a_p, c_p, radius, chunk_elements=chunk)
        assert valid.all() and torch.equal(idx, want)


def test_anchor_itself_is_excluded_at_radius_zero_in_camera_coordinates() -> None:
    g = torch.Generator().manual_seed(4)
    pts = torch.rand(300, 3, generator=g) * 100 + torch.tensor([200.0, -150.0, 1500.0])
    feats = torch.randn(300, 32, generator=g)
    idx, valid = hardest_negatives(feats, feats, pts, pts, radius_mm=0.0)
    assert valid.all() and not torch.any(idx == torch.arange(300))


def test_no_valid_candidate_is_reported() -> None:
    pts = torch.zeros(4, 3)
    idx, valid = hardest_negatives(torch.randn(4, 8), torch.randn(4, 8), pts, pts + 1.0, radius_mm=5.0)
    assert not valid.any()


def test_diameter_and_safety_modes() -> None:
    cube = np.array([[x, y, z] for x in (0, 10) for y in (0, 20) for z in (0, 40)], float)
    inner = np.random.default_rng(0).uniform(0, [10, 20, 40], size=(500, 3))
    assert cloud_diameter(np.concatenate([cube, inner])) == pytest.approx(np.sqrt(100 + 400 + 1600))
    assert cloud_diameter(np.zeros((1, 3))) == 0.0
    assert safety_radii("off", 0.1, 100.0, 900.0) == (0.0, 0.0)
    assert safety_radii("object", 0.1, 100.0, 900.0) == pytest.approx((10.0, 10.0))
    assert safety_radii("scene", 0.1, 100.0, 900.0) == pytest.approx((10.0, 90.0))
    with pytest.raises(ValueError):
        safety_radii("nope", 0.1, 1.0, 1.0)  # type: ignore[arg-type]
