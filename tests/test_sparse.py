"""Sparse tensor and layers against dense torch convolutions (float64, small grids)."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from fcgf6d.sparse import (
    COORD_MAX,
    COORD_MIN,
    CoordinateManager,
    SparseTensor,
    StridedConv3d,
    SubMConv3d,
    TransposedConv3d,
    cat,
    kernel_offsets,
    pack_keys,
    submanifold_conv,
    unpack_keys,
)
from fcgf6d.sparse import functional, kernel_map

pytestmark = pytest.mark.unit

GRID = 8


@pytest.fixture(params=["dense", "chunked"])
def conv_path(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> str:
    """Run a test on both submanifold execution paths (small chunks to exercise chunking)."""
    if request.param == "chunked":
        monkeypatch.setattr(functional, "DENSE_MAX_COLUMNS", 0)
        monkeypatch.setattr(kernel_map, "PAIRS_PER_CHUNK", 200)
    else:
        monkeypatch.setattr(functional, "DENSE_MAX_COLUMNS", 1 << 30)
        monkeypatch.setattr(functional, "DENSE_BLOCK_ELEMENTS", 2000)
    return request.param


def random_sparse(seed: int, channels: int, grid: int = GRID, occupancy: float = 0.3) -> tuple[SparseTensor, torch.Tensor]:
    """A random sparse grid in [0, grid)^3 (shuffled rows) and its dense (1, C, g, g, g) twin."""
    gen = torch.Generator().manual_seed(seed)
    mask = torch.rand((grid, grid, grid), generator=gen) < occupancy
    xyz = torch.nonzero(mask)
    xyz = xyz[torch.randperm(xyz.shape[0], generator=gen)]
    feats = torch.randn((xyz.shape[0], channels), generator=gen, dtype=torch.float64)
    coords = torch.cat([torch.zeros((xyz.shape[0], 1), dtype=torch.long), xyz], dim=1)
    dense = torch.zeros((1, channels, grid, grid, grid), dtype=torch.float64)
    dense[0, :, xyz[:, 0], xyz[:, 1], xyz[:, 2]] = feats.t()
    return SparseTensor(coords.int(), feats), dense


def read_dense(dense: torch.Tensor, coords: torch.Tensor, stride: int) -> torch.Tensor:
    """Values (N, C) of a (1, C, g, g, g) grid at the sites ``coords / stride``."""
    xyz = (coords[:, 1:] // stride).long()
    return dense[0, :, xyz[:, 0], xyz[:, 1], xyz[:, 2]].t()


def to_dense_weight(weight: torch.Tensor, kernel_size: int) -> torch.Tensor:
    """(K, C_in, C_out) -> conv3d's (C_out, C_in, k, k, k)."""
    k, c_in, c_out = weight.shape
    return weight.permute(2, 1, 0).reshape(c_out, c_in, kernel_size, kernel_size, kernel_size)


def to_dense_weight_transposed(weight: torch.Tensor) -> torch.Tensor:
    """(8, C_in, C_out) -> conv_transpose3d's (C_in, C_out, 2, 2, 2)."""
    _, c_in, c_out = weight.shape
    return weight.permute(1, 2, 0).reshape(c_in, c_out, 2, 2, 2)


def test_keys_roundtrip_and_order() -> None:
    coords = torch.tensor([[0, -3, 5, 7], [2, COORD_MIN, COORD_MAX, 0], [1, 0, 0, -1]], dtype=torch.int32)
    keys = pack_keys(coords)
    assert torch.equal(unpack_keys(keys), coords)
    assert torch.equal(torch.argsort(keys), torch.tensor([0, 2, 1]))
    with pytest.raises(ValueError, match="voxel coordinates"):
        pack_keys(torch.tensor([[0, COORD_MAX + 1, 0, 0]]))
    with pytest.raises(ValueError, match="batch index"):
        pack_keys(torch.tensor([[-1, 0, 0, 0]]))


def test_kernel_offset_order() -> None:
    offsets = kernel_offsets(3)
    assert offsets.shape == (27, 3)
    assert offsets[0].tolist() == [-1, -1, -1]
    assert offsets[9 * 2 + 3 * 0 + 1].tolist() == [1, -1, 0]
    assert offsets[13].tolist() == [0, 0, 0]
    assert kernel_offsets(2)[5].tolist() == [1, 0, 1]


@pytest.mark.parametrize("kernel_size", [1, 3, 5])
def test_submanifold_conv_matches_dense(kernel_size: int, conv_path: str) -> None:
    x, dense = random_sparse(seed=kernel_size, channels=3)
    conv = SubMConv3d(3, 4, kernel_size, bias=True).double()
    with torch.no_grad():
        conv.bias.normal_()
    out = conv(x)
    weight = to_dense_weight(conv.weight, kernel_size)
    ref = F.conv3d(dense, weight, conv.bias, padding=kernel_size // 2)
    assert torch.equal(out.coords, x.coords)
    torch.testing.assert_close(out.feats, read_dense(ref, x.coords, 1))


def test_strided_then_submanifold_at_stride_2_matches_dense(conv_path: str) -> None:
    x, dense = random_sparse(seed=11, channels=3)
    down = StridedConv3d(3, 5).double()
    subm = SubMConv3d(5, 2, 3).double()
    y = down(x)
    assert y.stride == 2
    assert bool((y.coords[:, 1:] % 2 == 0).all())
    expected_sites = torch.unique(torch.div(x.coords[:, 1:], 2, rounding_mode="floor"), dim=0)
    assert y.num_sites == expected_sites.shape[0]
    ref = F.conv3d(dense, to_dense_weight(down.weight, 2), stride=2)
    torch.testing.assert_close(y.feats, read_dense(ref, y.coords, 2))
    z = subm(y)
    ref2 = F.conv3d(ref, to_dense_weight(subm.weight, 3), padding=1)
    torch.testing.assert_close(z.feats, read_dense(ref2, y.coords, 2))


def test_transposed_conv_matches_dense() -> None:
    x, dense = random_sparse(seed=5, channels=3)
    down = StridedConv3d(3, 4).double()
    up = TransposedConv3d(4, 2).double()
    coarse = down(x)
    fine = up(coarse)
    assert fine.stride == 1 and torch.equal(fine.coords, x.coords)
    dense_coarse = torch.zeros((1, 4, GRID // 2, GRID // 2, GRID // 2), dtype=torch.float64)
    xyz = (coarse.coords[:, 1:] // 2).long()
    dense_coarse[0, :, xyz[:, 0], xyz[:, 1], xyz[:, 2]] = coarse.feats.detach().t()
    ref = F.conv_transpose3d(dense_coarse, to_dense_weight_transposed(up.weight), stride=2)
    torch.testing.assert_close(fine.feats, read_dense(ref, x.coords, 1))


@pytest.mark.parametrize("layer", ["subm3", "strided", "transposed"])
def test_gradients_match_dense(layer: str, conv_path: str) -> None:
    x, dense = random_sparse(seed=7, channels=3, grid=6, occupancy=0.4)
    feats = x.feats.clone().requires_grad_(True)
    dense = dense.clone().requires_grad_(True)
    gen = torch.Generator().manual_seed(3)
    if layer == "subm3":
        conv = SubMConv3d(3, 2, 3).double()
        out_sparse = conv(x.replace_feats(feats))
        out_dense = F.conv3d(dense, to_dense_weight(conv.weight, 3), padding=1)
        stride = 1
    elif layer == "strided":
        conv = StridedConv3d(3, 2).double()
        out_sparse = conv(x.replace_feats(feats))
        out_dense = F.conv3d(dense, to_dense_weight(conv.weight, 2), stride=2)
        stride = 2
    else:
        coarse_x = StridedConv3d(3, 3).double()(x)
        feats = coarse_x.feats.detach().clone().requires_grad_(True)
        xyz = (coarse_x.coords[:, 1:] // 2).long()
        dense = torch.zeros((1, 3, 3, 3, 3), dtype=torch.float64)
        dense[0, :, xyz[:, 0], xyz[:, 1], xyz[:, 2]] = feats.detach().t()
        dense.requires_grad_(True)
        conv = TransposedConv3d(3, 2).double()
        out_sparse = conv(coarse_x.replace_feats(feats))
        out_dense = F.conv_transpose3d(dense, to_dense_weight_transposed(conv.weight), stride=2)
        stride = 1
    probe = torch.randn(out_sparse.feats.shape, generator=gen, dtype=torch.float64)
    (out_sparse.feats * probe).sum().backward()
    grad_w_sparse = conv.weight.grad.clone()
    conv.weight.grad = None
    (read_dense(out_dense, out_sparse.coords, stride) * probe).sum().backward()
    torch.testing.assert_close(grad_w_sparse, conv.weight.grad)
    in_coords = x.coords if layer != "transposed" else coarse_x.coords
    in_stride = 1 if layer != "transposed" else 2
    torch.testing.assert_close(feats.grad, read_dense(dense.grad, in_coords, in_stride))


def test_gradcheck_submanifold_conv(conv_path: str) -> None:
    x, _ = random_sparse(seed=2, channels=2, grid=4, occupancy=0.5)
    kmap = x.manager.submanifold_map(1, 3)
    gen = torch.Generator().manual_seed(0)
    feats = torch.randn((x.num_sites, 2), generator=gen, dtype=torch.float64, requires_grad=True)
    weight = torch.randn((27, 2, 3), generator=gen, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda f, w: submanifold_conv(f, w, kmap), (feats, weight))


def test_two_clouds_in_one_batch_equal_separate_passes(conv_path: str) -> None:
    a, _ = random_sparse(seed=20, channels=3)
    b, _ = random_sparse(seed=21, channels=3)
    coords_b = b.coords.clone()
    coords_b[:, 0] = 1
    both = SparseTensor(torch.cat([a.coords, coords_b]), torch.cat([a.feats, b.feats]))
    conv = SubMConv3d(3, 4, 3).double()
    down, up = StridedConv3d(4, 4).double(), TransposedConv3d(4, 4).double()

    def run(x: SparseTensor) -> torch.Tensor:
        y = conv(x)
        return cat(up(down(y)), y).feats

    out = run(both)
    torch.testing.assert_close(out[: a.num_sites], run(a))
    torch.testing.assert_close(out[a.num_sites :], run(b))


def test_kernel_maps_are_built_once_and_shared() -> None:
    x, _ = random_sparse(seed=1, channels=3)
    conv1, conv2 = SubMConv3d(3, 3, 3).double(), SubMConv3d(3, 3, 3).double()
    y = conv2(conv1(x))
    assert y.manager is x.manager
    assert x.manager.num_cached_maps() == 1
    assert x.manager.submanifold_map(1, 3) is x.manager.submanifold_map(1, 3)
    down = StridedConv3d(3, 3).double()
    down(y), down(x)
    assert x.manager.num_cached_maps() == 2


def test_submanifold_map_pairs_are_neighbours() -> None:
    x, _ = random_sparse(seed=4, channels=1)
    kmap = x.manager.submanifold_map(1, 3)
    offsets = kernel_offsets(3)
    for k in range(27):
        i, o = kmap.pairs(k)
        diff = x.coords[i].long() - x.coords[o].long()
        assert bool((diff[:, 1:] == offsets[k]).all())
        assert o.unique().numel() == o.numel()
    # Every neighbour pair is found: count by brute force.
    d = (x.coords[:, None, 1:] - x.coords[None, :, 1:]).abs().amax(dim=2)
    assert kmap.num_pairs() == int((d <= 1).sum())


def test_argument_checks() -> None:
    with pytest.raises(ValueError, match="duplicate"):
        SparseTensor(torch.zeros((2, 4), dtype=torch.int32), torch.zeros((2, 1)))
    with pytest.raises(ValueError, match=r"\(N, 4\)"):
        SparseTensor(torch.zeros((2, 3), dtype=torch.int32), torch.zeros((2, 1)))
    with pytest.raises(ValueError, match="feats"):
        SparseTensor(torch.zeros((2, 4), dtype=torch.int32), torch.zeros((3, 1)))
    x, _ = random_sparse(seed=0, channels=3)
    with pytest.raises(ValueError, match="channels"):
        SubMConv3d(4, 2, 3)(x)
    with pytest.raises(ValueError, match="odd"):
        SubMConv3d(3, 2, 2)
    with pytest.raises(ValueError, match="finer"):
        TransposedConv3d(3, 2)(x)
    other, _ = random_sparse(seed=1, channels=3)
    with pytest.raises(ValueError, match="same coordinates"):
        cat(x, other)
    with pytest.raises(ValueError, match="power of two"):
        CoordinateManager(x.coords, stride=3)


def test_key_ordered_run_restores_input_rows(conv_path: str) -> None:
    x, _ = random_sparse(seed=8, channels=3)
    assert not x.manager.coordinate_set(1).rows_sorted  # random_sparse shuffles its rows
    ordered, order = x.key_ordered()
    assert order is not None and ordered.manager.coordinate_set(1).rows_sorted
    assert torch.equal(ordered.coords, x.coords[order])
    conv = SubMConv3d(3, 4, 3).double()
    restored = x.restore_order(conv(ordered), order)
    assert restored.manager is x.manager and torch.equal(restored.coords, x.coords)
    torch.testing.assert_close(restored.feats, conv(x).feats)
    again, none = ordered.key_ordered()
    assert again is ordered and none is None


def test_chunk_plans_cover_every_pair_once(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(kernel_map, "PAIRS_PER_CHUNK", 150)
    x, _ = random_sparse(seed=9, channels=1)
    kmap = x.manager.submanifold_map(1, 3)
    plans = kmap.chunks()
    assert len(plans) > 2
    assert plans[0].row_start == 0 and plans[-1].row_end == x.num_sites
    assert all(a.row_end == b.row_start for a, b in zip(plans[:-1], plans[1:]))
    assert sum(p.bag_idx.numel() for p in plans) == kmap.num_pairs()
    for p in plans:
        rows = p.row_end - p.row_start
        # Every pair has its own product slot; the gathered slots that no pair reads are padding.
        assert p.bag_idx.unique().numel() == p.bag_idx.numel()
        assert int(p.bag_idx.max()) < p.num_products
        padding = int((p.flat_out == x.num_sites).sum())
        assert p.flat_in.numel() - padding == p.bag_idx.numel() - rows


@pytest.mark.parametrize("kernel_size", [3, 5])
def test_weight_gradient_without_input_gradient(kernel_size: int, conv_path: str) -> None:
    x, dense = random_sparse(seed=12, channels=3, grid=6, occupancy=0.4)
    conv = SubMConv3d(3, 2, kernel_size).double()
    gen = torch.Generator().manual_seed(1)
    probe = torch.randn((x.num_sites, 2), generator=gen, dtype=torch.float64)
    (conv(x).feats * probe).sum().backward()  # x.feats does not require grad
    grad_sparse = conv.weight.grad.clone()
    conv.weight.grad = None
    out = F.conv3d(dense, to_dense_weight(conv.weight, kernel_size), padding=kernel_size // 2)
    (read_dense(out, x.coords, 1) * probe).sum().backward()
    torch.testing.assert_close(grad_sparse, conv.weight.grad)
