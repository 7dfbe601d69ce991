"""Object catalogue and its PLY reader (fcgf6d.ply): parsing, BOP metadata, surface sampling, symmetries."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import cv2
import numpy as np
import pytest

from fcgf6d.objects import LMO_NAMES, load_catalogue, sample_surface, symmetry_transforms, texture_lookup
from fcgf6d.ply import read_ply
from paths import HOPE_MODELS, LMO_MODELS

pytestmark = pytest.mark.unit

LMO = LMO_MODELS
HOPE = HOPE_MODELS

# A square (two triangles, one of them given as part of a quad) with vertex colours and UVs.
VERTS = np.array([[0, 0, 0], [10, 0, 0], [10, 10, 0], [0, 10, 0], [0, 0, 30]], np.float32)
COLORS = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255], [255, 255, 255], [0, 0, 0]], np.uint8)
UVS = np.array([[0, 0], [1, 0], [1, 1], [0, 1], [0.5, 0.5]], np.float32)


def _header(fmt: str, faces: list[list[int]], texture: str | None = None) -> str:
    lines = ["ply", f"format {fmt} 1.0"] + ([f"comment TextureFile {texture}"] if texture else [])
    lines += [f"element vertex {len(VERTS)}"] + [f"property float {p}" for p in "xyz"]
    lines += [f"property uchar {c}" for c in ("red", "green", "blue")]
    lines += ["property float texture_u", "property float texture_v"]
    lines += [f"element face {len(faces)}", "property list uchar int vertex_indices", "end_header"]
    return "\n".join(lines) + "\n"


def write_ply(path: Path, fmt: str, faces: list[list[int]], texture: str | None = None) -> None:
    head = _header(fmt, faces, texture)
    if fmt == "ascii":
        rows = [
            " ".join(f"{x:g}" for x in v) + " " + " ".join(str(int(c)) for c in col) + f" {uv[0]:g} {uv[1]:g}"
            for v, col, uv in zip(VERTS, COLORS, UVS)
        ]
        rows += [" ".join(map(str, [len(f), *f])) for f in faces]
        path.write_text(head + "\n".join(rows) + "\n")
    else:
        body = b"".join(struct.pack("<3f3B2f", *v, *col, *uv) for v, col, uv in zip(VERTS, COLORS, UVS))
        body += b"".join(struct.pack(f"<B{len(f)}i", len(f), *f) for f in faces)
        path.write_bytes(head.encode() + body)


@pytest.mark.parametrize("fmt", ["ascii", "binary_little_endian"])
@pytest.mark.parametrize("faces", [[[0, 1, 2], [0, 2, 3]], [[0, 1, 2, 3]], [[0, 1, 2], [0, 1, 2, 3], [0, 1, 4]]])
def test_read_ply_ascii_and_binary_with_polygons(tmp_path: Path, fmt: str, faces: list[list[int]]) -> None:
    write_ply(tmp_path / "m.ply", fmt, faces, texture="m.png")
    ply = read_ply(tmp_path / "m.ply")
    np.testing.assert_allclose(ply.vertices, VERTS)
    np.testing.assert_allclose(ply.colors, COLORS / 255.0, atol=1e-6)
    np.testing.assert_allclose(ply.uv, UVS)
    assert ply.texture_file == "m.png" and ply.normals is None
    n_tris = sum(len(f) - 2 for f in faces)
    assert ply.faces.shape == (n_tris, 3) and ply.faces.dtype == np.int32
    if faces == [[0, 1, 2, 3]]:
        np.testing.assert_array_equal(ply.faces, [[0, 1, 2], [0, 2, 3]])


def test_read_ply_errors_name_the_file(tmp_path: Path) -> None:
    bad = tmp_path / "bad.ply"
    bad.write_text("not a ply")
    with pytest.raises(ValueError, match="bad.ply"):
        read_ply(bad)
    write_ply(tmp_path / "cut.ply", "binary_little_endian", [[0, 1, 2]])
    raw = (tmp_path / "cut.ply").read_bytes()
    (tmp_path / "cut.ply").write_bytes(raw[:-20])
    with pytest.raises(ValueError, match="cut.ply"):
        read_ply(tmp_path / "cut.ply")


def _mini_models(tmp_path: Path, texture: bool) -> Path:
    models = tmp_path / "models"
    models.mkdir()
    write_ply(models / "obj_000003.ply", "ascii", [[0, 1, 2], [0, 2, 3]], texture="obj_000003.png" if texture else None)
    if texture:  # top half red, bottom half blue: v = 1 is the top row in OpenGL / BOP UVs
        tex = np.zeros((8, 8, 3), np.uint8)
        tex[:4] = [255, 0, 0]
        tex[4:] = [0, 0, 255]
        cv2.imwrite(str(models / "obj_000003.png"), cv2.cvtColor(tex, cv2.COLOR_RGB2BGR))
    (models / "models_info.json").write_text(json.dumps({"3": {"diameter": 14.14}}))
    return models


def test_sampling_is_area_weighted_seeded_and_on_the_surface(tmp_path: Path) -> None:
    (obj,) = load_catalogue(_mini_models(tmp_path, texture=False))
    assert obj.name == "obj_000003" and not obj.symmetric and obj.texture is None
    np.testing.assert_allclose(obj.extents_mm, [10, 10, 30])  # from the vertices: no sizes in models_info
    p1, c1, n1 = sample_surface(obj, 4000, np.random.default_rng(5))
    p2, c2, n2 = sample_surface(obj, 4000, np.random.default_rng(5))
    np.testing.assert_array_equal(p1, p2)
    np.testing.assert_array_equal(c1, c2)
    assert p1.dtype == c1.dtype == n1.dtype == np.float32 and p1.shape == c1.shape == n1.shape == (4000, 3)
    np.testing.assert_allclose(p1[:, 2], 0.0)  # both faces lie in z = 0
    assert p1[:, :2].min() >= 0 and p1[:, :2].max() <= 10
    # Equal-area triangles either side of the diagonal y = x get half the points each.
    assert np.mean(p1[:, 0] > p1[:, 1]) == pytest.approx(0.5, abs=0.03)
    np.testing.assert_allclose(np.linalg.norm(n1, axis=1), 1.0, atol=1e-5)
    np.testing.assert_allclose(np.abs(n1[:, 2]), 1.0, atol=1e-5)  # normals of the flat square
    # Colour is interpolated: near vertex 0 (red) points are red-dominated.
    near0 = np.linalg.norm(p1[:, :2], axis=1) < 2
    assert c1[near0, 0].mean() > 0.7 and c1[near0, 1:].mean() < 0.3


def test_texture_lookup_flips_v(tmp_path: Path) -> None:
    (obj,) = load_catalogue(_mini_models(tmp_path, texture=True))
    assert obj.texture is not None and obj.vertex_colors is None
    red_blue = texture_lookup(obj.texture, np.array([[0.5, 0.95], [0.5, 0.05]], np.float32))
    np.testing.assert_allclose(red_blue, [[1, 0, 0], [0, 0, 1]], atol=1e-6)
    pts, cols, _ = sample_surface(obj, 2000, np.random.default_rng(0))
    top = pts[:, 1] > 7  # v = y / 10 on this square
    assert cols[top, 0].mean() > 0.95 and cols[pts[:, 1] < 3, 2].mean() > 0.95


def test_lmo_catalogue_metadata_and_symmetries() -> None:
    cat = load_catalogue(LMO, LMO_NAMES)
    assert [o.id for o in cat] == [1, 5, 6, 8, 9, 10, 11, 12]
    assert [o.name for o in cat] == [LMO_NAMES[o.id] for o in cat]
    info = json.loads((LMO / "models_info.json").read_text())
    for o in cat:
        assert o.diameter_mm == pytest.approx(info[str(o.id)]["diameter"])
        assert o.vertex_colors is not None and o.vertex_colors.shape == o.vertices.shape
        np.testing.assert_allclose(np.ptp(o.vertices, axis=0), o.extents_mm, atol=0.01)
        assert o.faces.max() < len(o.vertices)
        with pytest.raises(ValueError):
            o.vertices[0, 0] = 1.0  # arrays are read-only
    assert {o.name for o in cat if o.symmetric} == {"eggbox", "glue"}
    eggbox = next(o for o in cat if o.name == "eggbox")
    T = symmetry_transforms(eggbox)
    assert T.shape == (2, 4, 4)
    np.testing.assert_allclose(T[0], np.eye(4))
    # The listed symmetry maps the model onto itself (mean nearest-vertex distance ~ mesh spacing).
    from scipy.spatial import cKDTree

    v = eggbox.vertices.astype(np.float64)
    moved = v @ T[1, :3, :3].T + T[1, :3, 3]
    assert cKDTree(v).query(moved)[0].mean() < 2.0
    assert symmetry_transforms(cat[0]).shape == (1, 4, 4)


def test_catalogue_subset_and_missing_ids() -> None:
    assert [o.id for o in load_catalogue(LMO, object_ids=[9, 1])] == [1, 9]
    with pytest.raises(FileNotFoundError, match="7"):
        load_catalogue(LMO, object_ids=[7])
    with pytest.raises(FileNotFoundError, match="models_info"):
        load_catalogue(LMO.parent)


def test_hope_textured_colours_look_right() -> None:
    (mustard,) = load_catalogue(HOPE, object_ids=[16])
    assert mustard.texture is not None and mustard.uv is not None and mustard.texture.dtype == np.uint8
    _, cols, _ = sample_surface(mustard, 5000, np.random.default_rng(0))
    r, g, b = np.median(cols, axis=0)
    assert r > 0.5 and g > 0.4 and b < 0.25  # a yellow bottle


def test_continuous_symmetry_is_discretised(tmp_path: Path) -> None:
    models = _mini_models(tmp_path, texture=False)
    (models / "models_info.json").write_text(
        json.dumps({"3": {"diameter": 14.14, "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [5, 5, 0]}]}})
    )
    (obj,) = load_catalogue(models)
    assert obj.symmetric
    T = symmetry_transforms(obj, continuous_steps=4)
    assert T.shape == (4, 4, 4)
    np.testing.assert_allclose(T[0], np.eye(4), atol=1e-12)
    # A quarter turn about the vertical axis through (5, 5): the square's corner (0, 0) goes to (10, 0).
    np.testing.assert_allclose(T[1, :3, :3] @ [0, 0, 0] + T[1, :3, 3], [10, 0, 0], atol=1e-9)
