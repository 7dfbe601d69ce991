"""FCGF6D pose estimation: one scene network pass per frame, then per-object matching and RANSAC.

The stages are separate methods so that a server can batch the network pass of several frames:
`prepare` (CPU) -> `scene_features` (device, several frames at once) -> `solve` (per object).
The types they pass around live in `fcgf6d.frames` (re-exported here).
"""

from __future__ import annotations

import time
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import torch

from fcgf6d.bundle import ModelBundle
from fcgf6d.crops import cut_crop
from fcgf6d.estimator_config import MAX_PROPOSALS, EstimatorConfig, merge_settings
from fcgf6d.features import compute_features
from fcgf6d.frames import (
    Detection,
    EstimateResult,
    Frame,
    PoseResult,
    PreparedScene,
    SceneCrop,
    SceneFeatures,
    points_in_boxes,
)
from fcgf6d.geometry import backproject, fill_depth_holes, sample_indices, voxelize
from fcgf6d.pose_request import PoseRequest, resolve_request
from fcgf6d.proposals import is_neutral, object_colour_model, object_proposals, proposal_detections
from fcgf6d.registration import ConfidenceModel
from fcgf6d.search_policy import SearchPolicy

__all__ = [
    "Detection",
    "PoseRequest",
    "EstimateResult",
    "EstimatorConfig",
    "Frame",
    "PoseEstimator",
    "PoseResult",
    "PreparedScene",
    "SceneCrop",
    "points_in_boxes",
    "SceneFeatures",
]


class PoseEstimator:
    """Estimates object poses with a loaded `ModelBundle`. Thread-compatible: no mutable state
    besides the bundle, which is read-only after loading."""

    def __init__(self, bundle: ModelBundle, cfg: EstimatorConfig | None = None) -> None:
        self.bundle = bundle
        # A checkpoint may record the run-time settings tuned for it (manifest "estimator", chosen
        # on its calibration split); fields the caller set explicitly win over them, one by one.
        tuned = bundle.manifest.get("estimator") or {}
        explicit = cfg.model_dump(exclude_unset=True) if cfg is not None else {}
        self.cfg = EstimatorConfig.model_validate(merge_settings(tuned, explicit))
        # The calibrated confidence model is part of the checkpoint (fitted on held-out renders at
        # publish time); older or uncalibrated checkpoints fall back to the default weights.
        calibrated = bundle.manifest.get("confidence")
        self.confidence_model = ConfidenceModel.model_validate(calibrated["model"]) if calibrated else ConfidenceModel.default()
        # Second and later instances must pass the calibrated decision threshold, so that the
        # greedy search stops at clutter instead of returning max_instances poses every time.
        self.reported_threshold = float(calibrated["threshold"]) if calibrated else 0.5
        # A section may keep the confidence its poses were calibrated under ("ranking", written by
        # training.calibrate): that one chooses among candidates, so the search is the one the
        # calibration saw, and the fitted model only reports.
        ranking = (calibrated or {}).get("ranking")
        self.ranking_model = ConfidenceModel.model_validate(ranking["model"]) if ranking else self.confidence_model
        self.ranking_threshold = float(ranking["threshold"]) if ranking else self.reported_threshold
        # Each object's colour, as the proposals compare it with a frame's (computed once).
        self.chroma = {
            obj_id: object_colour_model(entry.colors.cpu().numpy(), self.cfg.proposal) for obj_id, entry in bundle.objects.items()
        }
        reported = (self.confidence_model, self.reported_threshold) if ranking else None
        self.policy = SearchPolicy(bundle, self.cfg, self.ranking_model, self._cloud_features, self.ranking_threshold, reported)
        self.use_threads = self.policy.threads.use  # the engine sends the passes to its device thread
        self.proposal_counts = {
            obj_id: self.cfg.proposals_per_neutral_object if is_neutral(entry.colors.cpu().numpy()) else self.cfg.proposals_per_object
            for obj_id, entry in bundle.objects.items()
        }

    def request(
        self,
        objects: Sequence[int | str] | None = None,
        detections: Sequence[Detection] = (),
        max_instances: int = 1,
        min_confidence: float = 0.0,
        refine: bool = False,
        instances: Mapping[int, int] | None = None,
    ) -> PoseRequest:
        """What an estimate asks, resolved against this model once (`fcgf6d.pose_request`):
        `objects` ids or names (None: every object), `detections` box priors (boxes of objects
        not asked for are dropped), `instances` per-object counts to prepare for (default
        `max_instances`).

        Raises:
            KeyError: an object the model does not know; ValueError: a number out of range.
        """
        return resolve_request(self.bundle, objects, detections, max_instances, min_confidence, refine, instances)

    def prepare(self, frame: Frame, request: PoseRequest, rng: np.random.Generator | None = None) -> PreparedScene:
        """Hole-fill, back-project, sample V_S points and voxelise at the checkpoint's Q, for `request`.

        When the checkpoint was trained on object crops (`preprocess.crop_factor`), each detection
        also gets a crop as in training: the points within crop_factor x diameter of the median of
        the points inside its box, voxelised from the full-resolution cloud. With
        `EstimatorConfig.proposals` every object asked for without a box gets proposals instead
        (`fcgf6d.proposals`, as many as its `request.instances` count asks for): its first-ranked
        one is cut as a crop. When every asked-for object has a crop the whole-scene sample is left
        out (`has_whole` False): only the crops go through the network. The scene keeps `request`:
        `solve` searches it, or a part of it.
        """
        start = time.perf_counter()
        pre = self.bundle.preprocess
        rng = rng if rng is not None else np.random.default_rng(self.cfg.seed)
        # The crops draw from a child stream (spawning leaves `rng`'s draws as they were), so a
        # crop is the same whether or not the whole scene is voxelised.
        crop_rng = rng.spawn(1)[0]
        depth_mm = np.asarray(frame.depth, dtype=np.float32) * np.float32(frame.depth_scale)
        if pre.hole_filling:
            depth_mm = fill_depth_holes(depth_mm, max_depth_mm=pre.max_depth_mm, keep_measured=pre.measured_depth == "kept")
        cloud = backproject(depth_mm, frame.K, 1.0, frame.rgb)
        keep = cloud.points_mm[:, 2] <= pre.max_depth_mm
        points, colors, pixels = cloud.points_mm[keep], cloud.colors[keep], cloud.pixels[keep]
        crops: list[SceneCrop] = []
        wanted = set(request.ids)
        detections: Sequence[Detection] = request.detections
        proposals = None
        uses_crops = pre.crop_factor is not None
        # Objects without a box are searched around their proposals (fcgf6d.search_policy).
        unboxed = request.box_free
        if unboxed and uses_crops and self.cfg.proposals:
            proposal_start = time.perf_counter()
            proposals = object_proposals(
                points,
                colors,
                frame.K,
                depth_mm.shape,
                [(i, self.bundle.objects[i].diameter_mm, self.chroma[i]) for i in unboxed],
                self._proposal_counts(request.instances),
                self.cfg.proposal,
            )
            detections = [*detections, *proposal_detections(proposals, 0)]
            proposals_ms = (time.perf_counter() - proposal_start) * 1e3
        if uses_crops:
            # Training voxelises each crop from the full-resolution cloud (the frame's V_S sample
            # holds ~1/8 of a crop's voxels at 5 mm).
            cut = [(det, cut_crop(points, colors, pixels, det, self.bundle, crop_rng)) for det in detections]
            crops = [c for _, c in cut if c is not None]
        crop_source = (points, colors, pixels) if proposals is not None or (crops and self.cfg.fallback) else None
        has_whole = proposals is None and not (crops and wanted <= {c.object_id for c in crops})
        if has_whole:
            # Voxelise first, then sample voxels: V_S counts occupied voxels, as the network sees them.
            vox = voxelize(points, pre.voxel_mm, mode="random", rng=rng)
            sel = sample_indices(len(vox.representative), pre.scene_points, rng)
            rep, whole_coords = vox.representative[sel], vox.coords[sel]
        else:
            rep, whole_coords = np.zeros(0, np.int64), np.zeros((0, 3), np.int32)
        prepared = PreparedScene(
            points_mm=points[rep],
            colors=colors[rep],
            pixels=pixels[rep],
            coords=whole_coords,
            depth_mm=depth_mm,
            K=np.asarray(frame.K, dtype=np.float64),
            crops=crops,
            has_whole=has_whole,
            crop_source=crop_source,
            proposals=proposals,
            rgb=np.asarray(frame.rgb),
            request=request,
        )
        prepared.timings_ms["preprocess"] = (time.perf_counter() - start) * 1e3
        if proposals is not None:
            prepared.timings_ms["proposals"] = proposals_ms
            prepared.timings_ms["preprocess"] -= proposals_ms
        return prepared

    def scene_features(self, scenes: Sequence[PreparedScene]) -> list[SceneFeatures]:
        """ONE network pass for several prepared frames and their detection crops (each a cloud
        of the sparse batch); returns each frame's features on the device."""
        clouds = [cloud for scene in scenes for cloud in [scene, *scene.crops] if len(cloud.coords)]
        feats = self._cloud_features(clouds)
        # Empty clouds (a scene prepared without its whole-scene sample) get (0, F) features.
        by_cloud = {id(cloud): f for cloud, f in zip(clouds, feats)}
        dim = next(iter(self.bundle.objects.values())).features.shape[1]
        empty = torch.zeros((0, dim), device=self.bundle.device)
        return [
            SceneFeatures(whole=by_cloud.get(id(scene), empty), crops=[by_cloud.get(id(c), empty) for c in scene.crops]) for scene in scenes
        ]

    def _cloud_features(self, clouds: Sequence[PreparedScene | SceneCrop]) -> list[torch.Tensor]:
        """The scene network's features of each non-empty cloud, one sparse batch, on the device."""
        if not clouds:
            return []
        use_rgb = self.bundle.preprocess.use_rgb
        feats_in = [cloud.colors if use_rgb else np.ones((len(cloud.colors), 1), np.float32) for cloud in clouds]
        feats: list[torch.Tensor] = []
        with torch.inference_mode():
            for group in _passes([len(cloud.coords) for cloud in clouds], self.cfg.network_pass_points):
                feats += compute_features(
                    self.bundle.scene_net,
                    [clouds[i].coords for i in group],
                    [feats_in[i] for i in group],
                    self.bundle.device,
                    autocast=self.bundle.device.type == "cuda",
                )
        if self.bundle.preprocess.normalize_features:
            feats = [torch.nn.functional.normalize(f.float(), dim=1) for f in feats]
        return feats

    def solve(
        self,
        scene: PreparedScene,
        scene_feats: SceneFeatures | torch.Tensor | None = None,
        request: PoseRequest | None = None,
        should_stop: Callable[[], bool] | None = None,
    ) -> tuple[list[PoseResult], list[int], dict[str, float]]:
        """Poses for the request the scene was prepared for, or for `request`, a part of it
        (`PoseRequest.part`).

        Args:
            scene: the prepared frame; scene_feats: its features on the device (`scene_features`),
                or None: the search sends its clouds through the policy's passes itself, and
                the timings gain "network", "queue" and "batch_size" (`fcgf6d.search_policy`).
            request: what to solve (default `scene.request`). Boxes restrict the scene points
                used for their object; objects without one are searched around their proposals
                when the scene has them. `fcgf6d.search_policy` says which regions are searched
                and how poses are chosen: up to `max_instances` per object, inside a region
                found greedily, across regions the most confident at least half a diameter
                apart; poses below `min_confidence` are dropped, and second and later instances
                must also reach the calibrated threshold; `refine` runs point-to-plane ICP on
                the full-resolution depth after RANSAC.
            should_stop: checked before each object's search; when it returns True the solve
                raises `Cancelled` (a caller that gave up frees its thread within one object).
        Returns:
            (poses sorted by object id then instance, ids not found, stage timings in ms).

        Raises:
            ValueError: features that do not fit the scene, or a `request` that is not a part
                of the one the scene was prepared for.
        """
        if isinstance(scene_feats, torch.Tensor):
            scene_feats = SceneFeatures(whole=scene_feats)
        if scene_feats is not None and scene_feats.whole.shape[0] != scene.points_mm.shape[0]:
            raise ValueError(f"scene_feats has {scene_feats.whole.shape[0]} rows for {scene.points_mm.shape[0]} points")
        if scene_feats is not None and len(scene_feats.crops) != len(scene.crops):
            raise ValueError(f"{len(scene_feats.crops)} crop features for {len(scene.crops)} crops")
        if scene.request is None:
            raise ValueError("the scene was not prepared by PoseEstimator.prepare (it has no request)")
        if request is None:
            request = scene.request
        elif request is not scene.request:
            request.require_part_of(scene.request)
        entries, boxes, refine = request.objects, request.boxes, request.refine
        poses, not_found, timings = self.policy.solve(
            scene, scene_feats, [(e, boxes.get(e.id)) for e in entries], request.max_instances, request.min_confidence, refine, should_stop
        )
        # The optional stages exist only where they can run: fallback crops are cut for boxed
        # regions, proposal crops for unboxed objects.
        unboxed = scene.proposals is not None and any(e.id not in boxes for e in entries)
        can_cut = scene.crop_source is not None and any(e.id in boxes for e in entries)
        for stage, runs in (
            ("refine", refine),
            ("fallback", self.cfg.fallback and can_cut),
            ("proposal_crops", unboxed),
            ("look_alikes", timings["look_alikes"] > 0),  # only objects with look-alikes are checked
        ):
            if not runs:
                timings.pop(stage)
        return poses, not_found, timings

    @staticmethod
    def stage_timings(scene: PreparedScene | None, solved: Mapping[str, float] | None = None) -> dict[str, float]:
        """A request's stage timings in ms, the one place they are put together: `prepare`'s
        (preprocess, and proposals where they ran) then `solve`'s (`solved`), in
        `ESTIMATE_STAGES` order; "preprocess", "network" and "registration" are always there (0
        where nothing ran: no scene, or none solved)."""
        prepared = scene.timings_ms if scene is not None else {}
        timings = {"preprocess": prepared.get("preprocess", 0.0)}
        if "proposals" in prepared:
            timings["proposals"] = prepared["proposals"]
        return {**timings, "network": 0.0, "registration": 0.0, **(solved or {})}

    @property
    def fallback_crops(self) -> int:
        """Crops a box whose pose is doubtful adds (its fallback centres); 0 without fallback."""
        return len(self.cfg.fallback_ray_quantiles) + len(self.cfg.fallback_depth_bands) if self.cfg.fallback else 0

    def proposal_crops(self, object_id: int, instances: int) -> int:
        """The crops object `object_id` takes at most when searched without a box, for
        `instances` wanted (1 where it is searched in the whole-scene sample instead)."""
        pre = self.bundle.preprocess
        if not (self.cfg.proposals and pre.crop_factor is not None):
            return 1
        return self._proposal_counts(instances)[object_id]

    def _proposal_counts(self, instances: int | Mapping[int, int]) -> dict[int, int]:
        """Each object's proposals for `instances` wanted (every object, or per object id: others 1)."""
        if not self.cfg.proposals_per_instance:
            return self.proposal_counts
        wanted = (lambda i: instances) if isinstance(instances, int) else (lambda i: instances.get(i, 1))
        return {i: min(MAX_PROPOSALS, n * max(1, wanted(i))) for i, n in self.proposal_counts.items()}

    def estimate(self, frame: Frame, **kwargs: Any) -> EstimateResult:
        """request + prepare + solve for one frame (the network passes through the policy's
        passes); `kwargs` are `request`'s."""
        scene = self.prepare(frame, self.request(**kwargs))
        poses, not_found, solved = self.solve(scene)
        timings = self.stage_timings(scene, solved)
        for extra in ("queue", "batch_size"):
            timings.pop(extra, None)
        timings["total"] = sum(timings.values())
        return EstimateResult(poses=poses, not_found=not_found, timings_ms=timings)


def _passes(sizes: Sequence[int], max_points: int) -> list[list[int]]:
    """Consecutive groups of cloud indices, each of at most `max_points` points in all (a bigger
    cloud alone): the clouds' order is kept, so the features come back in it."""
    groups: list[list[int]] = []
    total = 0
    for i, size in enumerate(sizes):
        if not groups or total + size > max_points:
            groups.append([])
            total = 0
        groups[-1].append(i)
        total += size
    return groups
