"""`EstimatorConfig`: the estimator's run-time knobs (preprocessing comes from the checkpoint)."""

from __future__ import annotations

import json
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from fcgf6d.proposals import ProposalConfig
from fcgf6d.registration import RegistrationConfig

__all__ = ["MAX_PROPOSALS", "RETIRED_SETTINGS", "EstimatorConfig", "changed_settings", "merge_settings", "parse_estimator_settings"]

MAX_PROPOSALS = 16  # an object's proposals at most, however many instances it is asked for
# Settings earlier versions had, with the value that means what this version does: a manifest (or
# service setting) that gives that value still loads, any other is refused by name.
RETIRED_SETTINGS: dict[str, Any] = {"recentre": False, "recentre_min_shift": 0.0, "proposal_recentre": False}


class EstimatorConfig(BaseModel):
    """Run-time knobs of the estimator; preprocessing itself comes from the checkpoint.

    The defaults are production's search (`lmo@21`): the one place they are written, with the
    RANSAC knobs taken from `RegistrationConfig` and the proposal ones in `ProposalConfig`. A
    checkpoint's manifest (`estimator`) records what differs for that model, and the service's
    settings (`POSE_ESTIMATOR__*`) win over both, field by field. How each default was chosen, and
    what older versions ran with, is in docs/estimator_settings.md.
    """

    model_config = ConfigDict(extra="forbid")

    registration_backend: str = Field("torch", pattern="^(torch|open3d)$")
    ransac_iterations: int = Field(RegistrationConfig.model_fields["max_iterations"].default, ge=10)
    inlier_voxels: float = Field(2.0, gt=0, description="RANSAC inlier distance in voxels")
    matching_budget_mb: float = Field(64.0, gt=0)
    # A request's crops (and the waiting passes of other requests) go through in passes of at
    # most this many points, so that a 64-box request's activations cannot take gigabytes at once
    # (docs/service.md, "Cost model"). A bigger cloud goes alone.
    network_pass_points: int = Field(120_000, ge=1)
    # 1 = mutual nearest neighbours (the paper); k > 1 keeps each object point's k nearest scene points.
    matching_top_k: int = Field(8, ge=1)
    # > 1: RANSAC keeps this many distinct poses and the most confident one wins; 1: most inliers (paper).
    hypotheses: int = Field(RegistrationConfig.model_fields["hypotheses"].default, ge=1, le=64)
    # With refine: ICP on this many of the most confident candidates; the best refined one wins.
    refine_hypotheses: int = Field(64, ge=1, le=64)
    # "compatible": RANSAC draws distance-compatible triples (fcgf6d.registration.sampling).
    sampling: Literal["uniform", "compatible"] = RegistrationConfig.model_fields["sampling"].default
    # The confidence features a scored pose computes: those the checkpoint's confidence model
    # uses ("model": the service; a feature it does not name holds its no-evidence value), or
    # every one (`FEATURE_NAMES`: calibration collects them all to fit a new model).
    evidence_features: Literal["model", "all"] = "model"
    # Searches run at once in threads (matching, RANSAC and verification of one region each),
    # beside the network passes of the device thread (docs/ARCHITECTURE.md, "One request").
    solve_threads: int = Field(2, ge=1, le=64)
    # While a request is alone, a round's crops go through the network in this many consecutive
    # passes, so that the searches of the first overlap the pass of the rest; one search thread
    # works while a pass runs, the others join once the passes are back (`SearchThreads.map`'s
    # `after`; docs/benchmarks.md, "Round 0 in three passes"). Beside another request: one pass.
    crop_passes: int = Field(3, ge=1, le=16)
    # Alone on a device thread, a request sends the next proposal crop of each unsettled object
    # ahead, as a pass the device runs only when idle (`fcgf6d.search_rounds`, module doc).
    prefetch_proposals: bool = True
    # A crop whose pose scores below the calibrated threshold is searched again at other centres
    # of its box (`fcgf6d.crops.fallback_centres`); the most confident pose wins.
    fallback: bool = True
    fallback_ray_quantiles: list[Annotated[float, Field(ge=0, le=1)]] = [0.5]
    fallback_depth_bands: list[tuple[Annotated[float, Field(ge=0, le=1)], Annotated[float, Field(ge=0, le=1)]]] = [(0.5, 1.0)]
    icp_iterations: int = Field(30, ge=1)
    icp_distance_voxels: float = Field(2.0, gt=0)
    # Objects asked for without a box, on checkpoints trained on crops: searched in crops around
    # their proposals (`fcgf6d.proposals`), best-ranked first, the next one only while the best
    # pose so far scores below `proposal_stop_confidence`. False: the whole-scene sample.
    proposals: bool = True
    proposals_per_object: int = Field(3, ge=1, le=MAX_PROPOSALS)
    # Colour cannot rank a grey-ish object's candidates (`fcgf6d.proposals.is_neutral`): it gets more.
    proposals_per_neutral_object: int = Field(5, ge=1, le=MAX_PROPOSALS)
    proposal_stop_confidence: float = Field(0.95, ge=0, le=1)
    # An object asked for k > 1 instances gets k times its proposals (at most MAX_PROPOSALS, every
    # one searched): each proposal is one candidate instance.
    proposals_per_instance: bool = True
    # A later-ranked proposal is searched only when its colour evidence (the sum of clipped
    # log-ratios, `fcgf6d.proposals`) reaches this; the first-ranked one always.
    proposal_min_score: float = -50.0
    # Scene exclusion among the objects searched without boxes (`fcgf6d.exclusion`): two chosen
    # poses may not claim more than this share of the smaller one's depth-agreeing surface when
    # one reaches `proposal_exclusion_confidence` (ranking confidence). None: off.
    proposal_exclusion_share: float | None = Field(0.2, gt=0, le=1)
    proposal_exclusion_confidence: float = Field(0.7, ge=0, le=1)
    proposal: ProposalConfig = ProposalConfig()
    # Choose an object's instances among its regions' poses, settle its proposal search and
    # exclude overlapping box-free poses by the reported (calibrated) confidence, not by the
    # ranking one each region's search runs on (where a checkpoint has both).
    choose_by_reported: bool = True
    # A reported pose is replaced by a turned look-alike (`fcgf6d.look_alikes`) whose colours
    # correlate with the image by at least this much more; None: poses are reported as found.
    look_alike_margin: float | None = Field(0.1, gt=0, le=2)
    seed: int = 0

    @model_validator(mode="before")
    @classmethod
    def _retired(cls, data: Any) -> Any:
        if not isinstance(data, dict) or not RETIRED_SETTINGS.keys() & data.keys():
            return data
        asked = {k: data[k] for k in RETIRED_SETTINGS if k in data and data[k] != RETIRED_SETTINGS[k]}
        if asked:
            raise ValueError(
                f"retired estimator settings {asked}: this version no longer runs them "
                "(docs/estimator_settings.md, 'Retired'); serve the model with an older release or republish it without them"
            )
        return {k: v for k, v in data.items() if k not in RETIRED_SETTINGS}

    @model_validator(mode="after")
    def _bands_ordered(self) -> EstimatorConfig:
        bad = [band for band in self.fallback_depth_bands if band[0] >= band[1]]
        if bad:
            raise ValueError(f"fallback_depth_bands must be (lo, hi) quantiles with lo < hi, got {bad}")
        return self


def changed_settings(settings: dict[str, Any]) -> dict[str, Any]:
    """The fields of `settings` (validated) that differ from `EstimatorConfig`'s defaults, nested
    sections field by field: what a manifest records for its model."""

    def delta(given: dict[str, Any], default: dict[str, Any]) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for key, value in given.items():
            if isinstance(value, dict) and isinstance(default.get(key), dict):
                if inner := delta(value, default[key]):
                    out[key] = inner
            elif value != default.get(key):
                out[key] = value
        return out

    given = EstimatorConfig.model_validate(settings).model_dump(mode="json", exclude_unset=True)
    return delta(given, EstimatorConfig().model_dump(mode="json"))


def merge_settings(base: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    """`base` with `extra` laid over it, nested sections field by field (``{"proposal":
    {"chroma_bins": 24}}`` keeps the other proposal fields of `base`)."""
    out = dict(base)
    for key, value in extra.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = merge_settings(out[key], value)
        else:
            out[key] = value
    return out


def parse_estimator_settings(text: str) -> dict[str, Any]:
    """Estimator settings given as a JSON object (a CLI flag), validated; returns only the keys
    given, so that they can be laid over a checkpoint's tuned settings.

    Raises:
        ValueError: not JSON, not an object, or a setting unknown or out of range (the message
            names it; json.JSONDecodeError and pydantic.ValidationError are ValueErrors).
    """
    settings = json.loads(text)
    if not isinstance(settings, dict):
        raise ValueError(f"not a JSON object: {text!r}")
    return EstimatorConfig.model_validate(settings).model_dump(exclude_unset=True)
