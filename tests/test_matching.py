"""fcgf6d.matching against brute-force references on random features."""

from __future__ import annotations

import pytest
import torch

from fcgf6d.matching import mutual_nearest, nearest_neighbours

pytestmark = pytest.mark.unit


def _features(m: int, n: int, f: int, seed: int, dtype: torch.dtype = torch.float64) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(m, f, generator=g, dtype=dtype), torch.randn(n, f, generator=g, dtype=dtype)


def _brute_mutual(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    d = torch.cdist(a.double(), b.double())
    nn_ab, nn_ba = d.argmin(1), d.argmin(0)
    obj = torch.arange(len(a))
    keep = nn_ba[nn_ab] == obj
    return torch.stack([obj[keep], nn_ab[keep]], 1)


def test_mutual_matches_brute_force() -> None:
    a, b = _features(300, 2000, 16, seed=0)
    pairs = mutual_nearest(a, b)
    expected = _brute_mutual(a, b)
    assert pairs.dtype == torch.int64 and pairs.shape[1] == 2
    assert len(expected) > 50  # the test must see a fair number of mutual pairs
    torch.testing.assert_close(pairs, expected, rtol=0, atol=0)


@pytest.mark.parametrize("budget_mb", [0.001, 0.05, 1.0, 64.0])
def test_mutual_independent_of_tiling(budget_mb: float) -> None:
    # 0.001 MB = 131 float64 elements: tiles of 1 x 131, so rows and columns are both chunked.
    a, b = _features(120, 700, 8, seed=1)
    torch.testing.assert_close(mutual_nearest(a, b, budget_mb=budget_mb), _brute_mutual(a, b), rtol=0, atol=0)


def test_mutual_float32_agrees_where_not_near_tie() -> None:
    a, b = _features(400, 5000, 32, seed=2, dtype=torch.float32)
    pairs = mutual_nearest(a, b, budget_mb=0.5)
    d = torch.cdist(a.double(), b.double())
    two = d.topk(2, dim=1, largest=False).values
    clear_rows = (two[:, 1] - two[:, 0]) > 1e-3  # float32 rounding cannot reorder these
    two_cols = d.topk(2, dim=0, largest=False).values
    clear_cols = (two_cols[1] - two_cols[0]) > 1e-3
    expected = _brute_mutual(a, b)
    mask = clear_rows[expected[:, 0]] & clear_cols[expected[:, 1]]
    got = {tuple(p) for p in pairs.tolist()}
    assert all(tuple(p) in got for p in expected[mask].tolist())
    assert mask.float().mean() > 0.9


def test_mutual_pairs_are_one_to_one_on_ties() -> None:
    a, b = _features(50, 200, 4, seed=3)
    a = torch.cat([a, a[:5]])  # objects 50..54 duplicate 0..4: equal distances to every scene point
    pairs = mutual_nearest(a, b, budget_mb=0.002)
    assert len(torch.unique(pairs[:, 1])) == len(pairs)
    assert (pairs[:, 0] < 50).all()  # the lower index wins a tie


def test_top_k_matches_brute_force() -> None:
    a, b = _features(200, 1500, 16, seed=4)
    pairs = mutual_nearest(a, b, budget_mb=0.01, top_k=3)
    ref = torch.cdist(a, b).topk(3, dim=1, largest=False).indices
    assert pairs.shape == (600, 2)
    torch.testing.assert_close(pairs[:, 0], torch.arange(200).repeat_interleave(3))
    torch.testing.assert_close(pairs[:, 1], ref.reshape(-1))


def test_nearest_neighbours_distances() -> None:
    a, b = _features(64, 300, 8, seed=5)
    dist, idx = nearest_neighbours(a, b, k=2, budget_mb=0.001)
    ref_d, ref_i = torch.cdist(a, b).topk(2, dim=1, largest=False)
    torch.testing.assert_close(idx, ref_i)
    torch.testing.assert_close(dist, ref_d)


def test_empty_and_bad_input() -> None:
    a, b = _features(10, 20, 4, seed=6)
    assert mutual_nearest(a[:0], b).shape == (0, 2)
    assert mutual_nearest(a, b[:0]).shape == (0, 2)
    with pytest.raises(ValueError, match="feature widths"):
        mutual_nearest(a, b[:, :3])
    with pytest.raises(ValueError, match="2-d"):
        mutual_nearest(a[0], b)
    with pytest.raises(ValueError, match="top_k"):
        mutual_nearest(a, b, top_k=0)
    with pytest.raises(ValueError, match="budget_mb"):
        mutual_nearest(a, b, budget_mb=0)
