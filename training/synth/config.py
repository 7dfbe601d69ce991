"""Typed configuration of the synthetic scene renderer: the one place for its defaults."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

__all__ = ["CameraConfig", "DepthNoiseConfig", "LayoutConfig", "SynthConfig", "ViewConfig"]

Range = tuple[float, float]
IntRange = tuple[int, int]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    @model_validator(mode="after")
    def _ranges_ordered(self) -> _Strict:
        for name, value in self:
            if isinstance(value, tuple) and len(value) == 2 and all(isinstance(v, (int, float)) for v in value):
                if value[0] > value[1]:
                    raise ValueError(f"{name}: range {value} has min > max")
        return self


class CameraConfig(_Strict):
    """Pinhole intrinsics and image size; defaults are the LM-O camera (BOP ``lmo/camera.json``)."""

    width: int = Field(640, gt=0)
    height: int = Field(480, gt=0)
    fx: float = Field(572.4114, gt=0)
    fy: float = Field(573.57043, gt=0)
    cx: float = 325.2611
    cy: float = 242.04899

    @property
    def K(self) -> np.ndarray:
        """(3, 3) float64 intrinsics."""
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], dtype=np.float64)

    @classmethod
    def from_bop_json(cls, path: str | Path) -> CameraConfig:
        """Read a BOP ``camera.json`` (fx, fy, cx, cy, width, height)."""
        data = json.loads(Path(path).read_text())
        return cls(**{k: data[k] for k in ("width", "height", "fx", "fy", "cx", "cy")})

    def scaled(self, width: int, height: int) -> CameraConfig:
        """The same field of view at another resolution (for small test renders)."""
        sx, sy = width / self.width, height / self.height
        return CameraConfig(
            width=width, height=height, fx=self.fx * sx, fy=self.fy * sy, cx=(self.cx + 0.5) * sx - 0.5, cy=(self.cy + 0.5) * sy - 0.5
        )


class LayoutConfig(_Strict):
    """What is on the table and how it rests there (lengths in mm, angles in degrees)."""

    objects_per_scene: IntRange = (3, 8)
    second_instance_prob: float = Field(0.2, ge=0, le=1, description="chance that one object appears twice")
    distractors_per_scene: IntRange = (2, 6)
    placement_radius_mm: Range = (120.0, 280.0)
    distractor_radius_factor: float = Field(1.6, ge=1, description="distractors spread this much wider")
    overlap_slack_mm: float = Field(10.0, ge=0, description="footprints may overlap this much")
    tilt_max_deg: float = Field(15.0, ge=0, le=90)
    free_rotation_prob: float = Field(0.25, ge=0, le=1, description="uniform random rotation instead of upright")
    # A heap instead of a spread: the objects drop one after another around the table's centre and
    # rest on what they first touch (the table, earlier objects, a bin's rim), as in a bin.
    pile_prob: float = Field(0.0, ge=0, le=1, description="chance that a scene's objects are heaped rather than spread")
    pile_radius_mm: Range = Field((100.0, 200.0), description="objects drop within this radius of the heap's centre")
    bin_prob: float = Field(0.0, ge=0, le=1, description="chance that a heap lies in an open box")
    bin_height_mm: Range = Field((60.0, 180.0), description="height of the box's walls")
    distractor_size_mm: Range = (25.0, 150.0)
    table_size_mm: Range = (700.0, 1600.0)
    table_height_mm: Range = (650.0, 800.0)
    walls_prob: float = Field(0.7, ge=0, le=1, description="else the background is empty (no depth)")
    wall_margin_mm: Range = (200.0, 1500.0)


class ViewConfig(_Strict):
    """Camera placement and lighting of each view."""

    distance_mm: Range = (350.0, 1500.0)
    elevation_deg: Range = (0.0, 90.0)
    roll_max_deg: float = Field(10.0, ge=0, le=180)
    lookat_jitter_mm: float = Field(40.0, ge=0)
    lookat_height_mm: Range = (10.0, 80.0)
    ambient: Range = (0.3, 0.6)
    diffuse: Range = (0.5, 0.9)
    light_elevation_deg: Range = (25.0, 90.0)
    shadows: bool = True
    rgb_noise_std: float = Field(2.0, ge=0, description="Gaussian pixel noise, in 0-255 units")
    tint_strength: float = Field(0.15, ge=0, lt=1, description="each colour channel of the light is scaled by 1 - this x U(0, 1)")
    # What a real camera adds to the light (docs/data.md, "Real sensor vs renders"); the defaults
    # leave the image as lit.
    specular: Range = Field((0.0, 0.0), description="white Blinn-Phong highlight strength per view (0: matte)")
    shininess: Range = Field((20.0, 60.0), description="Blinn-Phong exponent per view")
    exposure: Range = Field((1.0, 1.0), description="gain on the lit image before it clips at 255 (> 1 saturates highlights)")
    red_gain: Range = Field((1.0, 1.0), description="camera white balance: the red channel's gain per view")
    blue_gain: Range = Field((1.0, 1.0), description="camera white balance: the blue channel's gain per view")
    min_visible_objects: int = Field(1, ge=0, description="views with fewer objects >= 10 % visible are redrawn")
    max_view_attempts: int = Field(20, ge=1)


class DepthNoiseConfig(_Strict):
    """Kinect-like depth artefacts; sigma(z) = axial_base_mm + axial_quad_per_mm * z^2 (mm)."""

    axial_base_mm: float = Field(1.5, ge=0)
    axial_quad_per_mm: float = Field(2.85e-6, ge=0)
    grazing_deg: float = Field(80.0, gt=0, le=90, description="drop where normal vs ray exceeds this")
    edge_rel: float = Field(0.03, ge=0, description="depth jump / depth counted as an edge")
    edge_min_mm: float = Field(15.0, ge=0)
    edge_drop_prob: float = Field(0.85, ge=0, le=1)
    edge_ring_drop_prob: float = Field(0.3, ge=0, le=1, description="for pixels next to an edge")
    edge_ring_px: int = Field(1, ge=1, le=8, description="how far from an edge the ring reaches")
    saturated_drop_prob: float = Field(
        0.0, ge=0, le=1, description="pixels whose image is saturated (a channel >= 250: specular, white) lose depth with this probability"
    )
    blobs: IntRange = (0, 10)
    blob_radius_px: Range = (1.5, 6.0)
    pixel_dropout_prob: float = Field(0.002, ge=0, le=1)
    min_depth_mm: float = Field(200.0, ge=0)
    max_depth_mm: float = Field(4000.0, gt=0)


class SynthConfig(_Strict):
    """Everything the renderer needs besides the object catalogue and the seed."""

    camera: CameraConfig = CameraConfig()
    layout: LayoutConfig = LayoutConfig()
    view: ViewConfig = ViewConfig()
    depth: DepthNoiseConfig = DepthNoiseConfig()
    frames_per_scene: int = Field(25, ge=1)
