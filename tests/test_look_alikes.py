"""Look-alike poses (`fcgf6d.look_alikes`): which turns geometry cannot see, and that a rendered
label tells them apart."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fcgf6d.look_alikes import colour_correlation, look_alike_turns, resolve_by_colour, turned_pose
from fcgf6d.metrics import add
from fcgf6d.objects import LMO_NAMES, load_catalogue, sample_surface
from fcgf6d.registration import point_spacing_mm
from tests.paths import HOPE_MODELS, LMO_MODELS

pytestmark = pytest.mark.unit


def _surface(obj, n: int = 1500):
    points, colors, normals = sample_surface(obj, n, np.random.default_rng(0))
    return points.astype(np.float64), colors.astype(np.float64), normals.astype(np.float64)


def _angle_deg(turn: np.ndarray) -> float:
    return float(np.rad2deg(Rotation.from_matrix(turn[:3, :3]).magnitude()))


def test_a_cylinder_has_look_alikes_all_round_its_axis() -> None:
    rng = np.random.default_rng(1)
    angle = rng.uniform(0, 2 * np.pi, 3000)
    height = rng.uniform(-50, 50, 3000)
    points = np.stack([30 * np.cos(angle), 30 * np.sin(angle), height], 1)  # radius 30, length 100
    turns = look_alike_turns(points, diameter_mm=float(np.hypot(60, 100)))
    axes = np.array([Rotation.from_matrix(t[:3, :3]).as_rotvec() for t in turns])
    about_z = [abs(a[2]) / np.linalg.norm(a) > 0.99 for a in axes]
    # Turns about the axis of 30 deg and more move points by > 0.1 d; turned upside down too.
    assert sum(about_z) >= 10
    assert any(abs(_angle_deg(t) - 180) < 1 and not z for t, z in zip(turns, about_z))
    assert all(_angle_deg(t) > 29 for t in turns)


def test_lmo_objects_have_few_look_alikes() -> None:
    catalogue = {o.id: o for o in load_catalogue(LMO_MODELS, names=LMO_NAMES)}
    # Declared symmetric (eggbox, glue) they are left out: their metric takes the turns as equal.
    counts = {oid: len(look_alike_turns(_surface(o)[0], o.diameter_mm)) for oid, o in catalogue.items() if not o.symmetric}
    assert len(counts) == 6 and counts[1] == counts[8] == counts[12] == 0, counts  # ape, driller, holepuncher
    assert max(counts.values()) <= 1, counts  # the can's handle-less half turn at most


def test_look_alike_turns_checks_its_arguments() -> None:
    with pytest.raises(ValueError, match=r"\(N >= 4, 3\)"):
        look_alike_turns(np.zeros((10, 2)), 100.0)
    with pytest.raises(ValueError, match="positive"):
        look_alike_turns(np.random.default_rng(0).normal(size=(10, 3)), 0.0)


def test_colour_correlation_ignores_gain_and_offset_per_channel() -> None:
    rng = np.random.default_rng(2)
    model = rng.uniform(0, 1, (200, 3))
    seen = model * np.array([0.5, 0.8, 1.2]) + np.array([0.1, 0.0, -0.05])
    assert colour_correlation(model, seen) == pytest.approx(1.0)
    assert colour_correlation(model, rng.permutation(seen)) < 0.3
    flat = model.copy()
    flat[:, 0] = 0.5
    assert colour_correlation(flat, seen) == pytest.approx(2 / 3)  # a flat channel counts 0


@pytest.fixture(scope="module")
def hope_frame():
    from training.synth.config import CameraConfig, SynthConfig, ViewConfig
    from training.synth.writer import render_scene

    catalogue = load_catalogue(HOPE_MODELS)
    # 640x480: at 320x240 the soup can shows too little of its label (gt correlation 0.44).
    cfg = SynthConfig(camera=CameraConfig().scaled(640, 480), view=ViewConfig(shadows=False), frames_per_scene=1)
    frame = next(iter(render_scene(catalogue, cfg, 3, 0, nthreads=1)))
    return {o.id: o for o in catalogue}, frame


def test_the_label_tells_a_turned_hope_object_from_the_right_pose(hope_frame) -> None:
    catalogue, frame = hope_frame
    checked = 0
    for inst in frame.instances:
        obj = catalogue[inst.obj_id]
        if inst.visib_fract < 0.8:
            continue
        points, colors, normals = _surface(obj)
        turns = look_alike_turns(points, obj.diameter_mm)
        if len(turns) == 0:
            continue
        spacing = point_spacing_mm(points)
        R, t = np.asarray(inst.R_m2c, np.float64), np.asarray(inst.t_m2c, np.float64)
        args = (frame.depth_mm.astype(np.float32), frame.rgb, np.asarray(frame.K, np.float64), 10.0, spacing, 0.1)
        # The right pose stays as it is (or moves within ADD's tolerance).
        kept = resolve_by_colour(points, normals, colors, turns, R, t, *args)
        if kept is not None:
            assert add(points, R, t, *kept) < 0.1 * obj.diameter_mm
        # Its farthest-turned look-alike is turned back.
        turn = max(turns, key=_angle_deg)
        R_wrong, t_wrong = turned_pose(R, t, np.linalg.inv(turn))
        assert add(points, R, t, R_wrong, t_wrong) > 0.1 * obj.diameter_mm
        found = resolve_by_colour(points, normals, colors, turns, R_wrong, t_wrong, *args)
        assert found is not None, inst.obj_id
        assert add(points, R, t, *found) < 0.1 * obj.diameter_mm, inst.obj_id
        checked += 1
    assert checked >= 4
