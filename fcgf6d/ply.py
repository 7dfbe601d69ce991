"""PLY mesh reading: ascii and binary_little_endian, vertex colours, normals, UVs, polygon faces.

Our own reader, not plyfile: on the 8 LM-O meshes plyfile 1.1.5 gave the same arrays but took
0.9-2.6 s per mesh against 0.04-0.3 s here (vectorised fixed-length face lists), and the
catalogue is loaded at every service start and in most tests. Open3D's reader drops the
per-vertex texture_u / texture_v the HOPE models use.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["PlyData", "read_ply"]

_PLY_TYPES = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}


@dataclass(frozen=True)
class PlyData:
    """The parts of a PLY mesh the catalogue uses.

    vertices: (V, 3) float32; faces: (F, 3) int32 (polygons fan-triangulated);
    normals: (V, 3) float32 or None; colors: (V, 3) float32 in [0, 1] or None;
    uv: (V, 2) float32 or None; texture_file: name from ``comment TextureFile`` or None.
    """

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray | None
    colors: np.ndarray | None
    uv: np.ndarray | None
    texture_file: str | None


def _parse_header(raw: bytes, path: Path) -> tuple[str, list[dict[str, Any]], list[str], int]:
    end = raw.find(b"end_header")
    if not raw.startswith(b"ply") or end < 0:
        raise ValueError(f"{path}: not a PLY file (missing 'ply' magic or 'end_header')")
    body_start = raw.index(b"\n", end) + 1
    fmt, elements, comments = "", [], []
    for line in raw[:end].decode("ascii", errors="replace").splitlines()[1:]:
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "format":
            fmt = parts[1]
        elif parts[0] in ("comment", "obj_info"):
            comments.append(line.split(None, 1)[1] if len(parts) > 1 else "")
        elif parts[0] == "element":
            elements.append({"name": parts[1], "count": int(parts[2]), "props": []})
        elif parts[0] == "property":
            if not elements:
                raise ValueError(f"{path}: property before any element in the PLY header")
            if parts[1] == "list":
                elements[-1]["props"].append((parts[4], _PLY_TYPES[parts[2]], _PLY_TYPES[parts[3]]))
            else:
                elements[-1]["props"].append((parts[2], _PLY_TYPES[parts[1]], None))
    if fmt not in ("ascii", "binary_little_endian"):
        raise ValueError(f"{path}: unsupported PLY format {fmt!r} (ascii or binary_little_endian)")
    return fmt, elements, comments, body_start


def _read_ascii(body: bytes, elements: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    tokens = np.array(body.split(), dtype=np.float64)
    pos, out = 0, {}
    for el in elements:
        n, props = el["count"], el["props"]
        if all(p[2] is None for p in props):
            k = len(props)
            block = tokens[pos : pos + n * k].reshape(n, k)
            out[el["name"]] = {p[0]: block[:, i] for i, p in enumerate(props)}
            pos += n * k
            continue
        if len(props) == 1 and n > 0:  # fast path: one list with a constant length (triangles)
            c = int(tokens[pos])
            block = tokens[pos : pos + n * (c + 1)]
            if block.size == n * (c + 1) and np.all(block.reshape(n, c + 1)[:, 0] == c):
                out[el["name"]] = {props[0][0]: block.reshape(n, c + 1)[:, 1:]}
                pos += n * (c + 1)
                continue
        values: dict[str, list[Any]] = {p[0]: [] for p in props}
        for _ in range(n):
            for name, _t, item in props:
                if item is None:
                    values[name].append(tokens[pos])
                    pos += 1
                else:
                    c = int(tokens[pos])
                    values[name].append(tokens[pos + 1 : pos + 1 + c])
                    pos += 1 + c
        out[el["name"]] = values
    return out


def _read_binary(body: bytes, elements: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    pos, out = 0, {}
    for el in elements:
        n, props = el["count"], el["props"]
        if all(p[2] is None for p in props):
            dtype = np.dtype([(p[0], "<" + p[1]) for p in props])
            block = np.frombuffer(body, dtype=dtype, count=n, offset=pos)
            out[el["name"]] = {p[0]: block[p[0]] for p in props}
            pos += n * dtype.itemsize
            continue
        # Assume every list has the length of the first record's list; verify, else fall back.
        fields, probe = [], pos
        for name, t, item in props:
            if item is None:
                fields.append((name, "<" + t))
                probe += np.dtype(t).itemsize
            else:
                c = int(np.frombuffer(body, dtype="<" + t, count=1, offset=probe)[0])
                fields += [(name + "#n", "<" + t), (name, "<" + item, (c,))]
                probe += np.dtype(t).itemsize + c * np.dtype(item).itemsize
        dtype = np.dtype(fields)
        if pos + n * dtype.itemsize <= len(body):
            block = np.frombuffer(body, dtype=dtype, count=n, offset=pos)
            if all(np.all(block[f + "#n"] == block.dtype[f].shape[0]) for f, _t, i in props if i is not None):
                out[el["name"]] = {p[0]: block[p[0]] for p in props}
                pos += n * dtype.itemsize
                continue
        values: dict[str, list[Any]] = {p[0]: [] for p in props}
        for _ in range(n):
            for name, t, item in props:
                if item is None:
                    values[name].append(np.frombuffer(body, "<" + t, 1, pos)[0])
                    pos += np.dtype(t).itemsize
                else:
                    c = int(np.frombuffer(body, "<" + t, 1, pos)[0])
                    pos += np.dtype(t).itemsize
                    values[name].append(np.frombuffer(body, "<" + item, c, pos))
                    pos += c * np.dtype(item).itemsize
        out[el["name"]] = values
    return out


def _triangulate(polygons: Any) -> np.ndarray:
    if isinstance(polygons, np.ndarray) and polygons.ndim == 2:
        if polygons.shape[1] == 3:
            return polygons.astype(np.int32)
        polygons = list(polygons)
    tris = [[p[0], p[i], p[i + 1]] for p in polygons for i in range(1, len(p) - 1)]
    return np.asarray(tris, dtype=np.int32).reshape(-1, 3)


def read_ply(path: str | Path) -> PlyData:
    """Read an ascii or binary_little_endian PLY mesh (vertices, faces, normals, colours, UVs)."""
    path = Path(path)
    raw = path.read_bytes()
    fmt, elements, comments, start = _parse_header(raw, path)
    try:
        data = (_read_ascii if fmt == "ascii" else _read_binary)(raw[start:], elements)
    except (ValueError, IndexError) as exc:
        raise ValueError(f"{path}: truncated or malformed PLY body ({exc})") from exc
    v = data.get("vertex")
    if v is None or not {"x", "y", "z"} <= set(v):
        raise ValueError(f"{path}: PLY has no vertex element with x, y, z")

    def stack(*names: str) -> np.ndarray | None:
        if not all(n in v for n in names):
            return None
        return np.stack([np.asarray(v[n], dtype=np.float64) for n in names], axis=1)

    vertices = stack("x", "y", "z").astype(np.float32)  # type: ignore[union-attr]
    normals = stack("nx", "ny", "nz")
    colors = stack("red", "green", "blue")
    uv = stack("texture_u", "texture_v")
    if uv is None:
        uv = stack("s", "t")
    face_el = data.get("face", {})
    face_key = next((k for k in ("vertex_indices", "vertex_index") if k in face_el), None)
    faces = _triangulate(face_el[face_key]) if face_key else np.zeros((0, 3), np.int32)
    if faces.size and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise ValueError(f"{path}: face indices out of range for {len(vertices)} vertices")
    texture_file = next((c.split(None, 1)[1].strip() for c in comments if c.startswith("TextureFile")), None)
    return PlyData(
        vertices=vertices,
        faces=faces,
        normals=None if normals is None else normals.astype(np.float32),
        colors=None if colors is None else (colors / 255.0).astype(np.float32),
        uv=None if uv is None else uv.astype(np.float32),
        texture_file=texture_file,
    )
