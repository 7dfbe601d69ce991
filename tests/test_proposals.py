"""Geometric object proposals (fcgf6d.proposals) on the project's renders and on made-up clouds."""

from __future__ import annotations

import numpy as np
import pytest

from fcgf6d.frames import Detection
from fcgf6d.geometry import backproject
from fcgf6d.objects import sample_surface
from fcgf6d.proposals import ProposalConfig, chroma_histogram, object_proposals, proposal_detections, remove_planes, sphere_box

pytestmark = pytest.mark.unit


def _object_specs(catalogue) -> list[tuple[int, float, np.ndarray]]:
    rng = np.random.default_rng(0)
    return [
        (o.id, float(o.diameter_mm), chroma_histogram(sample_surface(o, 2048, rng)[1], ProposalConfig().chroma_bins)) for o in catalogue
    ]


def test_proposals_put_a_candidate_near_most_visible_objects(rendered_frames, lmo_catalogue) -> None:
    specs = _object_specs(lmo_catalogue)
    by_id = {o.id: o for o in lmo_catalogue}
    hits = total = 0
    for frame in rendered_frames:
        cloud = backproject(frame.depth.astype(np.float32), frame.K, 1.0, frame.rgb)
        proposals = object_proposals(cloud.points_mm, cloud.colors, frame.K, frame.depth.shape, specs, 3, ProposalConfig())
        assert set(proposals) == {s[0] for s in specs}
        for inst in frame.instances:
            if inst["visib_fract"] < 0.5:
                continue
            obj = by_id[inst["obj_id"]]
            centre = inst["R"] @ (0.5 * (obj.vertices.min(0) + obj.vertices.max(0))) + inst["t"]
            total += 1
            hits += any(np.linalg.norm(p.centre_mm - centre) < 0.35 * obj.diameter_mm for p in proposals[obj.id])
    assert total >= 5 and hits >= 0.7 * total, (hits, total)


def test_proposals_of_one_object_are_distinct_ranked_and_inside_the_image(rendered_frames, lmo_catalogue) -> None:
    frame = rendered_frames[0]
    cloud = backproject(frame.depth.astype(np.float32), frame.K, 1.0, frame.rgb)
    specs = _object_specs(lmo_catalogue)
    proposals = object_proposals(cloud.points_mm, cloud.colors, frame.K, frame.depth.shape, specs, 4, ProposalConfig())
    h, w = frame.depth.shape
    for obj_id, _diameter, _ in specs:
        found = proposals[obj_id]
        assert 1 <= len(found) <= 4
        assert [p.score for p in found] == sorted((p.score for p in found), reverse=True)
        for p in found:
            x, y, bw, bh = p.bbox
            assert 0 <= x and 0 <= y and x + bw <= w + 1e-6 and y + bh <= h + 1e-6 and bw >= 1 and bh >= 1
    # The same frame and settings give the same proposals.
    again = object_proposals(cloud.points_mm, cloud.colors, frame.K, frame.depth.shape, specs, 4, ProposalConfig())
    assert all(np.allclose(a.centre_mm, b.centre_mm) for i in proposals for a, b in zip(proposals[i], again[i]))
    dets = proposal_detections(proposals, 0)
    assert all(isinstance(d, Detection) and d.centre_mm is not None for d in dets) and len(dets) == len(specs)
    # `box_radius` sizes the boxes only: the same centres, each box the sphere of that many diameters.
    narrow = object_proposals(cloud.points_mm, cloud.colors, frame.K, frame.depth.shape, specs, 4, ProposalConfig(box_radius=0.4))
    for obj_id, diameter, _ in specs:
        for wide_p, narrow_p in zip(proposals[obj_id], narrow[obj_id]):
            np.testing.assert_allclose(narrow_p.centre_mm, wide_p.centre_mm)
            assert narrow_p.bbox == sphere_box(narrow_p.centre_mm, 0.4 * diameter, frame.K, frame.depth.shape)
            assert narrow_p.bbox[2] <= wide_p.bbox[2] and narrow_p.bbox[3] <= wide_p.bbox[3]


def test_remove_planes_drops_a_table_and_keeps_what_stands_on_it() -> None:
    rng = np.random.default_rng(1)
    table = np.column_stack([rng.uniform(-400, 400, 6000), rng.uniform(-400, 400, 6000), 1000 + rng.normal(0, 1.0, 6000)])
    box = rng.uniform(-40, 40, (800, 3)) + [0, 0, 950]
    keep = remove_planes(np.vstack([table, box]).astype(np.float32), ProposalConfig(), rng)
    assert keep[:6000].mean() < 0.02 and keep[6000:].mean() > 0.7


def test_an_empty_or_flat_frame_has_no_proposals(lmo_catalogue) -> None:
    specs = _object_specs(lmo_catalogue[:2])
    K = np.array([[570.0, 0, 320], [0, 570, 240], [0, 0, 1]])
    empty = object_proposals(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32), K, (480, 640), specs, 3, ProposalConfig())
    assert empty == {specs[0][0]: [], specs[1][0]: []}
    grid = np.stack(np.meshgrid(np.linspace(-300, 300, 120), np.linspace(-300, 300, 120)), -1).reshape(-1, 2)
    wall = np.column_stack([grid, np.full(len(grid), 900.0)]).astype(np.float32)
    flat = object_proposals(wall, np.full_like(wall, 0.5), K, (480, 640), specs, 3, ProposalConfig())
    assert all(v == [] for v in flat.values())


def test_bad_arguments_name_the_bad_value() -> None:
    K = np.eye(3)
    with pytest.raises(ValueError, match="points_mm and colors"):
        object_proposals(np.zeros((5, 2), np.float32), np.zeros((5, 3), np.float32), K, (4, 4), [], 1, ProposalConfig())
    with pytest.raises(ValueError, match="per_object"):
        object_proposals(np.zeros((5, 3), np.float32), np.zeros((5, 3), np.float32), K, (4, 4), [], 0, ProposalConfig())
    with pytest.raises(ValueError, match="colors must be"):
        chroma_histogram(np.zeros((3, 4)), 8)
    with pytest.raises(ValueError):
        ProposalConfig(voxel_mm=0)


def test_sphere_box_is_the_projected_sphere_clipped_to_the_image() -> None:
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    x, y, w, h = sphere_box(np.array([0.0, 0.0, 1000.0]), 100.0, K, (480, 640))
    assert (x, y, w, h) == pytest.approx((270.0, 190.0, 100.0, 100.0))
    x, y, w, h = sphere_box(np.array([-700.0, 0.0, 1000.0]), 100.0, K, (480, 640))
    assert x == 0.0 and w == pytest.approx(20.0)


def test_chroma_histogram_is_a_density_that_ignores_brightness() -> None:
    rng = np.random.default_rng(2)
    colours = rng.uniform(0.1, 1.0, (500, 3))
    bright, dark = chroma_histogram(colours, 16), chroma_histogram(0.3 * colours, 16)
    assert bright.sum() == pytest.approx(1.0) and (bright > 0).all()
    np.testing.assert_allclose(bright, dark, atol=1e-6)
