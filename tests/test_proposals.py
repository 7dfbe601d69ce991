"""Geometric object proposals (fcgf6d.proposals) on the project's renders and on made-up clouds."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import rendered_frame
from fcgf6d.frames import Detection
from fcgf6d.geometry import backproject
from fcgf6d.objects import sample_surface
from fcgf6d.proposals import (
    ProposalConfig,
    chroma_histogram,
    object_colour_model,
    object_proposals,
    proposal_detections,
    remove_planes,
    sphere_box,
)

pytestmark = pytest.mark.unit


def _object_specs(catalogue) -> list[tuple[int, float, np.ndarray]]:
    rng = np.random.default_rng(0)
    return [
        (o.id, float(o.diameter_mm), chroma_histogram(sample_surface(o, 2048, rng)[1], ProposalConfig().chroma_bins)) for o in catalogue
    ]


def _proposed(frame, proposals, by_id) -> tuple[int, int]:
    """(instances at least half visible with a proposal of their object within 0.35 of its
    diameter of their centre, instances at least half visible) in one rendered frame."""
    found = total = 0
    for inst in frame.instances:
        if inst["visib_fract"] < 0.5:
            continue
        obj = by_id[inst["obj_id"]]
        centre = inst["R"] @ (0.5 * (obj.vertices.min(0) + obj.vertices.max(0))) + inst["t"]
        total += 1
        found += any(np.linalg.norm(p.centre_mm - centre) < 0.35 * obj.diameter_mm for p in proposals[obj.id])
    return found, total


def test_proposals_put_a_candidate_near_most_visible_objects(rendered_frames, lmo_catalogue) -> None:
    specs = _object_specs(lmo_catalogue)
    by_id = {o.id: o for o in lmo_catalogue}
    hits = total = 0
    for frame in rendered_frames:
        cloud = backproject(frame.depth.astype(np.float32), frame.K, 1.0, frame.rgb)
        proposals = object_proposals(cloud.points_mm, cloud.colors, frame.K, frame.depth.shape, specs, 3, ProposalConfig())
        assert set(proposals) == {s[0] for s in specs}
        found, seen = _proposed(frame, proposals, by_id)
        hits, total = hits + found, total + seen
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
    with pytest.raises(ValueError, match="low <= high"):
        ProposalConfig(cast_red_log=(0.3, 0.1))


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


def test_object_colour_model_keeps_the_objects_colours_and_covers_a_warm_camera(lmo_catalogue) -> None:
    duck = next(o for o in lmo_catalogue if o.name == "duck")
    colours = sample_surface(duck, 2048, np.random.default_rng(3))[1].astype(np.float64)
    plain_cfg, cast_cfg = ProposalConfig(cast_share=0.0), ProposalConfig()
    plain, cast = object_colour_model(colours, plain_cfg), object_colour_model(colours, cast_cfg)
    np.testing.assert_array_equal(plain, chroma_histogram(colours, plain_cfg.chroma_bins))
    assert cast.sum() == pytest.approx(1.0) and (cast > 0).all()

    def mean_log_density(model: np.ndarray, rgb: np.ndarray) -> float:
        bins = (np.clip(rgb / rgb.sum(1, keepdims=True), 0, 1 - 1e-9)[:, :2] * model.shape[0]).astype(int)
        return float(np.log(model[bins[:, 0], bins[:, 1]]).mean())

    warm = np.clip(colours * [1.3, 1.0, 1.0], 0, 1)
    # Seen through a warm camera the duck is far likelier under the spread model...
    assert mean_log_density(cast, warm) > mean_log_density(plain, warm) + 0.25
    # ...while its own colours lose at most what the spread's share takes from them (log 2).
    assert mean_log_density(cast, colours) > mean_log_density(plain, colours) - np.log(2.0)


@pytest.mark.slow
def test_warm_white_balance_keeps_the_proposals_on_the_objects(lmo_catalogue) -> None:
    """Full-size renders (seed 7) through a camera with red gain 1.3, as real sensors run warm: the
    colour model spread over warm casts finds more instances than the object's colours alone, and
    loses nothing under a neutral camera."""
    from training.synth.config import SynthConfig, ViewConfig
    from training.synth.writer import render_scene

    by_id = {o.id: o for o in lmo_catalogue}

    plain_cfg, cast_cfg = ProposalConfig(cast_share=0.0), ProposalConfig()

    def hits(red_gain: float) -> tuple[tuple[int, int], tuple[int, int]]:
        """(found, total) with the object's colours alone and with the spread model, on the same frames."""
        synth = SynthConfig(view=ViewConfig(shadows=False, red_gain=(red_gain, red_gain)), frames_per_scene=1)
        frames = [rendered_frame(*render_scene(lmo_catalogue, synth, 7, scene_id, nthreads=1)) for scene_id in range(8)]
        counts = []
        for cfg in (plain_cfg, cast_cfg):
            rng = np.random.default_rng(0)
            specs = [(o.id, float(o.diameter_mm), object_colour_model(sample_surface(o, 2048, rng)[1], cfg)) for o in lmo_catalogue]
            found = total = 0
            for frame in frames:
                cloud = backproject(frame.depth.astype(np.float32), frame.K, 1.0, frame.rgb)
                proposals = object_proposals(cloud.points_mm, cloud.colors, frame.K, frame.depth.shape, specs, 3, cfg)
                in_frame = _proposed(frame, proposals, by_id)
                found, total = found + in_frame[0], total + in_frame[1]
            counts.append((found, total))
        return counts[0], counts[1]

    (warm_plain, total), (warm_cast, _) = hits(1.3)
    (neutral_plain, _), (neutral_cast, _) = hits(1.0)
    assert total >= 30
    assert warm_cast >= warm_plain + 3 and warm_cast >= 0.75 * total, (warm_plain, warm_cast, total)
    assert neutral_cast >= neutral_plain - 1, (neutral_plain, neutral_cast, total)
