"""A synthetic RGB-D frame (a table plane with a box on it) to warm a model up before serving it.

The first pass through the scene network builds kernel maps and allocates device memory; doing
it before /readyz turns 200 keeps that cost off the first client request, and it proves that the
loaded version actually runs (a version whose warm-up fails is refused) and, with the version's
probe poses, that it answers what it answered when it was published.
"""

from __future__ import annotations

import time

import numpy as np

from fcgf6d.estimator import EstimateResult, Frame, PoseEstimator
from fcgf6d.geometry import intrinsics_matrix
from fcgf6d.probes import Probe, probe_disagreements

__all__ = ["WarmupError", "synthetic_frame", "warm_up"]

# LM-O / Kinect-like intrinsics at 640 x 480.
_FX, _FY, _CX, _CY = 572.4114, 573.57043, 325.2611, 242.04899


class WarmupError(RuntimeError):
    """The model ran but returned something unusable (non-finite or non-rotation poses)."""


def synthetic_frame(width: int = 640, height: int = 480, seed: int = 0) -> Frame:
    """A tilted plane ~0.8 m away with a 120 x 80 x 60 mm box on it, textured with noise.

    Returns:
        Frame with rgb (height, width, 3) uint8, depth (height, width) uint16 mm, K (3, 3).
    """
    if width < 16 or height < 16:
        raise ValueError(f"synthetic_frame needs at least 16 x 16 pixels, got {width} x {height}")
    rng = np.random.default_rng(seed)
    sx, sy = width / 640.0, height / 480.0
    K = intrinsics_matrix(_FX * sx, _FY * sy, _CX * sx, _CY * sy)
    rows, cols = np.mgrid[0:height, 0:width].astype(np.float64)
    # Plane z = 800 + 0.4 * y_cam (tilted away towards the image bottom): solve per pixel ray.
    ray_y = (rows - K[1, 2]) / K[1, 1]
    z = 800.0 / (1.0 - 0.4 * ray_y)
    # The box: a raised block in the image centre, 60 mm closer to the camera.
    box = (np.abs(cols - width / 2) < 0.12 * width) & (np.abs(rows - height / 2) < 0.1 * height)
    z = np.where(box, z - 60.0, z)
    depth = np.clip(np.round(z + rng.normal(0.0, 1.0, z.shape)), 0, 65535).astype(np.uint16)
    rgb = rng.integers(60, 200, size=(height, width, 3), dtype=np.uint8)
    rgb[box] = (200, 60, 40)
    return Frame(rgb=rgb, depth=depth, K=K, depth_scale=1.0)


def _check(result: EstimateResult) -> None:
    for pose in result.poses:
        R, t = np.asarray(pose.R, np.float64), np.asarray(pose.t, np.float64)
        if R.shape != (3, 3) or t.shape != (3,) or not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
            raise WarmupError(f"warm-up pose of object {pose.object_id} is not finite: R={R.tolist()}, t={t.tolist()}")
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-3):
            raise WarmupError(f"warm-up pose of object {pose.object_id} has a non-orthonormal R")
        if not 0.0 <= pose.confidence <= 1.0:
            raise WarmupError(f"warm-up confidence {pose.confidence} is outside [0, 1]")


def warm_up(estimator: PoseEstimator, seed: int = 0, probes: list[Probe] | None = None, min_agreeing: int = 0) -> float:
    """Compute every object's look-alike turns, run the synthetic frame through the estimator
    (network and one object's registration), then the version's probes (`fcgf6d.probes`), of
    which `min_agreeing` must agree.

    Returns:
        The warm-up time in ms.

    Raises:
        WarmupError: the result is unusable, or fewer probes agree than `min_agreeing`; any
            exception of the estimator propagates.
    """
    start = time.perf_counter()
    objects = sorted(estimator.bundle.objects)
    if not objects:
        raise WarmupError("the model has no objects")
    if estimator.cfg.look_alike_margin is not None:
        # Each object's look-alike turns (0.1-0.3 s each on the 2-core CPU), so that no
        # object's first request pays for them (the bundle keeps them).
        for object_id in objects:
            estimator.bundle.look_alikes(object_id)
    result = estimator.estimate(synthetic_frame(seed=seed), objects=objects[:1], max_instances=1)
    _check(result)
    if probes:
        problems = probe_disagreements(estimator, probes)
        if len(probes) - len(problems) < min_agreeing:
            raise WarmupError(
                f"{len(problems)} of {len(probes)} probe poses disagree with what the version answered at publish time "
                f"(at least {min_agreeing} must agree): {'; '.join(problems)}; its networks or object cache do not belong together"
            )
    return (time.perf_counter() - start) * 1e3
