"""Check a user's BOP models folder before any heavy work, and complete what it leaves out.

`check_models(models_dir, names_file)` reads every `obj_XXXXXX.ply` (millimetres, vertex colours
or a UV texture named in the header), refuses what would make a useless model with an error that
names the file and what to do (`ModelsError`), and computes what `models_info.json` does not give
(diameter, extents, symmetries). `write_models(checked, out)` writes the completed folder the
later stages read: links to the meshes and textures, and a full models_info.json with names.
"""

from __future__ import annotations

import json
import os
import re
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fcgf6d.ply import read_ply

__all__ = ["CheckedModels", "CheckedObject", "ModelsError", "check_models", "detect_symmetries", "write_models"]

MIN_DIAMETER_MM = 10.0  # smaller: the mesh is almost surely in metres (a 5 cm object reads 0.05)
MAX_DIAMETER_MM = 2000.0  # larger: micrometres or a whole scene, not a graspable object
_MODEL_FILE = re.compile(r"^obj_(\d+)\.ply$")


class ModelsError(ValueError):
    """The models folder cannot be onboarded; the message names the file and what to do."""


@dataclass(frozen=True)
class CheckedObject:
    """One object that passed the checks: its files, its name and its complete models_info entry."""

    id: int
    ply: Path
    texture: Path | None
    name: str
    info: dict[str, Any]
    computed: tuple[str, ...]  # models_info fields computed here (said to the user)


@dataclass(frozen=True)
class CheckedModels:
    source: Path
    objects: list[CheckedObject]
    notes: list[str] = field(default_factory=list)

    @property
    def ids(self) -> list[int]:
        return [o.id for o in self.objects]


def _read_json_object(path: Path, what: str) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ModelsError(f"{path}: cannot read {what} ({exc}); fix the JSON or remove the file") from None
    if not isinstance(data, dict):
        raise ModelsError(f"{path}: {what} must be a JSON object keyed by object id, got {type(data).__name__}")
    return data


def _ids(models_dir: Path) -> dict[int, Path]:
    plys = sorted(p for p in models_dir.iterdir() if p.suffix.lower() == ".ply")
    if not plys:
        raise ModelsError(f"{models_dir}: no .ply meshes; a BOP models folder holds obj_000001.ply, obj_000002.ply, ...")
    found: dict[int, Path] = {}
    for path in plys:
        match = _MODEL_FILE.match(path.name)
        if match is None:
            raise ModelsError(f"{path}: not a BOP model name; rename it obj_<id>.ply with a numeric id (e.g. obj_000001.ply)")
        obj_id = int(match.group(1))
        if obj_id < 1:
            raise ModelsError(f"{path}: object ids start at 1; rename it")
        if obj_id in found:
            raise ModelsError(f"{path}: duplicate object id {obj_id} (also {found[obj_id].name}); give each mesh its own id")
        found[obj_id] = path
    return found


def _diameter(vertices: np.ndarray) -> float:
    """Largest distance between two vertices (over the convex hull's vertices)."""
    from scipy.spatial import ConvexHull, QhullError

    points = np.unique(vertices.astype(np.float64), axis=0)
    try:
        points = points[ConvexHull(points).vertices]
    except (QhullError, ValueError):  # flat or degenerate: every vertex
        pass
    if len(points) > 4000:  # a bound on the pairwise matrix; the hull is rarely this large
        points = points[np.linspace(0, len(points) - 1, 4000).astype(np.int64)]
    best = 0.0
    for start in range(0, len(points), 1000):
        block = points[start : start + 1000]
        best = max(best, float(np.sqrt(((block[:, None] - points[None]) ** 2).sum(-1).max())))
    return best


def _check_one(obj_id: int, path: Path, info: dict[str, Any], name: str, sym: dict[str, Any]) -> CheckedObject:
    try:
        ply = read_ply(path)
    except (OSError, ValueError) as exc:
        raise ModelsError(f"{path}: broken mesh ({exc}); re-export it as an ASCII or binary little-endian PLY") from None
    if len(ply.vertices) < 4 or len(ply.faces) == 0:
        raise ModelsError(f"{path}: empty mesh ({len(ply.vertices)} vertices, {len(ply.faces)} faces); export the triangles too")
    if not np.isfinite(ply.vertices).all():
        raise ModelsError(f"{path}: broken mesh (vertex coordinates that are NaN or infinite); repair and re-export it")
    texture = None
    if ply.texture_file is not None and ply.uv is not None:
        texture = path.parent / ply.texture_file
        if not texture.is_file():
            raise ModelsError(f"{path}: names the texture {ply.texture_file}, which is not in {path.parent}; copy it there")
    elif ply.colors is None:
        raise ModelsError(
            f"{path}: no colour (neither vertex colours red/green/blue nor texture_u/texture_v with a "
            "'comment TextureFile x.png' header line); the networks match colour: export the mesh with its colours"
        )
    computed: list[str] = []
    entry = dict(info)
    mesh_diameter = _diameter(ply.vertices)
    if "diameter" not in entry:
        entry["diameter"] = mesh_diameter
        computed.append("diameter")
    diameter = float(entry["diameter"])
    for value, what in ((mesh_diameter, "mesh"), (diameter, "models_info.json")):
        if not MIN_DIAMETER_MM <= value <= MAX_DIAMETER_MM:
            raise ModelsError(
                f"{path}: the {what} diameter is {value:.4g}, outside {MIN_DIAMETER_MM:g} mm to {MAX_DIAMETER_MM:g} mm: "
                "the mesh must be in millimetres (scale a mesh in metres by 1000)"
            )
    if not {"size_x", "size_y", "size_z"} <= set(entry):
        lo, hi = ply.vertices.min(0).astype(np.float64), ply.vertices.max(0).astype(np.float64)
        entry.update({f"min_{a}": float(lo[k]) for k, a in enumerate("xyz")})
        entry.update({f"size_{a}": float(hi[k] - lo[k]) for k, a in enumerate("xyz")})
        computed.append("extents")
    if "symmetries_discrete" in sym or "symmetries_continuous" in sym:
        entry.update({k: sym[k] for k in ("symmetries_discrete", "symmetries_continuous") if k in sym})
    else:
        entry.update(detect_symmetries(obj_id, path, entry))
        computed.append("symmetries")
    entry["name"] = name
    return CheckedObject(obj_id, path, texture, name, entry, tuple(computed))


def detect_symmetries(obj_id: int, path: Path, info: dict[str, Any], points: int = 4000) -> dict[str, Any]:
    """Symmetries of a coloured mesh, by test: a rotation about a principal axis through the
    bounding-box centre is a symmetry when the rotated coloured surface lies on the surface
    (shape and colour) as closely as a second sample of it does. Continuous about an axis when
    three turns of it pass, else discrete for a half turn. Textured objects rarely have any."""
    from scipy.spatial import cKDTree

    from fcgf6d.objects import load_object, sample_surface

    obj = load_object(path, obj_id, info)
    rng = np.random.default_rng(0)
    p, c, _ = sample_surface(obj, points, rng)
    q, cq, _ = sample_surface(obj, points, rng)
    tree = cKDTree(p)
    d0, i0 = tree.query(q)
    base_d, base_c = float(d0.mean()), float(np.abs(cq - c[i0]).mean())
    centre = np.asarray(obj.bbox_min_mm, np.float64) + 0.5 * np.asarray(obj.extents_mm, np.float64)
    # Candidate axes: the model's own (BOP meshes are usually modelled axis-aligned), then the
    # principal axes of the surface; a few degrees off the true axis fail the test at the rim.
    _, _, principal = np.linalg.svd(p - centre, full_matrices=False)
    axes = [*np.eye(3), *(a for a in principal if np.abs(np.eye(3) @ a).max() < np.cos(np.deg2rad(3)))]

    def holds(R: np.ndarray) -> bool:
        moved = (p - centre) @ R.T + centre
        d, i = tree.query(moved)
        # Scanned colours differ between the halves of a symmetric object (mean colour difference
        # over the baseline: LM-O's eggbox +0.027, glue +0.037); a turned label differs more
        # (HOPE's mustard +0.046, BBQ sauce +0.062, both turned about their long axis).
        return float(d.mean()) < 1.5 * base_d + 0.002 * obj.diameter_mm and float(np.abs(c - c[i]).mean()) < base_c + 0.04

    def turn(axis: np.ndarray, angle: float) -> np.ndarray:
        k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * (k @ k)

    continuous: list[dict[str, list[float]]] = []
    discrete: list[list[float]] = []
    for axis in axes:
        if all(holds(turn(axis, a)) for a in (np.pi / 3, np.pi / 2, np.pi)):
            continuous.append({"axis": [float(v) for v in axis], "offset": [float(v) for v in centre]})
        elif holds(turn(axis, np.pi)):
            R = turn(axis, np.pi)
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = R, centre - R @ centre
            discrete.append([float(v) for v in T.ravel()])
    return {"symmetries_discrete": discrete, "symmetries_continuous": continuous}


def check_models(models_dir: str | Path, names: dict[int, str] | None = None) -> CheckedModels:
    """Check every mesh of a BOP models folder and complete its models_info entries.

    names: id -> name (`--names`); else the `name` fields of models_info.json, else `obj_<id:06d>`.

    Raises:
        ModelsError: a missing folder, a badly named, duplicate, empty or broken mesh, no colour,
            a diameter outside 10 mm - 2 m, names for objects that are not there or twice the same name.
    """
    models_dir = Path(models_dir)
    if not models_dir.is_dir():
        raise ModelsError(f"{models_dir}: not a folder; --models takes a BOP models folder (obj_000001.ply, ...)")
    found = _ids(models_dir)
    info_path = models_dir / "models_info.json"
    raw_info = _read_json_object(info_path, "models_info.json") if info_path.is_file() else {}
    info: dict[int, dict[str, Any]] = {}
    for key, value in raw_info.items():
        if not str(key).isdigit() or not isinstance(value, dict):
            raise ModelsError(f"{info_path}: entry {key!r} is not an object id with a JSON object of fields")
        info[int(key)] = value
    eval_path = models_dir.parent / "models_eval" / "models_info.json"
    sym_info = {int(k): v for k, v in _read_json_object(eval_path, "models_info.json").items()} if eval_path.is_file() else info
    unknown = sorted(set(names or {}) - set(found))
    if unknown:
        raise ModelsError(f"--names gives names to objects {unknown}, which have no obj_<id>.ply in {models_dir} (have {sorted(found)})")
    chosen = {i: (names or {}).get(i) or str(info.get(i, {}).get("name") or f"obj_{i:06d}") for i in found}
    seen: dict[str, int] = {}
    for obj_id, name in sorted(chosen.items()):
        if name.isdigit():
            raise ModelsError(f"object {obj_id}: the name {name!r} is a number, which requests would read as an id; choose a word")
        if name in seen:
            raise ModelsError(f"objects {seen[name]} and {obj_id} are both named {name!r}; give each object its own name (--names)")
        seen[name] = obj_id
    objects = [_check_one(i, found[i], info.get(i, {}), chosen[i], sym_info.get(i, {})) for i in sorted(found)]
    notes = [
        f"{o.ply.name}: computed {', '.join(o.computed)} (diameter {o.info['diameter']:.1f} mm"
        + (
            f", {len(o.info['symmetries_discrete'])} discrete / {len(o.info['symmetries_continuous'])} continuous symmetries"
            if "symmetries" in o.computed
            else ""
        )
        + ")"
        for o in objects
        if o.computed
    ]
    if not info_path.is_file():
        notes.insert(0, f"{models_dir}: no models_info.json; computed every object's diameter, extents and symmetries")
    return CheckedModels(models_dir, objects, notes)


def _link(src: Path, dst: Path) -> None:
    if dst.exists() or dst.is_symlink():
        dst.unlink()
    try:
        os.symlink(src.resolve(), dst)
    except OSError:  # file systems without symbolic links
        shutil.copy2(src, dst)


def write_models(checked: CheckedModels, out: str | Path) -> Path:
    """The completed models folder `out`: links to the meshes and textures, and a models_info.json
    with every field (and the names) the later stages read. Returns `out`."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    for obj in checked.objects:
        _link(obj.ply, out / obj.ply.name)
        if obj.texture is not None:
            _link(obj.texture, out / obj.texture.name)
    info = {str(o.id): o.info for o in checked.objects}
    (out / "models_info.json").write_text(json.dumps(info, indent=1) + "\n")
    return out
