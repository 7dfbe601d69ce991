"""bench/proposal_search.py's replay: the box-free stop rule and scene exclusion on recorded traces."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.unit

BENCH = Path(__file__).resolve().parents[1] / "bench"


@pytest.fixture(scope="module")
def bench():
    sys.path.insert(0, str(BENCH))  # the script imports its sibling `records`
    spec = importlib.util.spec_from_file_location("proposal_search_bench", BENCH / "proposal_search.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up
    spec.loader.exec_module(module)
    return module


CAN = list(range(0, 100))  # the can's surface cells


def _frame(bench, glue_ranks: list[tuple[float, bool]], glue_supports: list[list[int]], absent_conf: float, absent_on=CAN[:40]) -> list:
    """One frame: the can found at once, glue's crops and an absent object (duck) posed on
    `absent_on` (the can's surface unless told)."""
    trace = bench.Trace
    return [
        trace(0, 5, True, True, [(0.98, True)], [500.0], [0.98], [None], [CAN]),
        trace(
            0, 11, True, True, glue_ranks, [400.0] * len(glue_ranks), [c for c, _ in glue_ranks], [None] * len(glue_ranks), glue_supports
        ),
        trace(
            0, 9, False, False, [(absent_conf, False), (0.1, False)], [300.0, 200.0], [absent_conf, 0.1], [None, None], [absent_on, [500]]
        ),
    ]


def test_without_exclusion_a_pose_on_another_objects_surface_stops_the_search_and_wins(bench) -> None:
    frame = _frame(bench, [(0.96, False), (0.9, True)], [CAN[10:50], list(range(300, 340))], absent_conf=0.8)
    result = bench.replay(frame, 3, 5, 0.95, -50.0, 0.5)
    assert result["ADD(S)-0.1d"] == 0.5  # the can right, glue stopped on the can
    assert result["absent >= threshold"] == 1.0
    assert result["crops/frame"] == 1 + 1 + 2  # the duck's 0.8 does not settle it: its second crop too


def test_with_exclusion_the_excluded_pose_neither_settles_nor_wins(bench) -> None:
    frame = _frame(bench, [(0.96, False), (0.9, True)], [CAN[10:50], list(range(300, 340))], absent_conf=0.8)
    result = bench.replay(frame, 3, 5, 0.95, -50.0, 0.5, exclusion=0.2, exclusion_confidence=0.7)
    assert result["ADD(S)-0.1d"] == 1.0  # glue searched on, its second crop chosen
    assert result["absent >= threshold"] == 0.0  # the duck's pose on the can is excluded, its other one is 0.1
    assert result["crops/frame"] == 1 + 2 + 2


def test_exclusion_leaves_poses_on_their_own_surfaces_alone(bench) -> None:
    frame = _frame(
        bench, [(0.96, True), (0.9, False)], [list(range(300, 340)), CAN[10:50]], absent_conf=0.8, absent_on=list(range(600, 640))
    )
    assert bench.replay(frame, 3, 5, 0.95, -50.0, 0.5)["absent >= threshold"] == 1.0  # confident, but on nothing claimed
    assert bench.replay(frame, 3, 5, 0.95, -50.0, 0.5, exclusion=0.2) == bench.replay(frame, 3, 5, 0.95, -50.0, 0.5)
