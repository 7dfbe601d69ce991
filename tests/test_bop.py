"""BOP split reader: round trip of a rendered split, filters, layouts and format errors."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from fcgf6d.objects import load_catalogue
from training.bop import BopFormatError, BopSplit, main as bop_main
from training.synth.config import CameraConfig, LayoutConfig, SynthConfig
from training.synth.writer import render_scene, render_split
from paths import LMO_MODELS

pytestmark = pytest.mark.unit

LMO = LMO_MODELS
OBJECTS = [1, 6, 9, 10]
SEED = 11


@pytest.fixture(scope="module")
def cfg() -> SynthConfig:
    return SynthConfig(
        camera=CameraConfig().scaled(160, 120), frames_per_scene=2, layout=LayoutConfig(objects_per_scene=(3, 4), second_instance_prob=0.5)
    )


@pytest.fixture(scope="module")
def split(tmp_path_factory: pytest.TempPathFactory, cfg: SynthConfig) -> Path:
    out = tmp_path_factory.mktemp("bop") / "synth"
    render_split(LMO, out, scenes=2, seed=SEED, cfg=cfg, object_ids=OBJECTS, progress=False)
    return out


def copy_split(split: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "copy"
    shutil.copytree(split, dst)
    return dst


def test_reader_reads_back_the_rendered_split_exactly(split: Path, cfg: SynthConfig) -> None:
    catalogue = load_catalogue(LMO, object_ids=OBJECTS)
    reader = BopSplit(split)
    assert len(reader) == 4 and reader.keys == [(0, 0), (0, 1), (1, 0), (1, 1)]
    for scene_id in (0, 1):
        for im_id, frame in enumerate(render_scene(catalogue, cfg, SEED, scene_id)):
            sample = reader.load(scene_id, im_id)
            np.testing.assert_array_equal(sample.K, frame.K)
            np.testing.assert_array_equal(sample.rgb, frame.rgb)
            assert sample.depth_mm.dtype == np.float32
            np.testing.assert_array_equal(sample.depth_mm, frame.depth_mm.astype(np.float32))
            assert len(sample.instances) == len(frame.instances)
            for got, want in zip(sample.instances, frame.instances):
                assert got.obj_id == want.obj_id
                np.testing.assert_array_equal(got.R, want.R_m2c)
                np.testing.assert_array_equal(got.t, want.t_m2c)
                np.testing.assert_array_equal(got.mask_visib, want.mask_visib)
                assert got.visib_fract == want.visib_fract and got.bbox_visib == want.bbox_visib


def test_filters_by_object_and_visibility(split: Path) -> None:
    every = BopSplit(split, load_masks=False)
    only = BopSplit(split, obj_ids=[9], load_masks=False)
    assert only.object_ids() in ([9], [])
    assert all(i.obj_id == 9 for s in only for i in s.instances)
    assert all(i.mask_visib is None for s in only for i in s.instances)
    visible = BopSplit(split, min_visib_fract=0.5)
    n_all = sum(len(s.instances) for s in every)
    n_vis = sum(len(s.instances) for s in visible)
    assert n_vis <= n_all and all(i.visib_fract >= 0.5 for s in visible for i in s.instances)
    # Masks are looked up by the instance's index in scene_gt.json, not its filtered position.
    for s in visible:
        for inst in s.instances:
            assert inst.mask_visib.sum() > 0
    empty = BopSplit(split, obj_ids=[999], keep_empty=True)
    assert len(empty) == 4 and all(not s.instances for s in empty)
    assert len(BopSplit(split, obj_ids=[999])) == 0
    assert BopSplit(split, scene_ids=[1]).keys == [(1, 0), (1, 1)]
    with pytest.raises(KeyError):
        every.load(5, 0)
    with pytest.raises(IndexError):
        every[10]


def test_gray_jpg_layout_without_gt_info_and_depth_scale(split: Path, tmp_path: Path) -> None:
    root = copy_split(split, tmp_path)
    scene = root / "000000"
    (scene / "gray").mkdir()
    for png in sorted((scene / "rgb").glob("*.png")):
        gray = cv2.cvtColor(cv2.imread(str(png)), cv2.COLOR_BGR2GRAY)
        cv2.imwrite(str(scene / "gray" / (png.stem + ".jpg")), gray)
    shutil.rmtree(scene / "rgb")
    (scene / "scene_gt_info.json").unlink()
    cams = json.loads((scene / "scene_camera.json").read_text())
    for c in cams.values():
        c["depth_scale"] = 0.1
    (scene / "scene_camera.json").write_text(json.dumps(cams))
    reader = BopSplit(root, scene_ids=[0])
    sample = reader[0]
    assert sample.rgb.shape == (120, 160, 3) and np.all(sample.rgb[..., 0] == sample.rgb[..., 2])
    original = BopSplit(split, scene_ids=[0])[0]
    np.testing.assert_allclose(sample.depth_mm, original.depth_mm * np.float32(0.1), rtol=1e-6)
    assert all(np.isnan(i.visib_fract) for i in sample.instances)
    with pytest.raises(BopFormatError, match="scene_gt_info.json"):
        BopSplit(root, scene_ids=[0], min_visib_fract=0.1)


def test_format_errors_name_the_file(split: Path, tmp_path: Path) -> None:
    root = copy_split(split, tmp_path)
    scene = root / "000001"
    (scene / "depth" / "000001.png").unlink()
    reader = BopSplit(root)
    with pytest.raises(BopFormatError, match=r"000001[/\\]depth[/\\]000001.png"):
        reader.load(1, 1)
    (scene / "scene_gt.json").write_text("{ not json")
    with pytest.raises(BopFormatError, match="scene_gt.json"):
        BopSplit(root)
    (scene / "scene_gt.json").write_text(json.dumps({"0": [{"obj_id": 1, "cam_R_m2c": [1, 0, 0], "cam_t_m2c": [0, 0, 1]}]}))
    with pytest.raises(BopFormatError, match="scene_gt_info.json: image 0 does not list"):
        BopSplit(root, scene_ids=[1])
    (scene / "scene_gt_info.json").unlink()
    with pytest.raises(BopFormatError, match="cam_R_m2c"):
        BopSplit(root, scene_ids=[1])
    (scene / "scene_camera.json").unlink()
    with pytest.raises(BopFormatError, match="scene_camera.json"):
        BopSplit(root, scene_ids=[1])
    with pytest.raises(BopFormatError, match="not found"):
        BopSplit(tmp_path / "nowhere")
    with pytest.raises(BopFormatError, match="no scene folders"):
        BopSplit(scene / "rgb")


def test_summary_cli(split: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert bop_main(["--split", str(split), "--read", "1"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["frames"] == 4 and out["scenes"] == 2 and out["loaded"][0]["size"] == [120, 160]
    assert sum(out["instances_per_object"].values()) == out["instances"]
