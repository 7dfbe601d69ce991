"""The hardest-contrastive and InfoNCE losses: zero when features separate, positive otherwise."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from training.config import LossConfig
from training.loss import LossPair, compute_loss, hardest_contrastive_loss, infonce_loss

pytestmark = pytest.mark.unit


def _pair(feats_o: torch.Tensor, feats_s: torch.Tensor, n: int, radius: float = 5.0, seed: int = 0) -> LossPair:
    """n object points, the scene holds the same points moved by a pose, matched i <-> i."""
    g = torch.Generator().manual_seed(seed)
    obj = torch.rand(n, 3, generator=g) * 100.0
    q, _ = torch.linalg.qr(torch.randn(3, 3, generator=g))
    scene = obj @ q.T + torch.tensor([0.0, 0.0, 800.0])
    pos = torch.stack([torch.arange(n), torch.arange(n)], 1)
    return LossPair(feats_o, feats_s, obj, scene, pos, radius, radius)


def _separated(n: int, scale: float = 20.0) -> torch.Tensor:
    """Distinct points get features 20 * sqrt(2) apart (> m_neg = 10)."""
    return torch.eye(n) * scale


def test_hardest_contrastive_zero_for_separated_features() -> None:
    feats = _separated(64)
    terms = hardest_contrastive_loss([_pair(feats, feats.clone(), 64)], LossConfig(), torch.Generator())
    assert terms.total.item() == 0.0
    assert terms.parts["positives"] == 64


@pytest.mark.parametrize("negatives", ["within", "cross", "both"])
def test_hardest_contrastive_positive_for_random_features(negatives: str) -> None:
    g = torch.Generator().manual_seed(1)
    fo = torch.randn(64, 32, generator=g, requires_grad=True)
    fs = torch.randn(64, 32, generator=g, requires_grad=True)
    cfg = LossConfig(negatives=negatives)
    terms = hardest_contrastive_loss([_pair(fo, fs, 64)], cfg, torch.Generator().manual_seed(0))
    assert terms.total.item() > 0 and terms.parts["pos"] > 0 and terms.parts["neg_obj"] > 0
    terms.total.backward()
    assert fo.grad is not None and fs.grad is not None
    assert torch.isfinite(fo.grad).all() and fo.grad.abs().sum() > 0 and fs.grad.abs().sum() > 0


def test_hardest_contrastive_matches_brute_force() -> None:
    g = torch.Generator().manual_seed(2)
    fo, fs = torch.randn(40, 8, generator=g), torch.randn(40, 8, generator=g)
    pair = _pair(fo, fs, 40, radius=30.0)
    cfg = LossConfig(chunk_elements=1024)
    got = hardest_contrastive_loss([pair], cfg, torch.Generator().manual_seed(0)).parts
    # Reference with broadcasting (fine at this size).
    d_pos = torch.linalg.norm(fo - fs, dim=1)
    pos = torch.relu(d_pos - 0.1).pow(2).mean()

    def neg(f: torch.Tensor, pts: torch.Tensor) -> torch.Tensor:
        d = torch.linalg.norm(f[:, None] - f[None], dim=2)
        d[torch.linalg.norm(pts[:, None] - pts[None], dim=2) <= 30.0] = float("inf")
        best = d.min(1).values
        return torch.relu(10.0 - best[torch.isfinite(best)]).pow(2).mean()

    assert got["pos"] == pytest.approx(pos.item(), rel=1e-5)
    assert got["neg_obj"] == pytest.approx(neg(fo, pair.obj_points_mm).item(), rel=1e-4)
    assert got["neg_scene"] == pytest.approx(neg(fs, pair.scene_points_mm).item(), rel=1e-4)
    want = pos + 0.6 * neg(fo, pair.obj_points_mm) + 0.4 * neg(fs, pair.scene_points_mm)
    assert got["loss"] == pytest.approx(want.item(), rel=1e-4)


def test_safety_radius_hides_near_twins() -> None:
    # Neighbouring points share features: with the radius they are not negatives (loss 0),
    # without it they are the hardest negatives (loss > 0).
    n = 64
    base = _separated(n // 2)
    feats = base.repeat_interleave(2, 0)
    pair = _pair(feats, feats.clone(), n)
    twins = pair.obj_points_mm[0::2] + 0.5
    pair.obj_points_mm[1::2] = twins
    pair.scene_points_mm[1::2] = pair.scene_points_mm[0::2] + 0.5
    assert hardest_contrastive_loss([pair], LossConfig(), torch.Generator()).total.item() == 0.0
    pair.radius_obj_mm = pair.radius_scene_mm = 0.0
    assert hardest_contrastive_loss([pair], LossConfig(), torch.Generator()).total.item() > 0.0


def test_infonce_low_when_separated_high_when_random() -> None:
    n = 128
    feats = torch.nn.functional.normalize(torch.randn(n, 32, generator=torch.Generator().manual_seed(0)), dim=1)
    cfg = LossConfig(kind="infonce", temperature=0.1)
    good = compute_loss([_pair(feats, feats.clone(), n)], cfg, torch.Generator()).parts
    rng_feats = torch.nn.functional.normalize(torch.randn(n, 32, generator=torch.Generator().manual_seed(5)), dim=1)
    bad = compute_loss([_pair(feats, rng_feats, n)], cfg, torch.Generator()).parts
    assert good["loss"] < 0.5 * np.log(n) < bad["loss"]
    assert good["nce_acc"] > 0.9 > bad["nce_acc"]


def test_infonce_masks_near_positives_and_uses_extra_scene_negatives() -> None:
    # Two matched points share one location and one feature: unmasked they would split the
    # softmax (loss log 2); masked as near-positives the loss is ~0.
    feats = torch.eye(4) * 10.0
    feats[1] = feats[0]
    pair = _pair(feats, feats.clone(), 4, radius=1.0)
    pair.obj_points_mm[1] = pair.obj_points_mm[0]
    pair.scene_points_mm[1] = pair.scene_points_mm[0]
    cfg = LossConfig(kind="infonce", temperature=0.1)
    assert infonce_loss([pair], cfg, torch.Generator()).total.item() < 1e-3
    fs = torch.randn(4, 4, requires_grad=True)
    extra_cfg = LossConfig(kind="infonce", infonce_scene_negatives=4)
    terms = infonce_loss([_pair(torch.randn(4, 4), fs, 4)], extra_cfg, torch.Generator().manual_seed(0))
    terms.total.backward()
    assert fs.grad is not None and torch.isfinite(fs.grad).all()


def test_infonce_object_negatives_reach_unmatched_object_voxels() -> None:
    # Object voxels 4-7 have no scene match (the side the camera does not see). Voxel 4 carries
    # the same feature as voxel 0, whose scene match is scene voxel 0: only object negatives
    # drawn beyond the matched ones let the loss see that scene voxel 0 cannot tell them apart.
    n_matched, n_obj = 4, 8
    fo = torch.eye(n_obj) * 10.0
    fo[4] = fo[0]
    full = _pair(fo, fo.clone(), n_obj, radius=1.0)
    pair = LossPair(fo, fo[:n_matched].clone(), full.obj_points_mm, full.scene_points_mm[:n_matched], full.positives[:n_matched], 1.0, 1.0)
    base = infonce_loss([pair], LossConfig(kind="infonce"), torch.Generator()).parts
    assert base["nce_s2o"] < 1e-3
    cfg = LossConfig(kind="infonce", infonce_object_negatives=n_obj)
    with_neg = infonce_loss([pair], cfg, torch.Generator().manual_seed(0)).parts
    # Scene voxel 0 splits its softmax between object voxels 0 and 4: log 2, shared over 4 rows.
    assert with_neg["nce_s2o"] == pytest.approx(np.log(2) / n_matched, rel=1e-3)
    assert with_neg["nce_o2s"] == pytest.approx(base["nce_o2s"])
    # The same object voxel near the anchor's true match is a near-positive and stays masked.
    pair.obj_points_mm[4] = pair.obj_points_mm[0] + 0.5
    assert infonce_loss([pair], cfg, torch.Generator().manual_seed(0)).parts["nce_s2o"] < 1e-3


def test_batch_without_positives_gives_zero_with_graph() -> None:
    fo = torch.randn(10, 8, requires_grad=True)
    pair = LossPair(fo, torch.randn(12, 8), torch.rand(10, 3), torch.rand(12, 3), torch.zeros((0, 2), dtype=torch.int64), 1.0, 1.0)
    for kind in ("hardest_contrastive", "infonce"):
        terms = compute_loss([pair], LossConfig(kind=kind), torch.Generator())
        assert terms.total.item() == 0.0
        terms.total.backward()
