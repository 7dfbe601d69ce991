"""Random table-top layouts: catalogue objects and distractor shapes resting on a table in a room.

World frame: z up, the table top is the plane z = 0, the objects' cluster is near the origin.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import cv2
import numpy as np

from fcgf6d.geometry import random_rotation, rotation_about
from fcgf6d.objects import ObjectModel
from fcgf6d.optional import open3d
from training.synth.config import LayoutConfig

if TYPE_CHECKING:
    import open3d as o3d

__all__ = ["Instance", "Layout", "Part", "procedural_texture", "sample_layout"]


@dataclass(frozen=True, eq=False)
class Part:
    """One mesh of the scene in world coordinates (mm) and how to colour it.

    Exactly one colour source is set: ``obj`` (the object's vertex colours / texture),
    ``solid`` (3,) RGB in [0, 1], or ``planar`` (h, w, 3) float32 texture tiled every
    ``tile_mm`` over the 2D coordinates ``planar_basis @ p_world`` ((2, 3) float64).
    ``normals_w`` (V, 3) gives smooth shading, else flat.
    """

    vertices_w: np.ndarray
    faces: np.ndarray
    normals_w: np.ndarray | None = None
    obj: ObjectModel | None = None
    solid: np.ndarray | None = None
    planar: np.ndarray | None = None
    planar_basis: np.ndarray = field(default_factory=lambda: np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]))
    tile_mm: float = 500.0
    instance: int = -1
    casts_shadow: bool = True  # walls and floor do not: the light is imagined inside the room


@dataclass(frozen=True)
class Instance:
    """An object instance: pose model -> world, R_wo (3, 3) float64, t_wo (3,) float64 mm."""

    obj_id: int
    obj: ObjectModel
    R_wo: np.ndarray
    t_wo: np.ndarray
    part: int


@dataclass(frozen=True)
class Layout:
    """A sampled scene: parts to ray-cast, the object instances, and keep-out spheres for cameras.

    keep_out: (S, 4) float64 [x, y, z, radius] mm bounding spheres of everything on the table.
    centre: (3,) float64 centre of the object cluster on the table top.
    """

    parts: list[Part]
    instances: list[Instance]
    keep_out: np.ndarray
    centre: np.ndarray


def _random_colour(rng: np.random.Generator) -> np.ndarray:
    """Random RGB (3,) float32 in [0, 1], from HSV so that grey, pale and saturated all occur."""
    hsv = np.array([[[rng.uniform(0, 360), rng.uniform(0, 1), rng.uniform(0.25, 1)]]], np.float32)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0]


def _periodic_noise(rng: np.random.Generator, size: int, cutoff: int) -> np.ndarray:
    """Smooth noise (size, size) float32 in [0, 1] that tiles seamlessly (random low frequencies)."""
    spectrum = np.zeros((size, size), np.complex128)
    k = np.r_[0 : cutoff + 1, -cutoff:0]
    spectrum[np.ix_(k, k)] = rng.standard_normal((len(k), len(k))) + 1j * rng.standard_normal((len(k), len(k)))
    spectrum[0, 0] = 0.0
    field = np.fft.ifft2(spectrum).real
    field -= field.min()
    return (field / max(field.max(), 1e-12)).astype(np.float32)


def procedural_texture(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """A random surface texture (size, size, 3) float32 in [0, 1]: noise, wood, checker or plain.

    ``size`` must be a power of two (the renderer tiles it by masking texel indices).
    """
    if size < 2 or size & (size - 1):
        raise ValueError(f"texture size must be a power of two, got {size}")
    a, b = _random_colour(rng), _random_colour(rng)
    kind = rng.choice(["noise", "wood", "checker", "plain"], p=[0.35, 0.3, 0.15, 0.2])
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32) / size
    low = _periodic_noise(rng, size, cutoff=4)
    if kind == "noise":
        weight = low
    elif kind == "wood":  # integer frequency so that the stripes tile too
        weight = 0.5 + 0.5 * np.sin(2 * np.pi * (int(rng.integers(2, 10)) * xx + 1.5 * low))
    elif kind == "checker":  # an even number of cells tiles
        cells = 2 * int(rng.integers(1, 5))
        weight = ((np.floor(xx * cells) + np.floor(yy * cells)) % 2).astype(np.float32)
    else:
        weight = 0.15 * low
    tex = a * (1 - weight[..., None]) + b * weight[..., None]
    tex += rng.normal(0, rng.uniform(0.0, 0.04), size=tex.shape)
    return np.clip(tex, 0, 1).astype(np.float32)


def _quad(corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return corners.astype(np.float32), np.array([[0, 1, 2], [0, 2, 3]], np.int32)


def _mesh_arrays(mesh: o3d.geometry.TriangleMesh) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(mesh.vertices, np.float64), np.asarray(mesh.triangles, np.int32)


def _distractor(rng: np.random.Generator, cfg: LayoutConfig) -> tuple[np.ndarray, np.ndarray]:
    """A random box, sphere or cylinder (vertices mm, faces), centred in xy, resting on z = 0."""
    size = lambda: rng.uniform(*cfg.distractor_size_mm)  # noqa: E731
    kind = rng.choice(["box", "sphere", "cylinder"])
    o3d = open3d()
    if kind == "box":
        mesh = o3d.geometry.TriangleMesh.create_box(size(), size(), size() * rng.uniform(0.3, 1.0))
    elif kind == "sphere":
        mesh = o3d.geometry.TriangleMesh.create_sphere(size() / 2, resolution=24)
    else:
        mesh = o3d.geometry.TriangleMesh.create_cylinder(size() / 2.5, size(), resolution=32)
    v, f = _mesh_arrays(mesh)
    v = v @ rotation_about([0.0, 0.0, 1.0], rng.uniform(0, 2 * np.pi)).T
    v -= [(v[:, 0].max() + v[:, 0].min()) / 2, (v[:, 1].max() + v[:, 1].min()) / 2, v[:, 2].min()]
    return v, f


def _object_rotation(rng: np.random.Generator, cfg: LayoutConfig) -> np.ndarray:
    if rng.random() < cfg.free_rotation_prob:
        return random_rotation(rng)
    tilt_axis = np.array([*rng.standard_normal(2), 0.0])
    tilt = rotation_about(tilt_axis, np.deg2rad(rng.uniform(0, cfg.tilt_max_deg)))
    return tilt @ rotation_about([0.0, 0.0, 1.0], rng.uniform(0, 2 * np.pi))


def _place(
    footprint: float, radius: float, placed: list[tuple[np.ndarray, float]], slack: float, rng: np.random.Generator, attempts: int = 60
) -> np.ndarray | None:
    """An xy position within ``radius`` whose footprint circle overlaps no placed one (by > slack)."""
    for _ in range(attempts):
        r, phi = radius * np.sqrt(rng.random()), rng.uniform(0, 2 * np.pi)
        xy = np.array([r * np.cos(phi), r * np.sin(phi)])
        if all(np.linalg.norm(xy - c) >= footprint + rc - slack for c, rc in placed):
            return xy
    return None


def _room(rng: np.random.Generator, cfg: LayoutConfig, reach_mm: float) -> list[Part]:
    """Table top (always), plus floor and four walls with probability ``walls_prob``."""
    sx, sy = rng.uniform(*cfg.table_size_mm, size=2)
    ox, oy = rng.uniform(-0.2, 0.2, size=2) * [sx, sy]
    thick = 30.0
    box = open3d().geometry.TriangleMesh.create_box(sx, sy, thick)
    bv, bf = _mesh_arrays(box)
    bv += [ox - sx / 2, oy - sy / 2, -thick]
    table_tex = procedural_texture(rng)
    tile = float(rng.uniform(150, 800))
    parts = [Part(bv.astype(np.float32), bf, planar=table_tex, tile_mm=tile)]  # top face at z = 0
    if rng.random() >= cfg.walls_prob:
        return parts
    floor_z = -rng.uniform(*cfg.table_height_mm)
    half = reach_mm + rng.uniform(*cfg.wall_margin_mm, size=4)  # -x, +x, -y, +y walls
    spin = rotation_about([0.0, 0.0, 1.0], rng.uniform(0, 2 * np.pi))
    x0, x1, y0, y1, z1 = -half[0], half[1], -half[2], half[3], floor_z + 3000.0
    floor = np.array([[x0, y0, floor_z], [x1, y0, floor_z], [x1, y1, floor_z], [x0, y1, floor_z]])
    walls = [  # corners, and the horizontal direction along the wall
        (np.array([[x0, y0, floor_z], [x0, y1, floor_z], [x0, y1, z1], [x0, y0, z1]]), [0.0, 1.0, 0.0]),
        (np.array([[x1, y0, floor_z], [x1, y1, floor_z], [x1, y1, z1], [x1, y0, z1]]), [0.0, 1.0, 0.0]),
        (np.array([[x0, y0, floor_z], [x1, y0, floor_z], [x1, y0, z1], [x0, y0, z1]]), [1.0, 0.0, 0.0]),
        (np.array([[x0, y1, floor_z], [x1, y1, floor_z], [x1, y1, z1], [x0, y1, z1]]), [1.0, 0.0, 0.0]),
    ]
    parts.append(Part(*_quad(floor @ spin.T), planar=procedural_texture(rng), tile_mm=float(rng.uniform(300, 1500)), casts_shadow=False))
    wall_tex, wall_tile = procedural_texture(rng), float(rng.uniform(500, 3000))
    for corners, along in walls:
        basis = np.stack([spin @ np.asarray(along), np.array([0.0, 0.0, 1.0])])
        parts.append(Part(*_quad(corners @ spin.T), planar=wall_tex, planar_basis=basis, tile_mm=wall_tile, casts_shadow=False))
    return parts


def _object_part(obj: ObjectModel, R: np.ndarray, t: np.ndarray, instances: list[Instance], parts: list[Part]) -> None:
    """Append `obj` posed by (R, t) (model -> world) as the next instance and part."""
    instances.append(Instance(obj.id, obj, R, t, part=len(parts)))
    parts.append(
        Part(
            (np.einsum("ij,vj->vi", R, obj.vertices.astype(np.float64)) + t).astype(np.float32),
            obj.faces,
            normals_w=np.einsum("ij,vj->vi", R, obj.vertex_normals).astype(np.float32),
            obj=obj,
            instance=len(instances) - 1,
        )
    )


def _spread(objects: list[ObjectModel], cfg: LayoutConfig, rng: np.random.Generator, layout: _Building) -> None:
    """Each object rests on the table by its lowest vertex, footprints apart (by the slack)."""
    radius = rng.uniform(*cfg.placement_radius_mm)
    layout.distractor_radius = radius * cfg.distractor_radius_factor
    for obj in objects:
        R = _object_rotation(rng, cfg)
        v = np.einsum("ij,vj->vi", R, obj.vertices.astype(np.float64))
        lo, hi = v.min(0), v.max(0)
        centre_xy = (lo[:2] + hi[:2]) / 2
        footprint = float(np.linalg.norm(v[:, :2] - centre_xy, axis=1).max())
        xy = _place(footprint, radius, layout.placed, cfg.overlap_slack_mm, rng)
        if xy is None:
            continue
        layout.placed.append((xy, footprint))
        _object_part(obj, R, np.array([xy[0] - centre_xy[0], xy[1] - centre_xy[1], -lo[2]]), layout.instances, layout.parts)
        layout.keep_out.append([*xy, (hi[2] - lo[2]) / 2, float(np.linalg.norm(hi - lo)) / 2])


HEAP_CELL_MM = 4.0
HEAP_DROPS = 16  # drop points tried per object


def _surface_points(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V + F, 3) a mesh's vertices and face centroids: dense enough for a 4 mm height map."""
    return np.concatenate([vertices, vertices[faces].mean(1)])


def _bin_walls(inner: float, wall: float, colour: np.ndarray) -> tuple[list[Part], np.ndarray]:
    """An open box's four 8 mm walls around |x|, |y| <= inner on the table, `wall` mm high, and
    (P, 3) points of their tops every half cell (for the heap's height map)."""
    thick = 8.0
    outer = inner + thick
    o3d = open3d()
    parts, rims = [], []
    for sx, sy, x0, y0 in (
        (2 * outer, thick, -outer, -outer),
        (2 * outer, thick, -outer, inner),
        (thick, 2 * inner, -outer, -inner),
        (thick, 2 * inner, inner, -inner),
    ):
        v, f = _mesh_arrays(o3d.geometry.TriangleMesh.create_box(sx, sy, wall))
        parts.append(Part((v + [x0, y0, 0.0]).astype(np.float32), f, solid=colour))
        gx, gy = np.meshgrid(np.arange(x0, x0 + sx + 1e-6, HEAP_CELL_MM / 2), np.arange(y0, y0 + sy + 1e-6, HEAP_CELL_MM / 2))
        rims.append(np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, wall)]))
    return parts, np.concatenate(rims)


def _heap(objects: list[ObjectModel], cfg: LayoutConfig, rng: np.random.Generator, layout: _Building) -> None:
    """The objects drop one after another within `pile_radius_mm` of the origin, each coming to
    rest where its lowest point first touches what lies below (the table, earlier objects, a bin's
    rim) on a height map of `HEAP_CELL_MM` cells, at the lowest of `HEAP_DROPS` drop points. No
    physics: objects lean on each other as in a bin, not a stable stack. With `bin_prob` the heap
    lies in an open box."""
    pile_radius = rng.uniform(*cfg.pile_radius_mm)
    reach = pile_radius + max(float(np.linalg.norm(o.vertices, axis=1).max()) for o in objects) + 80.0
    size = int(np.ceil(2 * reach / HEAP_CELL_MM))
    heights = np.zeros((size, size), np.float32)

    def cells(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ij = np.clip(np.floor((points[:, :2] + reach) / HEAP_CELL_MM).astype(np.int64), 0, size - 1)
        return ij[:, 0], ij[:, 1]

    def lay(points: np.ndarray) -> None:
        np.maximum.at(heights, cells(points), points[:, 2].astype(np.float32))

    outer = pile_radius + 60.0
    if rng.random() < cfg.bin_prob:
        inner, wall = pile_radius + rng.uniform(20.0, 60.0), rng.uniform(*cfg.bin_height_mm)
        walls, rims = _bin_walls(inner, wall, _random_colour(rng))
        layout.parts += walls
        lay(rims)
        outer = inner + 8.0
        layout.keep_out.append([0.0, 0.0, wall / 2, float(np.hypot(outer, wall / 2))])
    for obj in objects:
        R = _object_rotation(rng, cfg)
        surface = _surface_points(np.einsum("ij,vj->vi", R, obj.vertices.astype(np.float64)), obj.faces)
        lo, hi = surface.min(0), surface.max(0)
        # A 3 x 3 cell maximum: a point between two surface samples below does not fall through.
        below = cv2.dilate(heights, np.ones((3, 3), np.uint8))
        drops = []  # (rest height, xy shift) per drop point; the lowest wins: it slides into a gap, not onto a tower
        for _ in range(HEAP_DROPS):
            r, phi = pile_radius * np.sqrt(rng.random()), rng.uniform(0, 2 * np.pi)
            shift_xy = np.array([r * np.cos(phi), r * np.sin(phi)]) - (lo[:2] + hi[:2]) / 2
            moved = surface + [*shift_xy, 0.0]
            drops.append((float(np.max(below[cells(moved)] - moved[:, 2])), shift_xy))
        lift, shift_xy = min(drops, key=lambda drop: drop[0])
        t = np.array([*shift_xy, lift])
        _object_part(obj, R, t, layout.instances, layout.parts)
        lay(surface + t)
        low_corner = lo + t
        middle = low_corner + (hi - lo) / 2
        layout.keep_out.append([*middle, float(np.linalg.norm(hi - lo)) / 2])
    layout.placed.append((np.zeros(2), outer))
    layout.distractor_radius = outer + rng.uniform(*cfg.placement_radius_mm)


@dataclass
class _Building:
    """A layout while it is sampled: what `_spread` / `_heap` and the distractors add to."""

    parts: list[Part] = field(default_factory=list)
    instances: list[Instance] = field(default_factory=list)
    placed: list[tuple[np.ndarray, float]] = field(default_factory=list)  # (xy, footprint radius) on the table
    keep_out: list[list[float]] = field(default_factory=list)
    distractor_radius: float = 0.0


def sample_layout(catalogue: Sequence[ObjectModel], cfg: LayoutConfig, rng: np.random.Generator, reach_mm: float = 1500.0) -> Layout:
    """Sample one table-top scene from ``catalogue``.

    Objects get an upright pose turned about the vertical and slightly tilted (or, with
    ``free_rotation_prob``, a uniform rotation). They are dropped onto the table by their lowest
    vertex with footprints that do not overlap (by more than the slack), or, with ``pile_prob``,
    heaped onto each other (`_heap`). ``reach_mm`` is the farthest a camera goes from the centre:
    walls stand beyond it.
    """
    if not catalogue:
        raise ValueError("the catalogue is empty")
    n = int(rng.integers(cfg.objects_per_scene[0], cfg.objects_per_scene[1] + 1))
    chosen = list(rng.choice(len(catalogue), size=min(n, len(catalogue)), replace=False))
    if chosen and rng.random() < cfg.second_instance_prob:
        chosen.append(chosen[int(rng.integers(len(chosen)))])
    objects = [catalogue[int(idx)] for idx in chosen]
    layout = _Building()
    # Drawn only when heaps are asked for, so that every other configuration's scenes stay as they were.
    if cfg.pile_prob > 0 and objects and rng.random() < cfg.pile_prob:
        _heap(objects, cfg, rng, layout)
    else:
        _spread(objects, cfg, rng, layout)
    placed, keep_out, parts = layout.placed, layout.keep_out, layout.parts
    centre = np.array([*np.mean([c for c, _ in placed], axis=0), 0.0]) if placed else np.zeros(3)
    for _ in range(int(rng.integers(cfg.distractors_per_scene[0], cfg.distractors_per_scene[1] + 1))):
        v, f = _distractor(rng, cfg)
        footprint = float(np.linalg.norm(v[:, :2], axis=1).max())
        xy = _place(footprint, layout.distractor_radius, placed, cfg.overlap_slack_mm, rng)
        if xy is None:
            continue
        placed.append((xy, footprint))
        v = v + [xy[0], xy[1], 0.0]
        parts.append(Part(v.astype(np.float32), f, solid=_random_colour(rng)))
        top = v[:, 2].max()
        keep_out.append([*xy, top / 2, float(np.hypot(footprint, top / 2))])
    parts += _room(rng, cfg, reach_mm)
    return Layout(parts=parts, instances=layout.instances, keep_out=np.asarray(keep_out, np.float64).reshape(-1, 4), centre=centre)
