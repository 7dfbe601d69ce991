"""MinkUNet configs, parameter counts, whole-network invariances and compute_features."""

from __future__ import annotations

import pydantic
import pytest
import torch

from fcgf6d.features import compute_features, make_sparse_batch
from fcgf6d.nets import FeaturePair, UNetConfig, build_unet

pytestmark = pytest.mark.unit


def _parameters(net: torch.nn.Module) -> int:
    """Trainable parameters; a module shared by two networks counts once (`parameters()` dedups)."""
    return sum(p.numel() for p in net.parameters() if p.requires_grad)


# A tiny network so that whole-network tests run in a fraction of a second.
TINY = UNetConfig(
    arch="custom",
    block="basic",
    layers=(1, 1, 1, 1, 1, 1, 1, 1),
    planes=(8, 8, 16, 16, 16, 8, 8, 8),
    init_dim=8,
    in_channels=3,
    out_channels=6,
    first_kernel=3,
)


def surface_cloud(seed: int, n: int = 1500) -> tuple[torch.Tensor, torch.Tensor]:
    """Unique voxels of a noisy sphere of radius 20 voxels, (M, 3) int32, and (M, 3) colours."""
    gen = torch.Generator().manual_seed(seed)
    d = torch.randn((n, 3), generator=gen)
    pts = 20.0 * d / d.norm(dim=1, keepdim=True) + 24.0
    coords = torch.unique(torch.floor(pts).int(), dim=0)
    coords = coords[torch.randperm(coords.shape[0], generator=gen)]
    return coords, torch.rand((coords.shape[0], 3), generator=gen)


def eval_net(cfg: UNetConfig = TINY, seed: int = 0) -> torch.nn.Module:
    torch.manual_seed(seed)
    net = build_unet(cfg).double()
    # Non-trivial running statistics, so that eval-mode batch norm is not the identity.
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, torch.nn.BatchNorm1d):
                m.running_mean.uniform_(-0.1, 0.1)
                m.running_var.uniform_(0.5, 1.5)
    return net.eval()


def run(net: torch.nn.Module, coords_list: list[torch.Tensor], feats_list: list[torch.Tensor]) -> list[torch.Tensor]:
    x = make_sparse_batch(coords_list, feats_list, "cpu")
    x = x.replace_feats(x.feats.double())
    with torch.no_grad():
        out = net(x).feats
    return list(torch.split(out, [c.shape[0] for c in coords_list]))


@pytest.mark.parametrize(
    ("arch", "expected_millions"),
    [("MinkUNet34", 37.9), ("MinkUNet50", 31.8), ("MinkUNet14-small", 4.21)],
)
def test_parameter_counts(arch: str, expected_millions: float) -> None:
    count = _parameters(build_unet(UNetConfig(arch=arch, in_channels=3)))
    assert abs(count / 1e6 - expected_millions) / expected_millions < 0.01


def test_config_presets_and_validation() -> None:
    cfg = UNetConfig(arch="MinkUNet50")
    assert cfg.block == "bottleneck" and cfg.layers == (2, 3, 4, 6, 2, 2, 2, 2)
    assert UNetConfig.model_validate(cfg.model_dump()) == cfg
    with pytest.raises(pydantic.ValidationError, match="contradicts"):
        UNetConfig(arch="MinkUNet34", block="bottleneck")
    with pytest.raises(pydantic.ValidationError, match="needs"):
        UNetConfig(arch="custom", block="basic")
    with pytest.raises(pydantic.ValidationError, match="odd"):
        UNetConfig(first_kernel=4)


def test_output_shape_and_sites() -> None:
    coords, colors = surface_cloud(0)
    net = build_unet(TINY)
    x = make_sparse_batch([coords], [colors], "cpu")
    y = net(x)
    assert y.feats.shape == (coords.shape[0], 6)
    assert torch.equal(y.coords, x.coords) and y.stride == 1


def test_batch_equals_separate_passes() -> None:
    net = eval_net()
    (ca, fa), (cb, fb) = surface_cloud(1), surface_cloud(2)
    both = run(net, [ca, cb], [fa, fb])
    torch.testing.assert_close(both[0], run(net, [ca], [fa])[0])
    torch.testing.assert_close(both[1], run(net, [cb], [fb])[0])


def test_shuffling_points_permutes_outputs() -> None:
    net = eval_net()
    coords, colors = surface_cloud(3)
    perm = torch.randperm(coords.shape[0], generator=torch.Generator().manual_seed(0))
    out = run(net, [coords], [colors])[0]
    out_perm = run(net, [coords[perm]], [colors[perm]])[0]
    torch.testing.assert_close(out_perm, out[perm])


def test_translation_by_total_stride_leaves_features_unchanged() -> None:
    net = eval_net()
    coords, colors = surface_cloud(4)
    out = run(net, [coords], [colors])[0]
    shift = torch.tensor([16 * 3, -16 * 5, 16 * 1], dtype=torch.int32)
    torch.testing.assert_close(run(net, [coords + shift], [colors])[0], out)
    # A shift that is not a multiple of 16 changes the coarse grids, so features change.
    moved = run(net, [coords + torch.tensor([1, 0, 0], dtype=torch.int32)], [colors])[0]
    assert not torch.allclose(moved, out)


def test_training_backward_reaches_every_parameter() -> None:
    torch.manual_seed(0)
    net = build_unet(TINY.model_copy(update={"arch": "custom", "block": "bottleneck"}))
    coords, colors = surface_cloud(5)
    y = net(make_sparse_batch([coords], [colors], "cpu"))
    y.feats.square().mean().backward()
    for name, p in net.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
        assert p.grad.abs().sum() > 0, name


def test_build_is_deterministic_with_a_generator() -> None:
    a = build_unet(TINY, generator=torch.Generator().manual_seed(3)).state_dict()
    b = build_unet(TINY, generator=torch.Generator().manual_seed(3)).state_dict()
    c = build_unet(TINY, generator=torch.Generator().manual_seed(4)).state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not torch.equal(a["conv0p1s1.weight"], c["conv0p1s1.weight"])


def test_feature_pair_sharing() -> None:
    shared = FeaturePair(TINY, shared=True)
    assert shared.object_net is shared.scene_net
    separate = FeaturePair(TINY, shared=False)
    assert separate.object_net is not separate.scene_net
    assert _parameters(separate) == 2 * _parameters(shared)


def test_compute_features_splits_per_cloud_in_input_order() -> None:
    net = eval_net().float()
    (ca, fa), (cb, fb) = surface_cloud(6), surface_cloud(7)
    feats = compute_features(net, [ca, cb], [fa, fb], "cpu")
    assert [f.shape for f in feats] == [(ca.shape[0], 6), (cb.shape[0], 6)]
    assert all(f.dtype == torch.float32 for f in feats)
    single = compute_features(net, [cb], [fb], "cpu", autocast=False)[0]
    torch.testing.assert_close(feats[1], single, rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match="channels"):
        compute_features(net, [ca, cb], [fa, fb[:, :1]], "cpu")
    with pytest.raises(ValueError, match=r"\(M, 3\)"):
        make_sparse_batch([ca[:, :2]], [fa], "cpu")
