"""Fallback crop centres (`fcgf6d.crops.fallback_centres`) on hand-made depth layouts, and the
settings that choose them."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from fcgf6d.crops import fallback_centres
from fcgf6d.estimator import EstimatorConfig
from fcgf6d.geometry import backproject

pytestmark = pytest.mark.unit

K = np.array([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])
BOX = (300.0, 200.0, 40.0, 40.0)  # x, y, w, h


def _cloud(depth_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    cloud = backproject(depth_mm, K, 1.0)
    return cloud.points_mm, cloud.pixels


def _layout(front_mm: float, back_mm: float, front_cols: slice) -> np.ndarray:
    """A 480x640 depth map: `back_mm` everywhere, `front_mm` in the box's rows at `front_cols`."""
    depth = np.full((480, 640), back_mm, np.float32)
    depth[200:240, front_cols] = front_mm
    return depth


def test_the_deep_band_finds_an_object_behind_an_occluder() -> None:
    """60 % of the box is an occluder at 500 mm, 40 % the object at 800 mm: the box's median lies
    on the occluder, the median of the deeper half of the box on the object."""
    points_mm, pixels = _cloud(_layout(500.0, 800.0, slice(300, 324)))
    (deep,) = fallback_centres(points_mm, pixels, BOX, K, 100.0, ray_quantiles=[], depth_bands=[(0.5, 1.0)])
    in_box = points_mm[(pixels[:, 0] >= 200) & (pixels[:, 0] < 240) & (pixels[:, 1] >= 300) & (pixels[:, 1] < 340)]
    assert np.median(in_box[:, 2]) == pytest.approx(500.0)
    assert deep[2] == pytest.approx(800.0)
    # On the object's columns (324-339 px), not the box's middle.
    assert 324 <= deep[0] / deep[2] * K[0, 0] + K[0, 2] <= 340


def test_the_ray_guess_lies_on_the_box_centre_ray_a_quarter_diameter_behind_the_quantile_depth() -> None:
    points_mm, pixels = _cloud(_layout(600.0, 900.0, slice(300, 320)))
    quantiles = [0.25, 0.75]
    centres = fallback_centres(points_mm, pixels, BOX, K, 80.0, ray_quantiles=quantiles, depth_bands=[(0.0, 0.5)])
    assert len(centres) == 3  # rays first, then bands
    for centre, expected_depth in zip(centres[:2], (600.0 + 20.0, 900.0 + 20.0)):
        assert centre[2] == pytest.approx(expected_depth)
        u, v = centre[0] / centre[2] * K[0, 0] + K[0, 2], centre[1] / centre[2] * K[1, 1] + K[1, 2]
        assert (u, v) == pytest.approx((320.0, 220.0))
    assert centres[2][2] == pytest.approx(600.0)  # the front half of the box's depths


def test_a_box_without_points_gives_no_centres_and_bad_shapes_are_named() -> None:
    points_mm, pixels = _cloud(_layout(600.0, 900.0, slice(300, 320)))
    assert fallback_centres(points_mm, pixels, (700.0, 10.0, 20.0, 20.0), K, 80.0, [0.5], [(0.5, 1.0)]) == []
    with pytest.raises(ValueError, match=r"\(N, 3\).*\(5, 2\)"):
        fallback_centres(points_mm[:5, :2], pixels[:5], BOX, K, 80.0, [0.5], [(0.5, 1.0)])


def test_fallback_settings_are_checked_at_load() -> None:
    cfg = EstimatorConfig.model_validate({"fallback": True, "fallback_depth_bands": [[0.4, 1.0]], "fallback_ray_quantiles": []})
    assert cfg.fallback_depth_bands == [(0.4, 1.0)] and cfg.fallback_ray_quantiles == []
    with pytest.raises(ValidationError, match="lo < hi"):
        EstimatorConfig(fallback_depth_bands=[(0.8, 0.5)])
    with pytest.raises(ValidationError, match="less than or equal to 1"):
        EstimatorConfig(fallback_ray_quantiles=[1.5])
