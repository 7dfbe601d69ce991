"""Registration of object model points onto scene points from feature correspondences.

``register(src, dst, pairs, cfg)`` runs RANSAC with one of two backends (``cfg.backend``):
``"open3d"`` (Open3D's correspondence RANSAC, the reference) or ``"torch"`` (a batched RANSAC
that samples and scores thousands of hypotheses per tensor operation, on the CPU or a GPU), then
refits the best hypothesis by least squares on its inliers. ``refine_icp`` polishes a pose against
the full scene; ``visible_surface_agreement``, ``pose_evidence``, ``confidence_features`` and
``ConfidenceModel`` turn a pose into a calibrated confidence.
"""

from .config import Registration, RegistrationConfig, failed_registration
from .confidence import ConfidenceModel, roc_auc
from .appearance import depth_normals
from .evidence import (
    EVIDENCE_REVISION,
    FEATURE_NAMES,
    FEATURE_SIGNS,
    GEOMETRIC_FEATURE_NAMES,
    Observation,
    PoseEvidence,
    confidence_features,
    features_from_evidence,
    outline_evidence,
    point_spacing_mm,
    pose_evidence,
    visible_surface_agreement,
)
from .icp import IcpResult, refine_icp
from .kabsch import kabsch
from .register import refit_batch, register, register_hypotheses

__all__ = [
    "EVIDENCE_REVISION",
    "FEATURE_NAMES",
    "FEATURE_SIGNS",
    "GEOMETRIC_FEATURE_NAMES",
    "ConfidenceModel",
    "Observation",
    "depth_normals",
    "IcpResult",
    "PoseEvidence",
    "Registration",
    "RegistrationConfig",
    "confidence_features",
    "failed_registration",
    "features_from_evidence",
    "kabsch",
    "outline_evidence",
    "point_spacing_mm",
    "pose_evidence",
    "refine_icp",
    "refit_batch",
    "register",
    "register_hypotheses",
    "roc_auc",
    "visible_surface_agreement",
]
