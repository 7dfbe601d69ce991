"""`python -m training.onboard` end to end at a tiny budget: the vendored meshes in, a calibrated
version in a fresh store out, fine-tuned from the bundled `lmo@production` (the real store), and
served with the given names. About a minute each on the 2-core development CPU."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import httpx
import pytest

from model_store import ModelStore
from paths import HOPE_MODELS, LMO_MODELS, REAL_YCBV
from training.onboard import main
from training.onboard_stages import BUDGETS, STAGES

pytestmark = [pytest.mark.onboard, pytest.mark.slow]

# Tiny: a few frames each and 3 training steps. Enough calibration frames (6) that the barely
# tuned networks give some right poses (the fit needs both outcomes).
TINY = BUDGETS["quick"].model_copy(
    update=dict(
        train_scenes=1,
        train_frames_per_scene=3,
        calib_scenes=2,
        calib_frames_per_scene=3,
        heldout_scenes=2,
        heldout_frames_per_scene=2,
        steps=3,
        minutes=None,
        report_frames=1,
        eval_frames=4,
        render_workers=1,
    )
)


def onboard(models: Path, names: dict[str, str], tmp_path: Path, *extra: str, negatives: Path = REAL_YCBV) -> tuple[int, Path, Path]:
    names_file = tmp_path / "names.json"
    names_file.write_text(json.dumps(names))
    store, work = tmp_path / "store", tmp_path / "work"
    argv = ["--models", str(models), "--names", str(names_file), "--name", "mine", "--store", str(store), "--work", str(work)]
    argv += ["--device", "cpu", "--threads", "2", "--promote", "production", "--real-negatives", str(negatives), *extra]
    return main(argv, budget=TINY), store, work


def check_published(store: Path, work: Path, names: dict[str, str]) -> dict:
    manifest = ModelStore(store).read_manifest("mine@production")
    assert manifest["version"] == 1
    objects = ModelStore(store).read_json("mine@1", "objects.json")
    assert {str(o["id"]): o["name"] for o in objects} == names
    confidence = manifest["confidence"]
    fit = confidence["calibration"]["fit"]
    assert 0 < fit["right"] < fit["samples"] and confidence["threshold"] == 0.5
    assert set(confidence["calibration"]["real_negatives"]) >= {"decoy_boxes", "random_boxes", "no_boxes"}
    assert set(manifest["metrics"]["by_prior"]) == {"gt", "none"} and manifest["metrics"]["prior"] == "gt"
    assert "training.onboard" in manifest["command"] and manifest["training"]["steps"] == TINY.steps
    records = json.loads((work / "stages.json").read_text())["stages"]
    assert list(records) == list(STAGES) and all(r["status"] == "done" and r["seconds"] >= 0 for r in records.values())
    # Half the held-out scenes turn every object uniformly at random.
    parts = json.loads((work / "splits" / "heldout" / "parts.json").read_text())
    assert [p["config"]["layout"]["free_rotation_prob"] for p in parts] == [1.0, 0.25]
    assert (work / "model_card.md").read_text().count("mine@1") >= 1
    return manifest


def test_one_object_end_to_end_a_failed_stage_resumes_there(tmp_path: Path, capfd) -> None:
    # The HOPE mustard bottle alone: no other object to confuse it with, so the confused boxes
    # are the distractors' boxes.
    models = tmp_path / "models"
    models.mkdir()
    for name in ("obj_000016.ply", "obj_000016.png"):
        shutil.copy(HOPE_MODELS / name, models / name)  # no models_info.json: everything is computed
    names = {"16": "mustard"}
    # Real negatives with an image missing: the calibrate stage fails on it (after render,
    # samples, train and candidate), and says which stage to resume at.
    negatives = tmp_path / "real" / "test"
    shutil.copytree(REAL_YCBV.parent, negatives.parent)
    missing = next((negatives / "000049" / "rgb").iterdir())
    kept = missing.read_bytes()
    missing.unlink()
    rc, store, work = onboard(models, names, tmp_path, negatives=negatives)
    assert rc == 1
    err = capfd.readouterr().err
    assert "stage calibrate FAILED" in err and "--resume to start at calibrate" in err
    assert re.search(r"calibrate calib: .*\[\d\d:\d\d<\d\d:\d\d", err)  # a progress bar: elapsed < remaining
    records = json.loads((work / "stages.json").read_text())["stages"]
    assert [k for k, r in records.items() if r["status"] == "done"] == ["render", "samples", "train", "candidate"]
    assert records["calibrate"]["status"] == "failed" and "readable rgb" in records["calibrate"]["error"]
    assert not store.exists()  # nothing published
    # Without --resume the work folder is refused; with it, the run starts at calibrate.
    missing.write_bytes(kept)
    assert onboard(models, names, tmp_path, negatives=negatives)[0] == 2
    assert "add --resume" in capfd.readouterr().err
    assert onboard(models, names, tmp_path, "--resume", negatives=negatives)[0] == 0
    err = capfd.readouterr().err
    # The calibration samples collected before the failure are reused (<work>/calib_cache).
    assert "train: done earlier" in err and "stage 5/7 calibrate: done in" in err and "calibrate calib" not in err
    manifest = check_published(store, work, names)
    assert manifest["confidence"]["calibration"]["fit"]["per_kind"]["confused_box"]["samples"] > 0
    # Done: resuming again publishes nothing more; other inputs in this work folder are refused.
    assert onboard(models, names, tmp_path, "--resume", negatives=negatives)[0] == 0
    assert "publish: done earlier" in capfd.readouterr().err
    assert onboard(models, {"16": "yellow"}, tmp_path, "--resume", negatives=negatives)[0] == 2
    assert ModelStore(store).list_versions("mine") == [1]


def test_two_objects_end_to_end_are_served_with_their_given_names(tmp_path: Path, live_server) -> None:
    models = tmp_path / "models"
    models.mkdir()
    for obj_id in (1, 5):
        shutil.copy(LMO_MODELS / f"obj_{obj_id:06d}.ply", models)
    info = json.loads((LMO_MODELS / "models_info.json").read_text())
    (models / "models_info.json").write_text(json.dumps({k: info[k] for k in ("1", "5")}))
    names = {"1": "monkey", "5": "tin"}
    # One real negative frame of the two (the other test reads both).
    negatives = tmp_path / "real" / "test"
    shutil.copytree(REAL_YCBV.parent, negatives.parent)
    shutil.rmtree(negatives / "000049")
    rc, store, work = onboard(models, names, tmp_path, negatives=negatives)
    assert rc == 0
    check_published(store, work, names)
    with live_server(model_store=store, model="mine@production", reload_poll_s=0) as server:
        listed = httpx.get(f"{server.url}/v1/objects", timeout=10).json()["objects"]
        assert [(o["id"], o["name"]) for o in listed] == [(1, "monkey"), (5, "tin")]
        assert httpx.get(f"{server.url}/readyz", timeout=10).json()["calibrated"] is True
        points = httpx.get(f"{server.url}/v1/objects/tin/points", timeout=10)
        assert points.status_code == 200 and points.json()["id"] == 5
