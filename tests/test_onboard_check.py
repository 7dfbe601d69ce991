"""`python -m training.onboard`'s checks before any work: each bad models folder is refused with
an error that names the file and what to do, and nothing is written (no store, no work folder).
The meshes are the vendored LM-O and HOPE models, copied or rewritten into broken variants."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from fcgf6d.ply import read_ply
from paths import HOPE_MODELS, LMO_MODELS
from training.onboard import main
from training.onboard_check import ModelsError, check_models, write_models

pytestmark = pytest.mark.unit


def write_ascii_ply(path: Path, vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray | None) -> None:
    """An ASCII PLY of a mesh, with vertex colours (0-1 floats written as uchar) when given."""
    head = ["ply", "format ascii 1.0", f"element vertex {len(vertices)}", *(f"property float {a}" for a in "xyz")]
    head += [f"property uchar {c}" for c in ("red", "green", "blue")] if colors is not None else []
    head += [f"element face {len(faces)}", "property list uchar int vertex_indices", "end_header"]
    cols = np.rint(np.asarray(colors) * 255).astype(int) if colors is not None else None
    rows = [" ".join(f"{x:.4f}" for x in v) + ("" if cols is None else " " + " ".join(map(str, cols[k]))) for k, v in enumerate(vertices)]
    rows += [f"3 {a} {b} {c}" for a, b, c in faces]
    path.write_text("\n".join(head + rows) + "\n")


@pytest.fixture(scope="module")
def ape():
    return read_ply(LMO_MODELS / "obj_000001.ply")


def folder(tmp_path: Path, *meshes: tuple[str, np.ndarray, np.ndarray, np.ndarray | None]) -> Path:
    out = tmp_path / "models"
    out.mkdir()
    for name, vertices, faces, colors in meshes:
        write_ascii_ply(out / name, vertices, faces, colors)
    return out


def refused(models: Path, tmp_path: Path, *extra: str) -> str:
    """Run the CLI on `models`; it must exit 2 having written neither the store nor the work folder."""
    store, work = tmp_path / "store", tmp_path / "work"
    assert main(["--models", str(models), "--name", "mine", "--store", str(store), "--work", str(work), *extra]) == 2
    assert not store.exists() and not work.exists()
    with pytest.raises(ModelsError) as info:
        names = json.loads(Path(extra[1]).read_text()) if extra[:1] == ("--names",) else None
        check_models(models, {int(k): v for k, v in names.items()} if names else None)
    return str(info.value)


def test_a_mesh_in_metres_is_refused_naming_the_file(ape, tmp_path: Path) -> None:
    models = folder(tmp_path, ("obj_000001.ply", ape.vertices / 1000.0, ape.faces, ape.colors))
    message = refused(models, tmp_path)
    assert "obj_000001.ply" in message and "millimetres" in message and "0.102" in message


def test_a_mesh_over_two_metres_is_refused(ape, tmp_path: Path) -> None:
    models = folder(tmp_path, ("obj_000001.ply", ape.vertices * 30.0, ape.faces, ape.colors))
    assert "millimetres" in refused(models, tmp_path)


def test_a_diameter_in_models_info_in_metres_is_refused(ape, tmp_path: Path) -> None:
    models = folder(tmp_path, ("obj_000001.ply", ape.vertices, ape.faces, ape.colors))
    (models / "models_info.json").write_text(json.dumps({"1": {"diameter": 0.102}}))
    message = refused(models, tmp_path)
    assert "models_info.json diameter is 0.102" in message


def test_a_mesh_without_colour_is_refused(ape, tmp_path: Path) -> None:
    models = folder(tmp_path, ("obj_000001.ply", ape.vertices, ape.faces, None))
    message = refused(models, tmp_path)
    assert "obj_000001.ply" in message and "no colour" in message


def test_a_texture_named_in_the_header_must_be_there(tmp_path: Path) -> None:
    models = tmp_path / "models"
    models.mkdir()
    shutil.copy(HOPE_MODELS / "obj_000016.ply", models / "obj_000016.ply")  # its PNG left behind
    message = refused(models, tmp_path)
    assert "obj_000016.png" in message and "copy it there" in message


def test_an_empty_mesh_is_refused(ape, tmp_path: Path) -> None:
    models = folder(tmp_path, ("obj_000001.ply", ape.vertices, ape.faces[:0], ape.colors))
    assert "empty mesh" in refused(models, tmp_path)


def test_a_broken_mesh_is_refused(tmp_path: Path) -> None:
    models = tmp_path / "models"
    models.mkdir()
    raw = (LMO_MODELS / "obj_000001.ply").read_bytes()
    (models / "obj_000001.ply").write_bytes(raw[: len(raw) // 2])  # cut in the middle of the body
    message = refused(models, tmp_path)
    assert "obj_000001.ply" in message and "broken mesh" in message


@pytest.mark.parametrize(
    ("names", "expected", "what_to_do"),
    [
        (["obj_000001.ply", "obj_1.ply"], "duplicate object id 1", "give each mesh its own id"),
        (["obj_000001.ply", "mustard.ply"], "mustard.ply: not a BOP model name", "rename it obj_<id>.ply"),
    ],
)
def test_duplicate_and_non_numeric_ids_are_refused(ape, tmp_path: Path, names: list[str], expected: str, what_to_do: str) -> None:
    models = folder(tmp_path, *((name, ape.vertices, ape.faces, ape.colors) for name in names))
    message = refused(models, tmp_path)
    assert expected in message and what_to_do in message


@pytest.mark.parametrize(
    ("given", "expected"),
    [
        ({"1": "ape", "7": "seven"}, "objects [7]"),
        ({"1": "twin", "5": "twin"}, "both named 'twin'"),
        ({"1": "42"}, "is a number"),
        ({"one": "ape"}, "not an object id"),
    ],
)
def test_bad_names_are_refused(ape, tmp_path: Path, given: dict[str, str], expected: str) -> None:
    models = folder(
        tmp_path, ("obj_000001.ply", ape.vertices, ape.faces, ape.colors), ("obj_000005.ply", ape.vertices, ape.faces, ape.colors)
    )
    names = tmp_path / "names.json"
    names.write_text(json.dumps(given))
    store, work = tmp_path / "store", tmp_path / "work"
    argv = ["--models", str(models), "--name", "mine", "--names", str(names), "--store", str(store), "--work", str(work)]
    assert main(argv) == 2
    assert not store.exists() and not work.exists()
    if expected != "not an object id":
        with pytest.raises(ModelsError, match=re.escape(expected)):
            check_models(models, {int(k): v for k, v in given.items()})


def test_what_models_info_leaves_out_is_computed_and_said(tmp_path: Path) -> None:
    # LM-O's eggbox (10, symmetric under a half turn) and ape (1, not), without models_info.json.
    models = tmp_path / "models"
    models.mkdir()
    for obj_id in (1, 10):
        shutil.copy(LMO_MODELS / f"obj_{obj_id:06d}.ply", models)
    checked = check_models(models)
    given = {int(k): v for k, v in json.loads((LMO_MODELS / "models_info.json").read_text()).items()}
    for obj in checked.objects:
        assert obj.info["diameter"] == pytest.approx(given[obj.id]["diameter"], rel=0.01)
        assert obj.info["size_z"] == pytest.approx(given[obj.id]["size_z"], abs=0.5)
        assert set(obj.computed) == {"diameter", "extents", "symmetries"} and obj.name == f"obj_{obj.id:06d}"
    by_id = {o.id: o for o in checked.objects}
    assert by_id[1].info["symmetries_discrete"] == [] and by_id[1].info["symmetries_continuous"] == []
    (turn,) = by_id[10].info["symmetries_discrete"]
    # The eggbox's official symmetry (models_eval): a half turn about z.
    official = json.loads((LMO_MODELS.parent / "models_eval" / "models_info.json").read_text())["10"]["symmetries_discrete"][0]
    np.testing.assert_allclose(np.reshape(turn, (4, 4))[:3, :3], np.reshape(official, (4, 4))[:3, :3], atol=0.05)
    assert any("no models_info.json" in note for note in checked.notes)
    # The completed folder holds every field, and the names, that the catalogue reads.
    from fcgf6d.objects import load_catalogue

    out = write_models(checked, tmp_path / "work" / "models")
    catalogue = load_catalogue(out)
    assert [o.name for o in catalogue] == ["obj_000001", "obj_000010"] and catalogue[1].symmetric


def test_names_come_from_the_file_then_models_info(tmp_path: Path) -> None:
    models = tmp_path / "models"
    models.mkdir()
    for obj_id in (1, 5):
        shutil.copy(LMO_MODELS / f"obj_{obj_id:06d}.ply", models)
    info = {k: v for k, v in json.loads((LMO_MODELS / "models_info.json").read_text()).items() if k in ("1", "5")}
    info["5"]["name"] = "tin"
    (models / "models_info.json").write_text(json.dumps(info))
    assert [o.name for o in check_models(models).objects] == ["obj_000001", "tin"]
    assert [o.name for o in check_models(models, {1: "monkey"}).objects] == ["monkey", "tin"]
    # models_info.json gave diameters and extents; only the symmetries were computed.
    assert {o.computed for o in check_models(models).objects} == {("symmetries",)}
