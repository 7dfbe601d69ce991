"""Object catalogue: BOP object models (PLY meshes in mm), their metadata and coloured surface samples.

A BOP ``models/`` folder holds ``obj_<id:06d>.ply`` meshes (vertex colours, or per-vertex
``texture_u``/``texture_v`` with a PNG named in the header as ``comment TextureFile x.png``) and
``models_info.json`` (diameter, bounding box). Symmetries come from the sibling
``models_eval/models_info.json`` when it exists (the BOP evaluation convention), else from
``models/models_info.json``.
"""

from __future__ import annotations

import json
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from fcgf6d.ply import read_ply

__all__ = [
    "LMO_NAMES",
    "ObjectModel",
    "load_catalogue",
    "load_object",
    "sample_surface",
    "surface_colors",
    "symmetry_transforms",
    "texture_lookup",
]

LMO_NAMES: dict[int, str] = {
    1: "ape",
    5: "can",
    6: "cat",
    8: "driller",
    9: "duck",
    10: "eggbox",
    11: "glue",
    12: "holepuncher",
}

_MODEL_FILE = re.compile(r"^obj_(\d+)\.ply$")


@dataclass(frozen=True, eq=False)
class ObjectModel:
    """One object of the catalogue (arrays are read-only).

    symmetries_discrete: (K, 4, 4) float64 model->model transforms, translation in mm.
    symmetries_continuous: BOP entries ``{"axis": [3], "offset": [3] mm}``.
    vertices: (V, 3) float32 mm; faces: (F, 3) int32; vertex_normals: (V, 3) float32 unit.
    vertex_colors: (V, 3) float32 in [0, 1] or None; uv: (V, 2) float32 with texture (H, W, 3)
    uint8 RGB, or both None. extents_mm: (3,) bounding-box size; bbox_min_mm: (3,) its corner.
    """

    id: int
    name: str
    diameter_mm: float
    symmetric: bool
    symmetries_discrete: np.ndarray
    symmetries_continuous: list[dict[str, list[float]]]
    vertices: np.ndarray
    faces: np.ndarray
    vertex_normals: np.ndarray
    vertex_colors: np.ndarray | None
    uv: np.ndarray | None
    texture: np.ndarray | None
    extents_mm: np.ndarray
    bbox_min_mm: np.ndarray

    def __repr__(self) -> str:
        kind = "texture" if self.texture is not None else "vertex colours" if self.vertex_colors is not None else "no colour"
        return (
            f"ObjectModel(id={self.id}, name={self.name!r}, diameter_mm={self.diameter_mm:.1f}, "
            f"symmetric={self.symmetric}, vertices={len(self.vertices)}, faces={len(self.faces)}, {kind})"
        )


# ----------------------------------------------------------------------------------------------
# Catalogue


def _vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals (V, 3) float32 from the faces."""
    tri = vertices[faces].astype(np.float64)
    face_n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals = np.zeros((len(vertices), 3))
    for k in range(3):
        np.add.at(normals, faces[:, k], face_n)
    return _unit(normals).astype(np.float32)


def _unit(v: np.ndarray) -> np.ndarray:
    norm = np.linalg.norm(v, axis=-1, keepdims=True)
    return np.where(norm > 1e-12, v / np.maximum(norm, 1e-12), np.array([0.0, 0.0, 1.0], v.dtype))


def _read_info(path: Path) -> dict[int, dict[str, Any]]:
    try:
        return {int(k): v for k, v in json.loads(path.read_text()).items()}
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path}: cannot read models_info.json ({exc})") from exc


def _frozen(a: np.ndarray | None) -> np.ndarray | None:
    if a is not None:
        a.setflags(write=False)
    return a


def load_object(
    ply_path: str | Path, obj_id: int, info: Mapping[str, Any], name: str | None = None, sym_info: Mapping[str, Any] | None = None
) -> ObjectModel:
    """Build one `ObjectModel` from its PLY and its models_info entries (``sym_info`` for symmetries)."""
    ply_path = Path(ply_path)
    ply = read_ply(ply_path)
    if len(ply.faces) == 0:
        raise ValueError(f"{ply_path}: the mesh has no faces")
    sym = dict(info) if sym_info is None else dict(sym_info)
    disc = np.asarray(sym.get("symmetries_discrete", []), dtype=np.float64).reshape(-1, 4, 4)
    cont = [
        {"axis": list(map(float, s["axis"])), "offset": list(map(float, s.get("offset", [0, 0, 0])))}
        for s in sym.get("symmetries_continuous", [])
    ]
    texture = uv = None
    if ply.texture_file is not None and ply.uv is not None:
        tex_path = ply_path.parent / ply.texture_file
        bgr = cv2.imread(str(tex_path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise ValueError(f"{tex_path}: texture named in {ply_path.name} is missing or unreadable")
        texture, uv = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), ply.uv
    normals = _unit(ply.normals).astype(np.float32) if ply.normals is not None else _vertex_normals(ply.vertices, ply.faces)
    bmin = np.array([info.get("min_x", 0.0), info.get("min_y", 0.0), info.get("min_z", 0.0)])
    ext = np.array([info.get("size_x", 0.0), info.get("size_y", 0.0), info.get("size_z", 0.0)])
    if not np.any(ext):
        bmin, ext = ply.vertices.min(0).astype(np.float64), np.ptp(ply.vertices, axis=0).astype(np.float64)
    if "diameter" not in info:
        raise ValueError(f"models_info.json has no 'diameter' for object {obj_id}")
    return ObjectModel(
        id=int(obj_id),
        name=name or f"obj_{obj_id:06d}",
        diameter_mm=float(info["diameter"]),
        symmetric=bool(len(disc) or cont),
        symmetries_discrete=_frozen(disc),  # type: ignore[arg-type]
        symmetries_continuous=cont,
        vertices=_frozen(ply.vertices),  # type: ignore[arg-type]
        faces=_frozen(ply.faces),  # type: ignore[arg-type]
        vertex_normals=_frozen(normals),  # type: ignore[arg-type]
        vertex_colors=None if texture is not None else _frozen(ply.colors),
        uv=_frozen(uv),
        texture=_frozen(texture),
        extents_mm=_frozen(ext),  # type: ignore[arg-type]
        bbox_min_mm=_frozen(bmin),  # type: ignore[arg-type]
    )


def load_catalogue(
    models_dir: str | Path, names: Mapping[int, str] | None = None, object_ids: Sequence[int] | None = None
) -> list[ObjectModel]:
    """Load every ``obj_<id>.ply`` of a BOP models folder (or only ``object_ids``), sorted by id.

    Symmetries are read from ``<models_dir>/../models_eval/models_info.json`` when it exists.
    ``names`` maps ids to names (e.g. `LMO_NAMES`); an object it does not name takes the ``name``
    field of its models_info.json entry, else ``obj_<id:06d>``.
    """
    models_dir = Path(models_dir)
    info_path = models_dir / "models_info.json"
    if not info_path.is_file():
        raise FileNotFoundError(f"{info_path}: models_info.json not found in the BOP models folder")
    info = _read_info(info_path)
    eval_path = models_dir.parent / "models_eval" / "models_info.json"
    sym_info = _read_info(eval_path) if eval_path.is_file() else info
    found = {int(m.group(1)): p for p in models_dir.iterdir() if (m := _MODEL_FILE.match(p.name))}
    wanted = sorted(found) if object_ids is None else sorted({int(i) for i in object_ids})
    missing = [i for i in wanted if i not in found]
    if missing:
        raise FileNotFoundError(f"{models_dir}: no obj_<id>.ply for object ids {missing} (have {sorted(found)})")
    objects = []
    for obj_id in wanted:
        if obj_id not in info:
            raise ValueError(f"{info_path}: no entry for object {obj_id}")
        name = (names or {}).get(obj_id) or info[obj_id].get("name")
        objects.append(load_object(found[obj_id], obj_id, info[obj_id], name, sym_info.get(obj_id, {})))
    return objects


# ----------------------------------------------------------------------------------------------
# Sampling and symmetries


def texture_lookup(texture: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear texture colours (N, 3) float32 in [0, 1] at OpenGL UVs (N, 2) (v = 0 is the bottom row)."""
    if texture.ndim != 3 or texture.shape[2] != 3:
        raise ValueError(f"texture must be (H, W, 3), got {texture.shape}")
    if uv.ndim != 2 or uv.shape[1] != 2:
        raise ValueError(f"uv must be (N, 2), got {uv.shape}")
    h, w = texture.shape[:2]
    x = np.clip(uv[:, 0], 0.0, 1.0) * (w - 1)
    y = (1.0 - np.clip(uv[:, 1], 0.0, 1.0)) * (h - 1)
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    fx, fy = (x - x0)[:, None].astype(np.float32), (y - y0)[:, None].astype(np.float32)

    # Gather the uint8 corners first: converting a 2048^2 texture to float per call is slow.
    def at(r: np.ndarray, c: np.ndarray) -> np.ndarray:
        return texture[r, c].astype(np.float32) * np.float32(1.0 / 255.0)

    top = at(y0, x0) * (1 - fx) + at(y0, x1) * fx
    bottom = at(y1, x0) * (1 - fx) + at(y1, x1) * fx
    return (top * (1 - fy) + bottom * fy).astype(np.float32)


def surface_colors(obj: ObjectModel, face_ids: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """Colours (N, 3) float32 in [0, 1] at barycentric points ``bary`` (N, 3) of faces ``face_ids`` (N,).

    Uses the texture when the object has one, else vertex colours, else mid grey.
    """
    tri = obj.faces[face_ids]
    if obj.texture is not None and obj.uv is not None:
        uv = np.einsum("nk,nkc->nc", bary, obj.uv[tri])
        return texture_lookup(obj.texture, uv)
    if obj.vertex_colors is not None:
        return np.einsum("nk,nkc->nc", bary, obj.vertex_colors[tri]).astype(np.float32)
    return np.full((len(face_ids), 3), 0.5, np.float32)


def sample_surface(obj: ObjectModel, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sample ``n`` points uniformly by area on the mesh surface.

    Returns points_mm (n, 3) float32 in the model frame, colors (n, 3) float32 in [0, 1]
    (texture bilinear lookup or interpolated vertex colours) and unit normals (n, 3) float32
    (interpolated vertex normals).
    """
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    tri = obj.vertices[obj.faces].astype(np.float64)
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    if area.sum() <= 0:
        raise ValueError(f"object {obj.id}: mesh has zero surface area")
    face_ids = rng.choice(len(area), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    bary = np.stack([1.0 - s, s * (1.0 - r2), s * r2], axis=1)
    points = np.einsum("nk,nkc->nc", bary, tri[face_ids]).astype(np.float32)
    normals = _unit(np.einsum("nk,nkc->nc", bary, obj.vertex_normals[obj.faces[face_ids]])).astype(np.float32)
    return points, surface_colors(obj, face_ids, bary), normals


def symmetry_transforms(obj: ObjectModel, continuous_steps: int = 36) -> np.ndarray:
    """All symmetry transforms (K, 4, 4) float64 of ``obj``, identity first (translation in mm).

    Discrete symmetries as listed; each continuous symmetry is discretised into
    ``continuous_steps`` rotations about its axis (through its offset) and combined with every
    discrete one, as the BOP toolkit does. A non-symmetric object gives just the identity (1, 4, 4).
    """
    disc = [np.eye(4)] + [np.asarray(s, np.float64) for s in obj.symmetries_discrete]
    if not obj.symmetries_continuous:
        return np.stack(disc)
    out = []
    for sym in obj.symmetries_continuous:
        axis = _unit(np.asarray(sym["axis"], np.float64))
        offset = np.asarray(sym["offset"], np.float64)
        for k in range(continuous_steps):
            R, _ = cv2.Rodrigues(axis * (2.0 * np.pi * k / continuous_steps))
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = R, offset - R @ offset
            out += [T @ D for D in disc]
    return np.stack(out)
