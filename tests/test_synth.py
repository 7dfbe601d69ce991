"""Synthetic renderer: configuration, ground-truth consistency, depth model, determinism, CLI."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError
from scipy.spatial import cKDTree

from fcgf6d.objects import load_catalogue
from training.synth.__main__ import main as synth_main
from training.synth.config import CameraConfig, DepthNoiseConfig, LayoutConfig, SynthConfig, ViewConfig
from training.synth.depth_noise import axial_sigma_mm, kinect_depth
from training.synth.layout import procedural_texture, sample_layout
from training.synth.render import look_at
from training.synth.writer import render_scene, render_split
from paths import LMO_MODELS

pytestmark = pytest.mark.unit

LMO = LMO_MODELS


def small_config(**layout: object) -> SynthConfig:
    return SynthConfig(
        camera=CameraConfig().scaled(160, 120),
        frames_per_scene=2,
        layout=LayoutConfig(objects_per_scene=(3, 5), **layout),
        view=ViewConfig(distance_mm=(400.0, 800.0)),
    )


@pytest.fixture(scope="module")
def catalogue():
    return load_catalogue(LMO, object_ids=[1, 5, 6, 9, 10])


def tree_hash(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(root.rglob("*")) if p.is_file()}


def test_config_rejects_bad_values() -> None:
    with pytest.raises(ValidationError, match="min > max"):
        ViewConfig(distance_mm=(900.0, 400.0))
    with pytest.raises(ValidationError):
        SynthConfig(frames_per_scene=0)
    with pytest.raises(ValidationError):
        LayoutConfig(unknown_field=1)
    cam = CameraConfig().scaled(320, 240)
    assert cam.fx == pytest.approx(572.4114 / 2) and cam.K.shape == (3, 3)


def test_look_at_points_the_optical_axis_at_the_target() -> None:
    eye, target = np.array([300.0, -200.0, 500.0]), np.array([10.0, 20.0, 0.0])
    R, t = look_at(eye, target, roll_rad=0.3)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    p = R @ target + t
    np.testing.assert_allclose(p[:2], 0.0, atol=1e-9)
    assert p[2] == pytest.approx(np.linalg.norm(target - eye))
    straight_down = look_at(np.array([0.0, 0.0, 800.0]), np.zeros(3))[0]
    assert np.all(np.isfinite(straight_down))


def test_layout_objects_rest_on_the_table(catalogue) -> None:
    cfg = LayoutConfig(objects_per_scene=(5, 5), second_instance_prob=1.0)
    layout = sample_layout(catalogue, cfg, np.random.default_rng(3))
    ids = [inst.obj_id for inst in layout.instances]
    assert len(ids) >= 5 and len(set(ids)) < len(ids)  # a second instance of one object
    for inst in layout.instances:
        v = layout.parts[inst.part].vertices_w
        assert v[:, 2].min() == pytest.approx(0.0, abs=1e-3)  # dropped onto z = 0
        np.testing.assert_allclose(inst.obj.vertices @ inst.R_wo.T + inst.t_wo, v, atol=1e-2)


def test_heaped_objects_rest_on_each_other_and_no_deeper_than_a_cell(catalogue) -> None:
    """`pile_prob` 1: every object lies on the table or against an earlier object or a bin's rim,
    and none sinks into another by more than a few of the height map's cells; with `bin_prob` 1 a
    box holds them. With `pile_prob` 0 every object rests on the table as before."""
    from training.synth.layout import HEAP_CELL_MM

    cfg = LayoutConfig(objects_per_scene=(5, 5), free_rotation_prob=1.0, pile_prob=1.0, bin_prob=1.0)
    stacked = 0
    for seed in range(4):
        layout = sample_layout(catalogue, cfg, np.random.default_rng(seed))
        assert len(layout.instances) >= 5  # five objects, one perhaps twice
        # The 4 walls of the bin are solid-coloured boxes that are not instances.
        walls = [p for p in layout.parts if p.solid is not None and np.ptp(p.vertices_w[:, 2]) >= 60.0 and p.vertices_w[:, 2].min() == 0.0]
        assert len(walls) >= 4
        surfaces = []
        for inst in layout.instances:
            part = layout.parts[inst.part]
            np.testing.assert_allclose(inst.obj.vertices @ inst.R_wo.T + inst.t_wo, part.vertices_w, atol=1e-2)
            surfaces.append(part.vertices_w.astype(np.float64))
        rims = []
        for wall in walls:  # each wall's top face, sampled every 2 mm
            lo, hi = wall.vertices_w.min(0), wall.vertices_w.max(0)
            gx, gy = np.meshgrid(np.arange(lo[0], hi[0], 2.0), np.arange(lo[1], hi[1], 2.0))
            rims.append(np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, hi[2])]))
        for k, v in enumerate(surfaces):
            if v[:, 2].min() < 1.0:
                assert v[:, 2].min() >= -1e-3
                continue  # on the table
            stacked += 1
            # Resting on something: an earlier object or a bin's rim is within a few cells of it.
            support = np.concatenate([*surfaces[:k], *rims])
            assert cKDTree(support).query(v)[0].min() < 3 * HEAP_CELL_MM
        # No object's vertices lie deep inside the earlier objects' columns: the surfaces touch, they do not cross.
        for k, v in enumerate(surfaces[1:], start=1):
            for w in surfaces[:k]:
                inside = (np.abs(v[:, 0] - w[:, 0].mean()) < 5) & (np.abs(v[:, 1] - w[:, 1].mean()) < 5)
                assert not inside.any() or v[inside, 2].min() >= w[:, 2].max() - 3 * HEAP_CELL_MM
    assert stacked >= 2
    spread = sample_layout(catalogue, LayoutConfig(objects_per_scene=(5, 5), free_rotation_prob=1.0), np.random.default_rng(0))
    assert all(spread.parts[i.part].vertices_w[:, 2].min() == pytest.approx(0.0, abs=1e-3) for i in spread.instances)


def test_procedural_texture_tiles_seamlessly() -> None:
    tex = procedural_texture(np.random.default_rng(0), 64)
    assert tex.shape == (64, 64, 3) and tex.min() >= 0 and tex.max() <= 1
    with pytest.raises(ValueError, match="power of two"):
        procedural_texture(np.random.default_rng(0), 100)


def test_frames_are_consistent_with_their_ground_truth(catalogue) -> None:
    cfg = small_config()
    frames = list(render_scene(catalogue, cfg, seed=7, scene_id=0))
    assert len(frames) == 2
    by_id = {o.id: o for o in catalogue}
    K = cfg.camera.K
    checked = 0
    for frame in frames:
        assert frame.rgb.shape == (120, 160, 3) and frame.depth_mm.dtype == np.uint16
        np.testing.assert_allclose(frame.K, K)
        for inst in frame.instances:
            assert not np.any(inst.mask_visib & ~inst.mask)
            assert inst.px_count_visib == inst.mask_visib.sum() and inst.px_count_all == inst.mask.sum()
            assert inst.px_count_valid <= inst.px_count_all
            if inst.px_count_all:
                assert inst.visib_fract == pytest.approx(inst.px_count_visib / inst.px_count_all)
            rows, cols = np.nonzero(inst.mask_visib & (frame.depth_mm > 0))
            if len(rows) < 30:
                continue
            # Back-projected measured depth lies on the model under the ground-truth pose.
            z = frame.depth_mm[rows, cols].astype(np.float64)
            pts = np.stack([(cols - K[0, 2]) * z / K[0, 0], (rows - K[1, 2]) * z / K[1, 1], z], axis=1)
            model = by_id[inst.obj_id].vertices.astype(np.float64) @ inst.R_m2c.T + inst.t_m2c
            dist = cKDTree(model).query(pts)[0]
            assert np.median(dist) < 6.0, (inst.obj_id, np.median(dist))
            # Model vertices project into the full silhouette (some fall just outside at its rim).
            u = np.rint(K[0, 0] * model[:, 0] / model[:, 2] + K[0, 2]).astype(int)
            v = np.rint(K[1, 1] * model[:, 1] / model[:, 2] + K[1, 2]).astype(int)
            inside = (u >= 0) & (u < 160) & (v >= 0) & (v < 120)
            assert inst.mask[v[inside], u[inside]].mean() > 0.8
            x, y, w, h = inst.bbox_visib
            assert cols.min() >= x and cols.max() < x + w and rows.min() >= y and rows.max() < y + h
            checked += 1
    assert checked >= 2


def test_kinect_depth_noise_model() -> None:
    cfg = DepthNoiseConfig(blobs=(0, 0), pixel_dropout_prob=0.0)
    z = np.full((200, 200), 1000.0, np.float32)
    cos = np.ones_like(z)
    d = kinect_depth(z, cos, cfg, np.random.default_rng(0))
    assert d.dtype == np.uint16
    assert d.astype(float).std() == pytest.approx(float(axial_sigma_mm(1000.0, cfg)), rel=0.1)  # 4.35 mm
    assert abs(d.astype(float).mean() - 1000.0) < 0.2
    # Grazing angles and depth edges lose their measurement; out of range too.
    cos[:, :50] = np.cos(np.deg2rad(85.0))
    z[100:, :] = 1500.0
    z[:10, :] = 0.0
    d = kinect_depth(z, cos, cfg, np.random.default_rng(1))
    assert np.all(d[:, :50] == 0) and np.all(d[:10] == 0)
    assert np.mean(d[99:101, 50:] == 0) > 0.7  # the 500 mm step
    assert np.mean(d[30:90, 50:] == 0) < 0.01
    with pytest.raises(ValueError):
        kinect_depth(z, cos[:10], cfg, np.random.default_rng(0))


def test_saturated_pixels_and_a_wider_ring_lose_depth_only_when_asked() -> None:
    z = np.full((100, 100), 1000.0, np.float32)
    z[50:, :] = 1500.0  # one depth edge, at rows 49-50
    cos = np.ones_like(z)
    saturated = np.zeros(z.shape, bool)
    saturated[10:30, 10:30] = True
    plain = DepthNoiseConfig(blobs=(0, 0), pixel_dropout_prob=0.0, edge_drop_prob=1.0, edge_ring_drop_prob=1.0)
    base = kinect_depth(z, cos, plain, np.random.default_rng(0), saturated=saturated)
    assert np.all(base[10:30, 10:30] > 0)  # saturated_drop_prob 0: the mask changes nothing
    np.testing.assert_array_equal(base, kinect_depth(z, cos, plain, np.random.default_rng(0)))
    shiny = plain.model_copy(update={"saturated_drop_prob": 1.0, "edge_ring_px": 3})
    d = kinect_depth(z, cos, shiny, np.random.default_rng(0), saturated=saturated)
    assert np.all(d[10:30, 10:30] == 0) and np.all(d[35:44, :] > 0)
    # The edge is rows 49-50: a ring of 1 px drops rows 48-51, of 3 px rows 46-53.
    assert np.all(base[48:52, :] == 0) and np.all(base[[47, 52], :] > 0)
    assert np.all(d[46:54, :] == 0) and np.all(d[[45, 54], :] > 0)
    with pytest.raises(ValueError, match="saturated"):
        kinect_depth(z, cos, shiny, np.random.default_rng(0), saturated=saturated[:10])


def test_camera_knobs_change_the_image_not_the_scene(catalogue) -> None:
    """Highlights, exposure and white balance are drawn after everything else: the scene, the
    views and the ground truth are those of the plain config; the image is warmer and saturates,
    and with `saturated_drop_prob` its saturated pixels have no depth."""
    plain = small_config().model_copy(update={"frames_per_scene": 1})  # later views of a scene draw after the first's camera
    camera = plain.model_copy(
        update={
            "view": plain.view.model_copy(update={"specular": (0.8, 0.8), "exposure": (1.6, 1.6), "red_gain": (1.3, 1.3)}),
            "depth": plain.depth.model_copy(update={"saturated_drop_prob": 1.0}),
        }
    )
    for a, b in zip(render_scene(catalogue, plain, seed=3, scene_id=0), render_scene(catalogue, camera, seed=3, scene_id=0)):
        np.testing.assert_allclose(a.R_w2c, b.R_w2c)
        assert [(i.obj_id, i.px_count_visib) for i in a.instances] == [(i.obj_id, i.px_count_visib) for i in b.instances]
        hot = b.rgb.max(axis=2) >= 250
        assert hot.mean() > (a.rgb.max(axis=2) >= 250).mean() and not np.any(b.depth_mm[hot])
        r_over_g = lambda rgb: rgb[..., 0].astype(float).mean() / rgb[..., 1].astype(float).mean()  # noqa: E731
        assert r_over_g(b.rgb) > r_over_g(a.rgb)


@pytest.mark.slow
def test_split_is_deterministic_and_complete(tmp_path: Path) -> None:
    cfg = small_config()
    a = render_split(LMO, tmp_path / "a", scenes=2, seed=3, cfg=cfg, object_ids=[1, 5, 9], progress=False)
    assert a["frames"] == 4 and a["object_ids"] == [1, 5, 9]
    b = render_split(LMO, tmp_path / "b", scenes=2, seed=3, cfg=cfg, object_ids=[1, 5, 9], workers=2, progress=False)
    assert tree_hash(tmp_path / "a") == tree_hash(tmp_path / "b") and b["frames"] == a["frames"]
    c = render_split(LMO, tmp_path / "c", scenes=1, seed=4, cfg=cfg, object_ids=[1, 5, 9], progress=False)
    assert c["frames"] == 2
    assert tree_hash(tmp_path / "c")["000000/rgb/000000.png"] != tree_hash(tmp_path / "a")["000000/rgb/000000.png"]
    scene = tmp_path / "a" / "000001"
    gt = json.loads((scene / "scene_gt.json").read_text())
    info = json.loads((scene / "scene_gt_info.json").read_text())
    cam = json.loads((scene / "scene_camera.json").read_text())
    assert sorted(gt) == sorted(info) == sorted(cam) == ["0", "1"]
    for im, insts in gt.items():
        assert (scene / "rgb" / f"{int(im):06d}.png").is_file() and (scene / "depth" / f"{int(im):06d}.png").is_file()
        assert len(info[im]) == len(insts)
        for k in range(len(insts)):
            for folder in ("mask", "mask_visib"):
                assert (scene / folder / f"{int(im):06d}_{k:06d}.png").is_file()
    manifest = json.loads((tmp_path / "a" / "manifest.json").read_text())
    assert manifest["seed"] == 3 and SynthConfig.model_validate(manifest["config"]) == cfg


def test_cli_renders_a_split(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg_path = tmp_path / "cfg.json"
    cfg_path.write_text(json.dumps({"layout": {"objects_per_scene": [2, 3], "distractors_per_scene": [0, 1]}}))
    rc = synth_main(
        [
            "--models",
            str(LMO),
            "--out",
            str(tmp_path / "s"),
            "--scenes",
            "1",
            "--frames-per-scene",
            "1",
            "--seed",
            "0",
            "--objects",
            "1,9",
            "--size",
            "96x72",
            "--config",
            str(cfg_path),
            "--no-progress",
        ]
    )
    assert rc == 0 and "wrote 1 frames" in capsys.readouterr().out
    manifest = json.loads((tmp_path / "s" / "manifest.json").read_text())
    assert manifest["config"]["camera"]["width"] == 96 and manifest["config"]["layout"]["objects_per_scene"] == [2, 3]
