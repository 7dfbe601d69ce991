"""FCGF6D core: geometry, sparse convolution, networks, matching, registration, metrics.

The public face of the package, for scripts and notebooks:

    from fcgf6d import Detection, EstimatorConfig, Frame, ModelBundle, PoseEstimator

    estimator = PoseEstimator(bundle)                 # a ModelBundle (training.evaluate.load_bundle_from_store)
    result = estimator.estimate(Frame(rgb, depth, K), detections=[Detection(1, (x, y, w, h))])

    # The stages apart (one scene, several solves): a PoseRequest, resolved once, carried through.
    request = estimator.request(objects=[1, 5], detections=[Detection(1, (x, y, w, h))])
    scene = estimator.prepare(Frame(rgb, depth, K), request)
    poses, not_found, timings = estimator.solve(scene)              # or solve(scene, None, request.part([5]))

The names load lazily (PEP 562), so that ``import fcgf6d.geometry`` does not pull in torch and
the networks; type checkers see them through the imports below. docs/ARCHITECTURE.md lists every
module's contract.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from fcgf6d.bundle import ModelBundle, ObjectEntry, PreprocessConfig
    from fcgf6d.estimator import PoseEstimator
    from fcgf6d.estimator_config import EstimatorConfig
    from fcgf6d.frames import Cancelled, Detection, EstimateResult, Frame, PoseResult
    from fcgf6d.metrics import add, add_or_adds, adds
    from fcgf6d.passes import DeviceQueue, InlinePasses
    from fcgf6d.pose_request import PoseRequest
    from fcgf6d.registration import ConfidenceModel, RegistrationConfig, register

_EXPORTS: dict[str, str] = {
    "ModelBundle": "fcgf6d.bundle",
    "ObjectEntry": "fcgf6d.bundle",
    "PreprocessConfig": "fcgf6d.bundle",
    "PoseEstimator": "fcgf6d.estimator",
    "EstimatorConfig": "fcgf6d.estimator_config",
    "Cancelled": "fcgf6d.frames",
    "Detection": "fcgf6d.frames",
    "EstimateResult": "fcgf6d.frames",
    "Frame": "fcgf6d.frames",
    "PoseResult": "fcgf6d.frames",
    "add": "fcgf6d.metrics",
    "add_or_adds": "fcgf6d.metrics",
    "adds": "fcgf6d.metrics",
    "DeviceQueue": "fcgf6d.passes",
    "InlinePasses": "fcgf6d.passes",
    "PoseRequest": "fcgf6d.pose_request",
    "ConfidenceModel": "fcgf6d.registration",
    "RegistrationConfig": "fcgf6d.registration",
    "register": "fcgf6d.registration",
}

__all__ = [
    "Cancelled",
    "ConfidenceModel",
    "DeviceQueue",
    "Detection",
    "EstimateResult",
    "EstimatorConfig",
    "Frame",
    "InlinePasses",
    "ModelBundle",
    "ObjectEntry",
    "PoseRequest",
    "PoseEstimator",
    "PoseResult",
    "PreprocessConfig",
    "RegistrationConfig",
    "add",
    "add_or_adds",
    "adds",
    "register",
]


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'fcgf6d' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later lookups skip this function
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *__all__])
