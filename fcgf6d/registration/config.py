"""Configuration and result types of the correspondence registration."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

__all__ = ["RegistrationConfig", "Registration", "failed_registration"]


class RegistrationConfig(BaseModel):
    """How ``register`` runs RANSAC over feature correspondences.

    Both backends sample ``max_iterations`` 3-point hypotheses at most, reject those whose edge
    lengths disagree (``edge_length_ratio``; compatible triples of the torch backend pass an
    absolute check instead, see ``sampling``) or whose own points do not land within
    ``inlier_distance_mm``, score the rest, and stop early once ``confidence`` is reached
    (Open3D's rule: ``log(1 - confidence) / log(1 - w^3)`` hypotheses for the best
    correspondence inlier ratio w so far). The torch backend scores a hypothesis by its
    correspondences within ``inlier_distance_mm``; Open3D by the share of all source points with
    a destination point that close (a KD-tree query per point). The best hypothesis is then refit
    by least squares on its correspondence inliers, ``refit_iterations`` rounds at most.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    backend: Literal["open3d", "torch"] = "torch"
    inlier_distance_mm: float = Field(4.0, gt=0, description="2 voxels of 2 mm by default")
    # The defaults of the knobs the estimator shares are production's (EstimatorConfig reads them
    # from here): most searches stop earlier (RANSAC's adaptive bound), see EstimatorConfig.
    max_iterations: int = Field(1_500, ge=1, description="hypotheses sampled at most")
    confidence: float = Field(0.999, gt=0, lt=1)
    edge_length_ratio: float = Field(0.95, ge=0, lt=1)
    seed: int = 0
    refit_iterations: int = Field(5, ge=0, description="least-squares refit rounds on the inliers at most")
    min_inliers: int = Field(6, ge=3, description="fewer inliers than this: ok=False")
    hypotheses: int = Field(
        8,
        ge=1,
        le=64,
        description="distinct refit poses `register_hypotheses` returns for verification (torch backend; Open3D gives its one)",
    )
    # Torch backend only.
    sampling: Literal["uniform", "compatible"] = Field(
        "compatible",
        description="how triples are drawn: uniformly (the paper, Open3D), or each point among the "
        "correspondences whose distances to the others agree between source and destination "
        "(fcgf6d.registration.sampling; for inlier ratios of a few per cent)",
    )
    compatibility_mm: float | None = Field(
        None, gt=0, description="largest pairwise-distance change of a compatible pair; None: 2 x inlier distance"
    )
    device: str | None = Field(None, description="None: the device of the point tensors (CPU for numpy)")
    batch_size: int | None = Field(
        None,
        ge=1,
        description="largest batch of hypotheses (batches start at 256 and double); None: 2,048 on the CPU, 65,536 on CUDA",
    )
    budget_mb: float = Field(32.0, gt=0, description="largest (hypotheses, correspondences) scoring tile")


@dataclass(frozen=True)
class Registration:
    """A rigid transform from object (source) points to scene (destination) points.

    Attributes:
        R: (3, 3) float64 rotation, ``p_dst = R @ p_src + t``.
        t: (3,) float64 translation in mm.
        inlier_pairs: (L,) int64 indices into the ``pairs`` given to ``register``.
        inlier_count: L.
        inlier_ratio: L / K, K the number of pairs.
        rmse_mm: root mean square residual of the inliers (0 when there are none).
        iterations: hypotheses sampled (for Open3D an estimate from its stopping rule).
        ok: False for too few pairs or inliers, degenerate geometry, or no valid hypothesis;
            the pose is then the identity.
        backend: which implementation ran.
    """

    R: np.ndarray
    t: np.ndarray
    inlier_pairs: np.ndarray
    inlier_count: int
    inlier_ratio: float
    rmse_mm: float
    iterations: int
    ok: bool
    backend: str

    @property
    def transform(self) -> np.ndarray:
        """(4, 4) float64 homogeneous matrix of the pose."""
        out = np.eye(4)
        out[:3, :3], out[:3, 3] = self.R, self.t
        return out


def failed_registration(backend: str, iterations: int = 0) -> Registration:
    """The ok=False result: identity pose, no inliers."""
    return Registration(
        R=np.eye(3),
        t=np.zeros(3),
        inlier_pairs=np.zeros(0, dtype=np.int64),
        inlier_count=0,
        inlier_ratio=0.0,
        rmse_mm=0.0,
        iterations=iterations,
        ok=False,
        backend=backend,
    )
