"""Requests without detections on the bundled model: proposals, then crop searches (fcgf6d.proposals, fcgf6d.search_policy).

Frames are fresh renders (seeds no split uses) at the LM-O camera's full size, sent through the
real HTTP service on the bundled store.
"""

from __future__ import annotations

import json

import httpx
import numpy as np
import pytest

from conftest import RenderedFrame, compare_poses_to_ground_truth, rendered_frame
from model_store import ModelStore, default_root
from paths import LMO_MODELS

pytestmark = [pytest.mark.model, pytest.mark.slow]


def _render(seed: int, objects: tuple[int, int], second_instance: float) -> RenderedFrame:
    from fcgf6d.objects import LMO_NAMES, load_catalogue
    from training.synth.config import LayoutConfig, SynthConfig
    from training.synth.writer import render_scene

    catalogue = load_catalogue(LMO_MODELS, names=LMO_NAMES)
    cfg = SynthConfig(layout=LayoutConfig(objects_per_scene=objects, second_instance_prob=second_instance), frames_per_scene=1)
    (frame,) = render_scene(catalogue, cfg, seed, 0, nthreads=1)
    return rendered_frame(frame)


@pytest.fixture(scope="module")
def server(live_server):
    with live_server(model_store=default_root(), reload_poll_s=0, cpu_threads=2, request_timeout_s=120) as running:
        yield running


@pytest.fixture(scope="module")
def threshold() -> float:
    return float(ModelStore(default_root()).read_manifest("lmo@production")["confidence"]["threshold"])


def _estimate(server, frame: RenderedFrame, **parts) -> dict:
    response = httpx.post(f"{server.url}/estimate", files=frame.parts(**parts), timeout=120)
    assert response.status_code == 200, response.text
    return response.json()


def test_frames_without_detections_get_most_objects_within_a_tenth_of_their_diameter(server, lmo_catalogue, threshold) -> None:
    right_visible = visible_total = 0
    for seed in (6162, 6165):  # 6 objects each, all at least 80 % visible
        frame = _render(seed=seed, objects=(6, 6), second_instance=0.0)
        visible = {i["obj_id"] for i in frame.instances if i["visib_fract"] >= 0.5}
        answer = _estimate(server, frame)  # all objects, no detections
        assert answer["timings_ms"]["proposals"] > 0
        # Boxes only fall back: a request without any has no such stage.
        assert "fallback" not in answer["timings_ms"], answer["timings_ms"]
        matched = compare_poses_to_ground_truth(answer["poses"], frame, lmo_catalogue)
        right = {m["object_id"] for m in matched if m["success"]}
        right_visible += len(right & visible)
        visible_total += len(visible)
        # Confident answers are right: absent objects and wrong poses stay below the threshold.
        confident_wrong = [m for m, p in zip(matched, answer["poses"]) if p["confidence"] >= threshold and not m["success"]]
        assert len(confident_wrong) <= 1, confident_wrong
    assert right_visible >= 0.6 * visible_total, (right_visible, visible_total)


def test_objects_not_in_the_frame_come_back_below_the_threshold(server, threshold) -> None:
    """Each absent object's best pose is on something else: its confidence must say so. On the
    held-out split 8 of 61 wrong box-free answers reached the threshold (model card), so two
    frames with 5 absent objects each may hold one such answer, not more."""
    scores = []
    for seed in (6262, 6369):
        frame = _render(seed=seed, objects=(3, 3), second_instance=0.0)
        absent = sorted({1, 5, 6, 8, 9, 10, 11, 12} - {i["obj_id"] for i in frame.instances})
        answer = _estimate(server, frame, objects=absent)
        assert set(answer["not_found"]) | {p["object_id"] for p in answer["poses"]} == set(absent)
        scores += [p["confidence"] for p in answer["poses"]] + [0.0] * len(answer["not_found"])
    assert len(scores) == 10
    assert sum(s >= threshold for s in scores) <= 1, scores
    assert float(np.median(scores)) < 0.5 * threshold, scores


def test_two_instances_of_one_object_both_come_back_with_max_instances_2(server, lmo_catalogue) -> None:
    frame = _render(seed=6364, objects=(3, 3), second_instance=1.0)  # the duck twice
    ids = [i["obj_id"] for i in frame.instances if i["visib_fract"] >= 0.5]
    twice = sorted({i for i in ids if ids.count(i) == 2})
    assert twice, "the layout was asked for a second instance"
    answer = _estimate(server, frame, objects=twice[:1], max_instances=2)
    matched = compare_poses_to_ground_truth(answer["poses"], frame, lmo_catalogue)
    assert [p["instance"] for p in answer["poses"]] == [0, 1]
    # Two distinct instances, each within 0.1 d of its own ground truth.
    assert sum(m["success"] for m in matched) == 2, matched
    t0, t1 = (np.asarray(p["t"]) for p in answer["poses"])
    assert np.linalg.norm(t0 - t1) > 0.5 * lmo_catalogue[[o.id for o in lmo_catalogue].index(twice[0])].diameter_mm


def test_detections_still_take_the_boxed_path(server) -> None:
    frame = _render(seed=6162, objects=(6, 6), second_instance=0.0)
    inst = max(frame.instances, key=lambda i: i["visib_fract"])
    answer = _estimate(server, frame, objects=[inst["obj_id"]], detections=[{"object_id": inst["obj_id"], "bbox": inst["bbox_visib"]}])
    assert "proposals" not in answer["timings_ms"] or answer["timings_ms"]["proposals"] is None
    assert json.dumps(answer["poses"])  # a pose answer, boxed
    assert [p["object_id"] for p in answer["poses"]] == [inst["obj_id"]]


@pytest.mark.parametrize(
    "extra",
    [
        {"detections": [{"object_id": 5, "bbox": [0, 0, 2, 2]}]},  # every object: 5 boxed, the rest box-free
        {"objects": [5, 9], "detections": [{"object_id": 5, "bbox": [5000, 5000, 40, 40]}]},  # a box outside the image
    ],
)
def test_a_box_without_points_beside_box_free_objects_is_not_found_not_a_500(server, extra) -> None:
    # Issue 33 row 2: the whole-scene sample is left out once box-free proposals exist, and the
    # boxed object, with no crop, made solve raise (a 500).
    frame = _render(seed=6162, objects=(6, 6), second_instance=0.0)
    answer = _estimate(server, frame, **extra)
    assert 5 in answer["not_found"] and 5 not in [p["object_id"] for p in answer["poses"]], answer
    assert answer["timings_ms"]["proposals"] > 0  # the others were searched without boxes
    searched = set(extra.get("objects", [1, 5, 6, 8, 9, 10, 11, 12])) - {5}
    assert {p["object_id"] for p in answer["poses"]} | set(answer["not_found"]) >= searched
