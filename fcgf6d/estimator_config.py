"""`EstimatorConfig`: the estimator's run-time knobs (preprocessing comes from the checkpoint)."""

from __future__ import annotations

import json
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from fcgf6d.proposals import ProposalConfig

__all__ = ["MAX_PROPOSALS", "EstimatorConfig", "merge_settings", "parse_estimator_settings"]

MAX_PROPOSALS = 16  # an object's proposals at most, however many instances it is asked for


class EstimatorConfig(BaseModel):
    """Run-time knobs of the estimator; preprocessing itself comes from the checkpoint.

    The defaults are `lmo@14`'s search (production, `lmo@19`, also sets `proposal.box_radius` 0.4,
    `proposals_per_neutral_object` 5, `proposals_per_instance`, `proposal_stop_confidence` 0.95 and
    `proposal_exclusion_share` 0.2 in its manifest); a
    checkpoint's manifest (`estimator`) narrows them for that model, and the service's settings
    (`POSE_ESTIMATOR__*`) win over both, field by field. Until lmo@13 the defaults were the paper's (10,000 uniform iterations, mutual matches, one hypothesis, no
    fallback): versions whose manifests left such a field unset now run with these (lmo@1-9 fall
    back, lmo@1-2 sample compatible triples, lmo@1 verifies 8 hypotheses).
    """

    model_config = ConfigDict(extra="forbid")

    registration_backend: str = Field("torch", pattern="^(torch|open3d)$")
    # Most searches stop earlier (RANSAC's adaptive bound); on both tune splits 1,500 gave the same
    # ADD(S)-0.1d as 3,000 with boxes and without (lmo@14, docs/detection_free.md).
    ransac_iterations: int = Field(1_500, ge=10)
    inlier_voxels: float = Field(2.0, gt=0, description="RANSAC inlier distance in voxels")
    matching_budget_mb: float = Field(64.0, gt=0)
    # Points of one scene-network pass: a request's crops (and a batch's frames) go through in
    # passes of at most this many, so that the activations of a 64-box request cannot take
    # gigabytes at once (docs/service.md, "Cost model"). A bigger cloud goes alone.
    network_pass_points: int = Field(120_000, ge=1)
    # 1 = mutual nearest neighbours (the paper); k > 1 keeps each object point's k nearest scene
    # points (for weaker features: k = 8 doubled ADD(S)-0.1d of the CPU demo model on its
    # calibration renders, so its checkpoint records it, see PoseEstimator).
    matching_top_k: int = Field(8, ge=1)
    # > 1: RANSAC keeps this many distinct poses and the one of highest confidence (visible-surface
    # agreement with the depth, inliers, residuals) wins; 1 = the pose with most inliers (paper).
    hypotheses: int = Field(8, ge=1, le=64)
    # With refine: ICP on this many of the most confident candidates, then the best refined one
    # wins. All of them by default: on the held-out split ICP on all 8 gave 0.39 ADD(S)-0.1d
    # against 0.37 unrefined at 3x the time, while ICP on the top 1-4 gained nothing.
    refine_hypotheses: int = Field(64, ge=1, le=64)
    # "compatible": RANSAC draws distance-compatible triples (fcgf6d.registration.sampling);
    # with top-8 matching in crops it lifted ADD(S)-0.1d on the calibration split from 0.37 to
    # 0.46-0.50 (lmo@2 networks, GT boxes, three RANSAC seeds).
    sampling: Literal["uniform", "compatible"] = "compatible"
    # The confidence features a scored pose computes: those the checkpoint's confidence model
    # uses ("model": the service; a feature it does not name holds its no-evidence value), or
    # every one (`FEATURE_NAMES`: calibration collects them all to fit a new model).
    evidence_features: Literal["model", "all"] = "model"
    # Searches run at once in threads (matching, RANSAC and verification of one object's region
    # per thread; the RANSAC's CPU ops are single-threaded by design, see ransac_torch), beside
    # the network passes of the device thread (docs/ARCHITECTURE.md, "One request").
    solve_threads: int = Field(2, ge=1, le=64)
    # A round's crops go through the scene network in this many consecutive passes, so that the
    # searches of the first crops overlap the pass of the rest. 1 (one batch per round) on the
    # 2-core development CPU: with 3, the pass and the searches take the same two cores and each
    # slows the other as much as the overlap gains (docs/benchmarks.md, "Overlap"); with more
    # cores than threads it pays.
    crop_passes: int = Field(1, ge=1, le=16)
    # Detection crops are centred on the median of the box's points, which background and
    # occluders inside the box pull off the object; training centred them on the object. With
    # recentre, each crop's pose gives a second crop centred on the posed model, solved again,
    # and the more confident pose wins (held-out, lmo@8's networks: 0.88 -> 0.90 ADD(S)-0.1d).
    recentre: bool = False
    # Skip the second crop when the pose's centre lies within this many diameters of the first
    # crop's centre (the same crop again, but for the voxel sampling).
    recentre_min_shift: float = Field(0.0, ge=0)
    # When a crop's pose scores below the checkpoint's calibrated decision threshold (probably
    # wrong: the crop may sit off the object), crops of the same box at other centres
    # (`fcgf6d.crops.fallback_centres`) are searched too, each re-centred when `recentre` is on,
    # and the most confident pose wins. Held-out, lmo@9: about one crop in seven falls back.
    fallback: bool = True
    fallback_ray_quantiles: list[Annotated[float, Field(ge=0, le=1)]] = [0.5]
    fallback_depth_bands: list[tuple[Annotated[float, Field(ge=0, le=1)], Annotated[float, Field(ge=0, le=1)]]] = [(0.5, 1.0)]
    icp_iterations: int = Field(30, ge=1)
    icp_distance_voxels: float = Field(2.0, gt=0)
    # Requests without detections, on checkpoints trained on crops: each object is searched in
    # crops around its geometric proposals (`fcgf6d.proposals`), best-ranked first; an object's
    # later proposals go through the network only while its best pose so far scores below
    # `proposal_stop_confidence`. False: the whole-scene sample, as before (docs/detection_free.md).
    proposals: bool = True
    proposals_per_object: int = Field(3, ge=1, le=MAX_PROPOSALS)
    # Colour cannot rank a grey-ish object's candidates (`fcgf6d.proposals.is_neutral`): it gets
    # more (tune split, lmo@13: glue 0.60 -> 0.90 ADD(S)-0.1d at 6 instead of 3; lmo@14: 4 of them
    # score as 6 do once later ranks need colour evidence, below).
    proposals_per_neutral_object: int = Field(4, ge=1, le=MAX_PROPOSALS)
    proposal_stop_confidence: float = Field(0.85, ge=0, le=1)
    # An object asked for k > 1 instances gets k times its proposals (at most MAX_PROPOSALS; every one is
    # searched when k > 1): each proposal is one candidate instance, and a grey-ish object's first
    # ones land on other grey objects, so two instances need more than one instance's budget.
    # False: the same proposals whatever k (as until lmo@18; lmo@19 sets it).
    proposals_per_instance: bool = False
    # A later-ranked proposal is searched only when its colour evidence (the sum of clipped
    # log-ratios, `fcgf6d.proposals`) is at least this; the first-ranked one always. Objects not in
    # view stop early: on the second tune split (seed 3001) -50 cut the crops per frame from 20.7
    # to 16.9 at the same ADD(S)-0.1d (docs/detection_free.md).
    proposal_min_score: float = -50.0
    # A proposal's centre is a guess (a quarter diameter behind the seen surface), while training
    # centred its crops on the object: with this, a proposal whose pose is still below
    # `proposal_stop_confidence` gets one more crop centred on the posed model (in "proposal_crops").
    proposal_recentre: bool = False
    # Scene exclusion among the objects searched without boxes (`fcgf6d.exclusion`): two objects'
    # chosen poses may not claim more than this share of the smaller one's depth-agreeing surface
    # when one of them reaches `proposal_exclusion_confidence` (ranking confidence); the loser
    # takes its next candidate and a pose excluded does not stop its object's search. None: off
    # (every object on its own, as until lmo@17).
    proposal_exclusion_share: float | None = Field(None, gt=0, le=1)
    proposal_exclusion_confidence: float = Field(0.7, ge=0, le=1)
    proposal: ProposalConfig = ProposalConfig()
    seed: int = 0

    @model_validator(mode="after")
    def _bands_ordered(self) -> EstimatorConfig:
        bad = [band for band in self.fallback_depth_bands if band[0] >= band[1]]
        if bad:
            raise ValueError(f"fallback_depth_bands must be (lo, hi) quantiles with lo < hi, got {bad}")
        return self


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
