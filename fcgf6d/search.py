"""One object's pose search in one region: match its features against the region's, register,
verify (and refine). `fcgf6d.search_policy` makes one per object and request, and decides which
regions it searches.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import numpy as np
import torch

from fcgf6d.bundle import ModelBundle, ObjectEntry
from fcgf6d.estimator_config import EstimatorConfig
from fcgf6d.exclusion import support_cells
from fcgf6d.frames import PoseResult, PreparedScene, StageTimes
from fcgf6d.geometry import backproject
from fcgf6d.look_alikes import resolve_by_colour
from fcgf6d.matching import mutual_nearest
from fcgf6d.registration import (
    FEATURE_NAMES,
    ConfidenceModel,
    Registration,
    RegistrationConfig,
    confidence_features,
    outline_evidence,
    point_spacing_mm,
    refine_icp,
    register_hypotheses,
)

__all__ = ["Best", "ObjectSearch", "more_confident", "pose_result"]


@dataclass(frozen=True)
class Best:
    """A scored candidate pose of a search: its ranking confidence, R (3, 3), t (3,) mm, the
    confidence features (`fcgf6d.registration.FEATURE_NAMES` order) and RANSAC's inlier count."""

    confidence: float
    R: np.ndarray
    t: np.ndarray
    evidence: np.ndarray
    inliers: int


class ObjectSearch:
    """Searches for one object: its model arrays, the RANSAC settings and the stage timings (ms)
    it adds to are shared by every search of a request (instances, regions, extra crops, from
    several threads: `StageTimes` is locked).
    `confidence_model` ranks its candidates; `outline` says whether their evidence includes
    ``outline_continuity`` (some confidence of the request scores it, or everything is collected)."""

    def __init__(
        self,
        bundle: ModelBundle,
        cfg: EstimatorConfig,
        confidence_model: ConfidenceModel,
        entry: ObjectEntry,
        refine: bool,
        timings: StageTimes,
        outline: bool,
    ) -> None:
        self.bundle, self.cfg, self.confidence_model, self.entry = bundle, cfg, confidence_model, entry
        self.refine, self.timings = refine, timings
        self.obj_points = entry.points_mm.cpu().numpy().astype(np.float64)
        self.obj_normals = entry.normals.cpu().numpy().astype(np.float64)
        self.obj_colors = entry.colors.cpu().numpy().astype(np.float64)
        self.spacing_mm = point_spacing_mm(self.obj_points)  # once per object, not once per scored pose
        self.outline = outline  # the outline evidence (0.5-1.5 ms per scored pose) only where it is used
        voxel = bundle.preprocess.voxel_mm
        self.tol_mm = cfg.inlier_voxels * voxel
        self.reg_cfg = RegistrationConfig(
            backend=cfg.registration_backend,
            inlier_distance_mm=self.tol_mm,
            max_iterations=cfg.ransac_iterations,
            seed=cfg.seed,
            hypotheses=cfg.hypotheses,
            sampling=cfg.sampling,
            # The batched torch RANSAC runs where the network runs (the GPU when there is one).
            device=bundle.device.type if cfg.registration_backend == "torch" else None,
        )

    def best(self, scene: PreparedScene, region_mm: np.ndarray, feats: torch.Tensor, scene_idx: np.ndarray) -> Best | None:
        """Match the object against the region's points `scene_idx` (region_mm (C, 3) mm, feats
        (C, F)), register, verify: the most confident candidate, or None when there is no pose."""
        if len(scene_idx) < 3:
            return None
        start = time.perf_counter()
        sub_feats = feats[torch.as_tensor(scene_idx, device=feats.device)]
        pairs = mutual_nearest(self.entry.features, sub_feats, budget_mb=self.cfg.matching_budget_mb, top_k=self.cfg.matching_top_k)
        pairs = pairs.cpu().numpy()
        candidates = register_hypotheses(self.obj_points, region_mm[scene_idx].astype(np.float64), pairs, self.reg_cfg)
        # Verification (timed with the registration it completes): of the candidate poses, the one
        # the depth image supports best; with refine, ICP polishes the most confident few and the
        # best of those wins.
        scored = [self._score(scene, reg, reg.R, reg.t, len(pairs)) for reg in candidates] if candidates[0].ok else []
        self.timings.add("registration", (time.perf_counter() - start) * 1e3)
        if not scored:
            return None
        if self.refine:
            order = sorted(range(len(scored)), key=lambda i: -scored[i].confidence)[: self.cfg.refine_hypotheses]
            start = time.perf_counter()
            scored = [self._score(scene, candidates[i], *self._refined(scene, scored[i].R, scored[i].t), len(pairs)) for i in order]
            self.timings.add("refine", (time.perf_counter() - start) * 1e3)
        return max(scored, key=lambda c: c.confidence)

    def support(self, scene: PreparedScene, pose: PoseResult) -> np.ndarray:
        """`fcgf6d.exclusion.support_cells` of `pose` in `scene`: where the posed model agrees
        with the measured depth, within the search's inlier distance."""
        return support_cells(self.obj_points, self.obj_normals, pose.R, pose.t, scene.depth_mm, scene.K, self.tol_mm, self.spacing_mm)

    def _score(self, scene: PreparedScene, reg: Registration, R: np.ndarray, t: np.ndarray, n_pairs: int) -> Best:
        """The scored candidate of the pose (R, t) found by `reg`."""
        features = self._features(scene, reg, R, t, n_pairs)
        return Best(float(self.confidence_model(features)), R, t, features, reg.inlier_count)

    def _features(self, scene: PreparedScene, reg: Registration, R: np.ndarray, t: np.ndarray, n_pairs: int | None) -> np.ndarray:
        return confidence_features(
            reg,
            self.obj_points,
            self.obj_normals,
            R,
            t,
            scene.depth_mm,
            scene.K,
            tol_mm=self.tol_mm,
            n_pairs=n_pairs,
            spacing_mm=self.spacing_mm,
            colors=self.obj_colors,
            observation=scene.observation(),
            outline=self.outline,
        )

    def with_outline(self, scene: PreparedScene, pose: PoseResult) -> PoseResult:
        """`pose` with the ``outline_continuity`` of its evidence computed (for a pose scored
        without it, when only the reported confidence needs it)."""
        start = time.perf_counter()
        share = outline_evidence(
            self.obj_points, self.obj_normals, pose.R, pose.t, scene.depth_mm, scene.K, self.tol_mm, self.spacing_mm, scene.observation()
        )
        self.timings.add("registration", (time.perf_counter() - start) * 1e3)
        evidence = list(pose.evidence)
        evidence[FEATURE_NAMES.index("outline_continuity")] = share
        return dataclasses.replace(pose, evidence=tuple(evidence))

    def resolve_look_alike(self, scene: PreparedScene, pose: PoseResult) -> PoseResult:
        """`pose`, or the turned look-alike of it that the image's colours say is right
        (`fcgf6d.look_alikes.resolve_by_colour`), ICP-polished with refine and rescored: the
        registration's inlier statistics are kept, the pose's own evidence is computed anew."""
        if scene.rgb is None or self.cfg.look_alike_margin is None:
            return pose
        turns = self.bundle.look_alikes(self.entry.id)  # made on first use, kept by the bundle
        if len(turns) == 0:
            return pose
        start = time.perf_counter()
        found = resolve_by_colour(
            self.obj_points,
            self.obj_normals,
            self.obj_colors,
            turns,
            pose.R,
            pose.t,
            scene.depth_mm,
            scene.rgb,
            scene.K,
            self.tol_mm,
            self.spacing_mm,
            self.cfg.look_alike_margin,
        )
        if found is not None:
            R, t = self._refined(scene, *found) if self.refine else found
            evidence = pose.evidence
            kept = Registration(R, t, np.zeros(0, np.int64), pose.inliers, evidence[1], 0.0, 0, True, "kept")
            features = self._features(scene, kept, R, t, None)
            features[:3] = evidence[:3]  # the registration's statistics, not a refit's
            pose = dataclasses.replace(
                pose, R=R, t=t, confidence=float(self.confidence_model(features)), evidence=tuple(float(v) for v in features)
            )
        self.timings.add("look_alikes", (time.perf_counter() - start) * 1e3)
        return pose

    def _refined(self, scene: PreparedScene, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Point-to-plane ICP of the model against the full-resolution depth around the pose."""
        posed = self.obj_points @ R.T + t
        lo, hi = posed.min(0), posed.max(0)
        margin = 0.25 * float(np.linalg.norm(hi - lo))
        if scene.full_cloud_mm is None:  # back-projected once per frame, however many poses refine
            scene.full_cloud_mm = backproject(scene.depth_mm, scene.K, 1.0).points_mm
        cloud = scene.full_cloud_mm
        keep = np.all((cloud >= lo - margin) & (cloud <= hi + margin), axis=1)
        if keep.sum() < 10:
            return R, t
        voxel = self.bundle.preprocess.voxel_mm
        R2, t2, fitness, _ = refine_icp(
            self.obj_points,
            self.obj_normals,
            cloud[keep].astype(np.float64),
            R,
            t,
            max_distance_mm=self.cfg.icp_distance_voxels * voxel,
            iterations=self.cfg.icp_iterations,
        )
        return (R2, t2) if fitness > 0 else (R, t)


def more_confident(current: PoseResult | None, challenger: PoseResult | None) -> PoseResult | None:
    """`challenger` when it is strictly more confident than `current` (or `current` is None),
    else `current`: a later search replaces an earlier pose only by beating it."""
    if challenger is not None and (current is None or challenger.confidence > current.confidence):
        return challenger
    return current


def pose_result(entry: ObjectEntry, instance: int, best: Best) -> PoseResult:
    """The PoseResult of a search's best candidate."""
    return PoseResult(
        entry.id,
        entry.name,
        instance,
        np.asarray(best.R, np.float64),
        np.asarray(best.t, np.float64),
        best.confidence,
        int(best.inliers),
        tuple(float(v) for v in best.evidence),
    )
