"""Ray-cast RGB-D frames of a `Layout` with Open3D's RaycastingScene (headless, CPU, multithreaded).

Per layout one RaycastingScene is built and reused for every view; per object instance a small
scene of that instance alone gives its full (unoccluded) silhouette, ray-cast only inside the
instance's projected bounding box.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from fcgf6d.objects import surface_colors
from fcgf6d.optional import open3d
from training.synth.config import CameraConfig, DepthNoiseConfig, ViewConfig
from training.synth.depth_noise import kinect_depth
from training.synth.layout import Layout, Part

if TYPE_CHECKING:
    import open3d as o3d

__all__ = ["Frame", "InstanceView", "SceneRenderer", "ViewParams", "look_at", "sample_view"]


@dataclass(frozen=True)
class ViewParams:
    """Camera pose world -> camera (R_c_w (3, 3), t_c_w (3,) mm) and the lighting of one view."""

    R_c_w: np.ndarray
    t_c_w: np.ndarray
    light_dir: np.ndarray  # (3,) unit vector towards the light, world frame
    ambient: float
    diffuse: float
    tint: np.ndarray  # (3,) light colour
    background: np.ndarray  # (3,) RGB in [0, 1] where no surface is hit
    # The camera's side (ViewConfig.specular ... blue_gain); the defaults leave the image as lit.
    specular: float = 0.0
    shininess: float = 40.0
    exposure: float = 1.0
    white_balance: tuple[float, float, float] = (1.0, 1.0, 1.0)


@dataclass(frozen=True)
class InstanceView:
    """Ground truth of one instance in one frame (BOP scene_gt + scene_gt_info fields).

    R_m2c (3, 3) float64, t_m2c (3,) float64 mm; mask / mask_visib (H, W) bool; bboxes
    [x, y, w, h] ints ([-1, -1, -1, -1] when empty); bbox_obj is not clipped to the image.
    """

    obj_id: int
    R_m2c: np.ndarray
    t_m2c: np.ndarray
    mask: np.ndarray
    mask_visib: np.ndarray
    bbox_obj: list[int]
    bbox_visib: list[int]
    px_count_all: int
    px_count_valid: int
    px_count_visib: int
    visib_fract: float


@dataclass(frozen=True)
class Frame:
    """One rendered view: rgb (H, W, 3) uint8, depth_mm (H, W) uint16 (0 = none), K (3, 3).

    distractor_boxes: [x, y, w, h] of each distractor shape's visible pixels (at least
    `MIN_DISTRACTOR_PIXELS`): the boxes a detector might confuse with an object, which
    calibration needs when the catalogue has a single object (no other object to confuse it with).
    """

    rgb: np.ndarray
    depth_mm: np.ndarray
    K: np.ndarray
    R_w2c: np.ndarray
    t_w2c: np.ndarray
    instances: list[InstanceView]
    distractor_boxes: tuple[tuple[int, int, int, int], ...] = ()


MIN_DISTRACTOR_PIXELS = 100


def look_at(eye: np.ndarray, target: np.ndarray, roll_rad: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """World -> camera (R (3, 3), t (3,)) of a camera at ``eye`` looking at ``target`` (z up, image y down)."""
    forward = np.asarray(target, np.float64) - np.asarray(eye, np.float64)
    forward /= np.linalg.norm(forward)
    up = np.array([0.0, 0.0, 1.0])
    if abs(forward @ up) > 0.999:  # looking straight down: any horizontal "up" will do
        up = np.array([0.0, 1.0, 0.0])
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    c, s = np.cos(roll_rad), np.sin(roll_rad)
    right, down = c * right + s * down, -s * right + c * down
    R = np.stack([right, down, forward])
    return R, -R @ np.asarray(eye, np.float64)


def sample_view(layout: Layout, cfg: ViewConfig, rng: np.random.Generator) -> ViewParams:
    """A camera on a sphere around the cluster centre (outside every keep-out sphere) and a light."""
    for _ in range(100):
        target = layout.centre + [*rng.normal(0, cfg.lookat_jitter_mm, 2), rng.uniform(*cfg.lookat_height_mm)]
        dist = rng.uniform(*cfg.distance_mm)
        el, az = np.deg2rad(rng.uniform(*cfg.elevation_deg)), rng.uniform(0, 2 * np.pi)
        eye = target + dist * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        ko = layout.keep_out
        if not len(ko) or np.all(np.linalg.norm(ko[:, :3] - eye, axis=1) > ko[:, 3] + 20.0):
            break
    R, t = look_at(eye, target, np.deg2rad(rng.uniform(-cfg.roll_max_deg, cfg.roll_max_deg)))
    lel, laz = np.deg2rad(rng.uniform(*cfg.light_elevation_deg)), rng.uniform(0, 2 * np.pi)
    light = np.array([np.cos(lel) * np.cos(laz), np.cos(lel) * np.sin(laz), np.sin(lel)])
    ambient, diffuse = float(rng.uniform(*cfg.ambient)), float(rng.uniform(*cfg.diffuse))
    tint, background = 1.0 - cfg.tint_strength * rng.random(3), rng.random(3) * 0.8
    # Drawn after the rest of the view, and only for ranges that vary: with the defaults nothing
    # is drawn, so every split rendered before these knobs is unchanged; with them a view's
    # pose and light are still the plain config's (the views after it in a scene shift).
    shiny = cfg.specular != (0.0, 0.0)
    specular, shininess, exposure, red, blue = (
        _draw(rng, r) for r in (cfg.specular, cfg.shininess if shiny else (40.0, 40.0), cfg.exposure, cfg.red_gain, cfg.blue_gain)
    )
    return ViewParams(
        R_c_w=R,
        t_c_w=t,
        light_dir=light,
        ambient=ambient,
        diffuse=diffuse,
        tint=tint,
        background=background,
        specular=specular,
        shininess=shininess,
        exposure=exposure,
        white_balance=(red, 1.0, blue),
    )


def _draw(rng: np.random.Generator, bounds: tuple[float, float]) -> float:
    """U(bounds), without a draw when the range is one value."""
    lo, hi = bounds
    return float(lo) if lo == hi else float(rng.uniform(lo, hi))


def _bbox(mask: np.ndarray) -> list[int]:
    rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
    if not len(rows):
        return [-1, -1, -1, -1]
    return [int(cols[0]), int(rows[0]), int(cols[-1] - cols[0] + 1), int(rows[-1] - rows[0] + 1)]


def _scene(parts: list[Part], nthreads: int) -> o3d.t.geometry.RaycastingScene:
    """A scene whose geometry id i is parts[i]."""
    scene = open3d().t.geometry.RaycastingScene(nthreads=nthreads)
    for i, part in enumerate(parts):
        gid = scene.add_triangles(part.vertices_w.astype(np.float32), part.faces.astype(np.uint32))
        if gid != i:
            raise RuntimeError(f"RaycastingScene gave geometry id {gid} to part {i}")
    return scene


class SceneRenderer:
    """Renders views of one layout; holds its ray-casting scenes (state reused across views)."""

    def __init__(self, layout: Layout, camera: CameraConfig, depth_cfg: DepthNoiseConfig, shadows: bool = True, nthreads: int = 0):
        self.layout, self.camera, self.depth_cfg = layout, camera, depth_cfg
        self.shadows, self.nthreads = shadows, nthreads
        self.K = camera.K
        # Open3D is imported by the first renderer, not by importing this module.
        self._o3d = open3d()
        self._invalid = self._o3d.t.geometry.RaycastingScene.INVALID_ID
        self._scene = _scene(layout.parts, nthreads)
        self._shadow_scene = _scene([p for p in layout.parts if p.casts_shadow], nthreads)
        self._instance_scenes: dict[int, o3d.t.geometry.RaycastingScene] = {}
        rows, cols = np.mgrid[0 : camera.height, 0 : camera.width].astype(np.float32)
        # Pixel centres at integer coordinates (OpenCV / BOP); z component 1 so t_hit is z-depth.
        self._dirs_cam = np.stack(
            [
                (cols - np.float32(camera.cx)) / np.float32(camera.fx),
                (rows - np.float32(camera.cy)) / np.float32(camera.fy),
                np.ones_like(rows),
            ],
            axis=-1,
        )
        self._inv_ray_norm = 1.0 / np.linalg.norm(self._dirs_cam.reshape(-1, 3), axis=1)
        self._rays = np.empty((camera.height * camera.width, 6), np.float32)

    def _cast(
        self, scene: o3d.t.geometry.RaycastingScene, view: ViewParams, window: tuple[slice, slice] | None = None
    ) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
        """Cast the pixel rays (inside ``window``): flat hit arrays, world directions (N, 3) f32, eye (3,).

        For the full image the directions live in a buffer that the next full-image cast overwrites.
        """
        eye = (-view.R_c_w.T @ view.t_c_w).astype(np.float32)
        if window is None:  # reuse one ray buffer for the full image
            rays = self._rays
            dirs = self._dirs_cam.reshape(-1, 3)
        else:
            dirs = self._dirs_cam[window].reshape(-1, 3)
            rays = np.empty((len(dirs), 6), np.float32)
        rays[:, :3] = eye
        dirs_w = rays[:, 3:]
        # R_w_c @ d for each row. einsum, not matmul: multithreaded OpenBLAS is ~50x slower on
        # (N, 3) @ (3, 3) on a busy 2-core machine.
        np.einsum("nc,cd->nd", dirs, view.R_c_w.astype(np.float32), out=dirs_w)
        out = scene.cast_rays(self._o3d.core.Tensor.from_numpy(rays), nthreads=self.nthreads)
        return {k: v.numpy() for k, v in out.items()}, dirs_w, eye

    def _full_mask(self, idx: int, view: ViewParams) -> tuple[np.ndarray, list[int] | None]:
        """Unoccluded silhouette (H, W) bool of instance ``idx`` and its unclipped bbox (None: use the mask's)."""
        inst = self.layout.instances[idx]
        if idx not in self._instance_scenes:
            self._instance_scenes[idx] = _scene([self.layout.parts[inst.part]], self.nthreads)
        h, w = self.camera.height, self.camera.width
        mask = np.zeros((h, w), bool)
        pc = np.einsum("ij,vj->vi", view.R_c_w, self.layout.parts[inst.part].vertices_w.astype(np.float64)) + view.t_c_w
        if np.any(pc[:, 2] <= 1.0):  # partly behind the camera: cast the whole image
            window, bbox = (slice(0, h), slice(0, w)), None
        else:
            u = self.camera.fx * pc[:, 0] / pc[:, 2] + self.camera.cx
            v = self.camera.fy * pc[:, 1] / pc[:, 2] + self.camera.cy
            c0, c1, r0, r1 = int(np.ceil(u.min())), int(np.floor(u.max())), int(np.ceil(v.min())), int(np.floor(v.max()))
            inside = c0 >= 0 and r0 >= 0 and c1 < w and r1 < h
            bbox = None if inside else [c0, r0, c1 - c0 + 1, r1 - r0 + 1]
            c0, r0, c1, r1 = max(c0, 0), max(r0, 0), min(c1, w - 1), min(r1, h - 1)
            if c1 < c0 or r1 < r0:
                return mask, bbox
            window = (slice(r0, r1 + 1), slice(c0, c1 + 1))
        hits, _, _ = self._cast(self._instance_scenes[idx], view, window)
        mask[window] = (hits["geometry_ids"] != self._invalid).reshape(mask[window].shape)
        return mask, bbox

    def _shade(
        self, hits: dict[str, np.ndarray], hit: np.ndarray, dirs_w: np.ndarray, eye: np.ndarray, view: ViewParams
    ) -> tuple[np.ndarray, np.ndarray]:
        """Lambertian colour (N, 3) f32 of the hit rays ``hit`` (N,) and |cos| of their incidence (N,)."""

        def take(a: np.ndarray) -> np.ndarray:  # a view when every ray hit (rooms with walls)
            return a if every else a[hit]

        every = bool(hit.all())
        g, prim, uvs, d = take(hits["geometry_ids"]), take(hits["primitive_ids"]), take(hits["primitive_uvs"]), take(dirs_w)
        points = eye + take(hits["t_hit"])[:, None] * d
        face_n = take(hits["primitive_normals"]).copy()
        face_n *= np.where(np.einsum("nc,nc->n", face_n, d) > 0, np.float32(-1), np.float32(1))[:, None]  # to camera
        bary = np.stack([1.0 - uvs[:, 0] - uvs[:, 1], uvs[:, 0], uvs[:, 1]], axis=1)
        albedo = np.empty((len(g), 3), np.float32)
        normal = face_n.copy()
        for k in np.unique(g):
            sel = np.flatnonzero(g == k)
            part = self.layout.parts[int(k)]
            if part.obj is not None:
                albedo[sel] = surface_colors(part.obj, prim[sel], bary[sel])
            elif part.solid is not None:
                albedo[sel] = part.solid
            else:
                tex = part.planar  # (S, S, 3), S a power of two: tile by masking the texel index
                assert tex is not None, "a part has a model, a solid colour or a planar texture"
                size = tex.shape[0]
                scale = (part.planar_basis.T * (size / part.tile_mm)).astype(np.float32)
                texel = (np.einsum("nc,cd->nd", points[sel], scale) + np.float32(2**20)).astype(np.int32)  # offset: truncate >= 0
                texel &= size - 1
                albedo[sel] = tex.reshape(-1, 3)[texel[:, 1] * size + texel[:, 0]]
            if part.normals_w is not None:
                n = np.einsum("nk,nkc->nc", bary[sel], part.normals_w[part.faces[prim[sel]]])
                n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-9)
                # Interpolated normals may face away at silhouettes; keep them on the camera's side.
                n *= np.where(np.einsum("nc,nc->n", n, face_n[sel]) < 0, np.float32(-1), np.float32(1))[:, None]
                normal[sel] = n
        light = view.light_dir.astype(np.float32)
        lambert = np.clip(np.einsum("nc,c->n", normal, light), 0.0, None)
        lit = np.flatnonzero(lambert > 0)
        if lit.size and self.shadows:
            origins = points[lit] + face_n[lit]  # 1 mm off the surface against self-shadowing
            rays = np.concatenate([origins, np.broadcast_to(light, origins.shape)], axis=1)
            shadowed = self._shadow_scene.test_occlusions(self._o3d.core.Tensor(rays), nthreads=self.nthreads).numpy()
            lambert[lit[shadowed]] = 0.0
        gain = (view.ambient + view.diffuse * lambert)[:, None] * view.tint.astype(np.float32)
        inv_norm = take(self._inv_ray_norm)
        cos_inc = np.abs(np.einsum("nc,nc->n", face_n, d)) * inv_norm
        colour = albedo * gain
        if view.specular > 0:
            # Blinn-Phong: a white highlight where the normal bisects the light and the eye
            # (shadowed pixels have lambert 0 and get none).
            half = light[None, :] - d * inv_norm[:, None]
            half /= np.maximum(np.linalg.norm(half, axis=1, keepdims=True), 1e-9)
            highlight = np.clip(np.einsum("nc,nc->n", normal, half), 0.0, None) ** np.float32(view.shininess)
            colour += (np.float32(view.specular) * highlight * (lambert > 0))[:, None] * view.tint.astype(np.float32)
        return colour, cos_inc

    def render(self, view: ViewParams, rng: np.random.Generator, rgb_noise_std: float = 2.0) -> Frame:
        """Render one view: RGB with shading and noise, Kinect-like depth, and per-instance ground truth."""
        h, w = self.camera.height, self.camera.width
        hits, dirs_w, eye = self._cast(self._scene, view)
        hit = hits["geometry_ids"] != self._invalid
        colour, cos_inc = self._shade(hits, hit, dirs_w, eye, view)
        image = np.empty((h * w, 3), np.float32)
        image[:] = view.background
        image[hit] = colour
        camera = np.float32(255.0 * view.exposure) * np.asarray(view.white_balance, np.float32)
        image = image * camera + rng.standard_normal(image.shape, dtype=np.float32) * np.float32(rgb_noise_std)
        rgb = np.clip(np.rint(image), 0, 255).astype(np.uint8).reshape(h, w, 3)
        z = np.where(hit, hits["t_hit"], 0.0).astype(np.float32).reshape(h, w)
        cos_map = np.zeros(h * w, np.float32)
        cos_map[hit] = cos_inc
        depth = kinect_depth(z, cos_map.reshape(h, w), self.depth_cfg, rng, saturated=rgb.max(axis=2) >= 250)
        gid = hits["geometry_ids"].reshape(h, w)
        instances = []
        for idx, inst in enumerate(self.layout.instances):
            mask, bbox_obj = self._full_mask(idx, view)
            visib = gid == inst.part
            mask |= visib  # float round-off between the two scenes must not leave visible pixels outside
            n_all, n_visib = int(mask.sum()), int(visib.sum())
            instances.append(
                InstanceView(
                    obj_id=inst.obj_id,
                    R_m2c=view.R_c_w @ inst.R_wo,
                    t_m2c=view.R_c_w @ inst.t_wo + view.t_c_w,
                    mask=mask,
                    mask_visib=visib,
                    bbox_obj=bbox_obj if bbox_obj is not None else _bbox(mask),
                    bbox_visib=_bbox(visib),
                    px_count_all=n_all,
                    px_count_valid=int((mask & (depth > 0)).sum()),
                    px_count_visib=n_visib,
                    visib_fract=n_visib / n_all if n_all else 0.0,
                )
            )
        distractors = []
        for k, part in enumerate(self.layout.parts):
            # Distractors are the solid-coloured parts (objects carry `obj`, the room a planar texture).
            if part.obj is None and part.solid is not None and (seen := gid == k).sum() >= MIN_DISTRACTOR_PIXELS:
                x, y, bw, bh = _bbox(seen)
                distractors.append((x, y, bw, bh))
        return Frame(
            rgb=rgb,
            depth_mm=depth,
            K=self.K.copy(),
            R_w2c=view.R_c_w,
            t_w2c=view.t_c_w,
            instances=instances,
            distractor_boxes=tuple(distractors),
        )
