"""Scene exclusion (fcgf6d.exclusion): which candidate poses of different objects may not share a surface."""

from __future__ import annotations

import numpy as np
import pytest

from fcgf6d.exclusion import excluded_candidates, support_cells

pytestmark = pytest.mark.unit


def _cells(start: int, stop: int) -> np.ndarray:
    return np.arange(start, stop, dtype=np.int64)


def _exclude(candidates, supports, share=0.3, confidence=0.7):
    calls: list[tuple[int, int]] = []

    def support(key: int, index: int) -> np.ndarray:
        calls.append((key, index))
        return supports[(key, index)]

    return excluded_candidates(candidates, support, share, confidence), calls


def test_a_confident_pose_excludes_a_doubtful_one_on_its_surface_and_the_loser_takes_its_next_candidate() -> None:
    # Object 2's best candidate lies on object 1's surface; its second one elsewhere.
    supports = {(1, 0): _cells(0, 100), (2, 0): _cells(50, 80), (2, 1): _cells(200, 230)}
    removed, _ = _exclude({1: [0.9], 2: [0.6, 0.4]}, supports)
    assert removed == {1: set(), 2: {0}}


def test_when_both_reach_the_confidence_the_larger_support_wins_whatever_the_scores() -> None:
    # The small object's pose on the big one's surface scores higher, but explains less.
    supports = {(1, 0): _cells(0, 100), (2, 0): _cells(10, 40)}
    removed, _ = _exclude({1: [0.8], 2: [0.95]}, supports)
    assert removed == {1: set(), 2: {0}}
    removed, _ = _exclude({1: [0.95], 2: [0.8]}, {(1, 0): _cells(10, 40), (2, 0): _cells(0, 100)})
    assert removed == {1: {0}, 2: set()}


def test_doubtful_poses_do_not_exclude_each_other() -> None:
    removed, calls = _exclude({1: [0.5], 2: [0.6]}, {(1, 0): _cells(0, 100), (2, 0): _cells(0, 100)})
    assert removed == {1: set(), 2: set()}
    assert calls == []  # no support is computed for a pair that cannot conflict


def test_a_share_at_the_limit_is_no_conflict_and_one_above_it_is() -> None:
    supports = {(1, 0): _cells(0, 100), (2, 0): _cells(70, 170)}  # 30 of 100 shared
    removed, _ = _exclude({1: [0.9], 2: [0.5]}, supports, share=0.3)
    assert removed == {1: set(), 2: set()}
    removed, _ = _exclude({1: [0.9], 2: [0.5]}, supports, share=0.29)
    assert removed == {1: set(), 2: {0}}


def test_an_object_whose_every_candidate_conflicts_keeps_none_and_others_are_untouched() -> None:
    supports = {(1, 0): _cells(0, 100), (2, 0): _cells(0, 50), (2, 1): _cells(40, 90), (3, 0): _cells(500, 600)}
    removed, calls = _exclude({1: [0.9], 2: [0.6, 0.3], 3: [0.8]}, supports)
    assert removed == {1: set(), 2: {0, 1}, 3: set()}
    assert len(calls) == len(set(calls))  # each support computed once


def test_objects_without_candidates_and_an_empty_support_take_part_without_conflict() -> None:
    removed, _ = _exclude({1: [], 2: [0.9], 3: [0.8]}, {(2, 0): _cells(0, 0), (3, 0): _cells(0, 10)})
    assert removed == {1: set(), 2: set(), 3: set()}


@pytest.mark.parametrize("share", [0.0, -0.1, 1.5])
def test_a_share_outside_zero_to_one_is_refused(share: float) -> None:
    with pytest.raises(ValueError, match="share"):
        excluded_candidates({1: [0.9]}, lambda key, index: _cells(0, 1), share, 0.7)


def _model_points(model, count: int = 2048) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    index = rng.choice(len(model.vertices), size=min(count, len(model.vertices)), replace=False)
    return model.vertices[index].astype(np.float64), model.vertex_normals[index].astype(np.float64)


def _mask_cells(mask: np.ndarray, cell_px: int) -> set[int]:
    rows, cols = np.nonzero(mask)
    columns = -(-mask.shape[1] // cell_px)
    return set((rows // cell_px * columns + cols // cell_px).tolist())


def test_the_support_of_a_true_pose_lies_on_its_visible_mask_and_a_pose_in_front_of_the_surface_has_none(
    rendered_frames, lmo_catalogue
) -> None:
    ratios = []
    for frame in rendered_frames:
        for inst in frame.instances:
            if inst["visib_fract"] < 0.5:
                continue
            points, normals = _model_points(next(m for m in lmo_catalogue if m.id == inst["obj_id"]))
            cells = support_cells(points, normals, inst["R"], inst["t"], frame.depth.astype(np.float64), frame.K, 10.0)
            on_mask = np.isin(cells, sorted(_mask_cells(inst["mask_visib"], 4)))
            assert len(cells) > 10 and on_mask.mean() > 0.9, (inst["obj_id"], len(cells), on_mask.mean())
            floating = inst["t"] - np.array([0.0, 0.0, 60.0])  # in the free space before the object
            cells_floating = support_cells(points, normals, inst["R"], floating, frame.depth.astype(np.float64), frame.K, 10.0)
            ratios.append(len(cells_floating) / len(cells))
    # Where an occluder stands before the object the floating model may touch it: few cells.
    assert len(ratios) >= 3 and np.median(ratios) < 0.05 and max(ratios) < 0.3, ratios


def test_true_poses_of_different_objects_share_almost_no_support_even_where_one_occludes_the_other(rendered_frames, lmo_catalogue) -> None:
    for frame in rendered_frames:
        supports = []
        for inst in frame.instances:
            points, normals = _model_points(next(m for m in lmo_catalogue if m.id == inst["obj_id"]))
            supports.append(support_cells(points, normals, inst["R"], inst["t"], frame.depth.astype(np.float64), frame.K, 10.0))
        for i, a in enumerate(supports):
            for b in supports[i + 1 :]:
                smaller = min(len(a), len(b))
                if smaller:
                    assert len(np.intersect1d(a, b)) / smaller < 0.3
