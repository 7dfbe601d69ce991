"""FCGF6D pose estimation: one scene network pass per frame, then per-object matching and RANSAC.

The stages are separate methods so that a server can batch the network pass of several frames:
`prepare` (CPU) -> `scene_features` (device, several frames at once) -> `solve` (per object).
The types they pass around live in `fcgf6d.frames` (re-exported here).
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from typing import Callable, Sequence

import numpy as np
import torch
from scipy.spatial import cKDTree

from fcgf6d.bundle import ModelBundle, ObjectEntry
from fcgf6d.crops import crops_of, cut_crop, in_box_region
from fcgf6d.detection_free import choose_instances, search_proposals
from fcgf6d.estimator_config import EstimatorConfig
from fcgf6d.features import compute_features
from fcgf6d.frames import (
    Cancelled,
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
from fcgf6d.proposals import chroma_histogram, is_neutral, object_proposals, proposal_detections
from fcgf6d.registration import ConfidenceModel
from fcgf6d.search import ObjectSearch, more_confident, pose_result

__all__ = [
    "Detection",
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


# The stages `solve` times (ms); refine, recentre and fallback only when they run.
_SOLVE_STAGES = ("registration", "refine", "recentre", "fallback", "proposal_crops")


class PoseEstimator:
    """Estimates object poses with a loaded `ModelBundle`. Thread-compatible: no mutable state
    besides the bundle, which is read-only after loading."""

    def __init__(self, bundle: ModelBundle, cfg: EstimatorConfig | None = None) -> None:
        self.bundle = bundle
        # A checkpoint may record the run-time settings tuned for it (manifest "estimator", chosen
        # on its calibration split); fields the caller set explicitly win over them.
        tuned = bundle.manifest.get("estimator") or {}
        explicit = cfg.model_dump(exclude_unset=True) if cfg is not None else {}
        self.cfg = EstimatorConfig.model_validate({**tuned, **explicit})
        # The calibrated confidence model is part of the checkpoint (fitted on held-out renders at
        # publish time); older or uncalibrated checkpoints fall back to the default weights.
        calibrated = bundle.manifest.get("confidence")
        self.confidence_model = ConfidenceModel.model_validate(calibrated["model"]) if calibrated else ConfidenceModel.default()
        # Second and later instances must pass the calibrated decision threshold, so that the
        # greedy search stops at clutter instead of returning max_instances poses every time.
        self.instance_threshold = float(calibrated["threshold"]) if calibrated else 0.5
        # Each object's colour, as the proposals compare it with a frame's (computed once).
        self.chroma = {
            obj_id: chroma_histogram(entry.colors.cpu().numpy(), self.cfg.proposal.chroma_bins) for obj_id, entry in bundle.objects.items()
        }
        self.proposal_counts = {
            obj_id: self.cfg.proposals_per_neutral_object if is_neutral(entry.colors.cpu().numpy()) else self.cfg.proposals_per_object
            for obj_id, entry in bundle.objects.items()
        }

    def prepare(
        self,
        frame: Frame,
        detections: Sequence[Detection] = (),
        rng: np.random.Generator | None = None,
        objects: Sequence[int | str] | None = None,
    ) -> PreparedScene:
        """Hole-fill, back-project, sample V_S points and voxelise at the checkpoint's Q.

        When the checkpoint was trained on object crops (`preprocess.crop_factor`), each detection
        also gets a crop as in training: the points within crop_factor x diameter of the median of
        the points inside its box, voxelised from the full-resolution cloud (or taken from the V_S
        sample when `preprocess.crop_resolution` is "sampled"). With `EstimatorConfig.proposals`
        (and full-resolution crops) every object asked for without a box gets proposals instead
        (`fcgf6d.proposals`): its first-ranked one is cut as a crop, and the whole-scene sample
        is left out.

        Args:
            objects: the objects `solve` will be asked for (None: all). When each of them has a
                full-resolution crop, the whole-scene sample is left out (`has_whole` False):
                only the crops go through the network, and `solve` refuses other objects.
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
        wanted = None if objects is None else {self.bundle.object_by_ref(o).id for o in objects}
        proposals = None
        uses_crops = pre.crop_factor is not None and pre.crop_resolution == "full"
        # Objects without a box are searched around their proposals (fcgf6d.detection_free).
        boxed = {int(d.object_id) for d in detections}
        unboxed = [i for i in (sorted(wanted) if wanted is not None else sorted(self.bundle.objects)) if i not in boxed]
        if unboxed and uses_crops and self.cfg.proposals:
            proposal_start = time.perf_counter()
            proposals = object_proposals(
                points, colors, frame.K, depth_mm.shape,
                [(i, self.bundle.objects[i].diameter_mm, self.chroma[i]) for i in unboxed],
                self.proposal_counts, self.cfg.proposal,
            )
            detections = [*detections, *proposal_detections(proposals, 0)]
            proposals_ms = (time.perf_counter() - proposal_start) * 1e3
        if uses_crops:
            # Training voxelises each crop from the full-resolution cloud; the frame's V_S sample
            # holds ~1/8 of a crop's voxels at 5 mm ("sampled", kept for older checkpoints).
            crops = [c for det in detections if (c := cut_crop(points, colors, pixels, None, det, self.bundle, crop_rng)) is not None]
        crop_source = (points, colors, pixels) if proposals is not None or (crops and (self.cfg.recentre or self.cfg.fallback)) else None
        has_whole = proposals is None and not (wanted is not None and crops and wanted <= {c.object_id for c in crops})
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
        )
        if pre.crop_factor is not None and pre.crop_resolution == "sampled":
            source = (prepared.points_mm, prepared.colors, prepared.pixels, prepared.coords)
            prepared.crops = [c for det in detections if (c := cut_crop(*source, det, self.bundle, crop_rng)) is not None]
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
            SceneFeatures(whole=by_cloud.get(id(scene), empty), crops=[by_cloud.get(id(c), empty) for c in scene.crops])
            for scene in scenes
        ]

    def _cloud_features(self, clouds: Sequence[PreparedScene | SceneCrop]) -> list[torch.Tensor]:
        """The scene network's features of each non-empty cloud, one sparse batch, on the device."""
        if not clouds:
            return []
        use_rgb = self.bundle.preprocess.use_rgb
        feats_in = [cloud.colors if use_rgb else np.ones((len(cloud.colors), 1), np.float32) for cloud in clouds]
        with torch.inference_mode():
            feats = compute_features(
                self.bundle.scene_net, [cloud.coords for cloud in clouds], feats_in, self.bundle.device,
                autocast=self.bundle.device.type == "cuda",
            )
        if self.bundle.preprocess.normalize_features:
            feats = [torch.nn.functional.normalize(f.float(), dim=1) for f in feats]
        return feats

    def solve(
        self,
        scene: PreparedScene,
        scene_feats: SceneFeatures | torch.Tensor,
        objects: Sequence[int | str] | None = None,
        detections: Sequence[Detection] = (),
        max_instances: int = 1,
        min_confidence: float = 0.0,
        refine: bool = False,
        should_stop: Callable[[], bool] | None = None,
    ) -> tuple[list[PoseResult], list[int], dict[str, float]]:
        """Poses for the requested objects (all when None) in one prepared frame.

        Args:
            scene: the prepared frame; scene_feats: (M, F) its features on the device.
            objects: ids or names; unknown ones raise KeyError (the caller validates first).
            detections: boxes restricting the scene points used for their object.
            max_instances: instances per object, found greedily: after accepting a pose its
                supporting scene points are removed and the search repeats.
            min_confidence: poses below it are dropped and stop the instance search.
            refine: point-to-plane ICP on the full-resolution depth after RANSAC.
            should_stop: checked before each object's search; when it returns True the solve
                raises `Cancelled` (a caller that gave up frees its thread within one object).
        Returns:
            (poses sorted by object id then instance, ids not found, stage timings in ms).
        """
        if isinstance(scene_feats, torch.Tensor):
            scene_feats = SceneFeatures(whole=scene_feats)
        if scene_feats.whole.shape[0] != scene.points_mm.shape[0]:
            raise ValueError(f"scene_feats has {scene_feats.whole.shape[0]} rows for {scene.points_mm.shape[0]} points")
        if len(scene_feats.crops) != len(scene.crops):
            raise ValueError(f"{len(scene_feats.crops)} crop features for {len(scene.crops)} crops")
        if max_instances < 1:
            raise ValueError(f"max_instances must be >= 1, got {max_instances}")
        entries = (
            [self.bundle.objects[i] for i in sorted(self.bundle.objects)]
            if objects is None
            else sorted({e.id: e for e in (self.bundle.object_by_ref(o) for o in objects)}.values(), key=lambda e: e.id)
        )
        boxes: dict[int, list[tuple[float, float, float, float]]] = {}
        for det in detections:
            boxes.setdefault(int(det.object_id), []).append(det.bbox)
        searched_free: tuple[list[PoseResult], list[int], dict[str, float]] | None = None
        if scene.proposals is not None:
            # Unboxed objects go through their proposals, boxed ones through their boxes below.
            free = [e for e in entries if e.id not in boxes]
            if free:
                searched_free = self._solve_proposals(scene, scene_feats, free, max_instances, min_confidence, refine, should_stop)
            entries = [e for e in entries if e.id in boxes]
            if not entries:
                assert searched_free is not None
                return searched_free
        if not scene.has_whole:
            uncropped = [e.id for e in entries if not crops_of(scene, e.id, boxes.get(e.id))]
            if uncropped:
                raise ValueError(f"the scene was prepared without its whole-scene sample; objects {uncropped} have no crop")

        def solve_one(entry: ObjectEntry) -> tuple[list[PoseResult], dict[str, float]]:
            if should_stop is not None and should_stop():
                raise Cancelled(f"solve stopped before object {entry.id}")
            own = dict.fromkeys(_SOLVE_STAGES, 0.0)
            return self._solve_object(scene, scene_feats, entry, boxes.get(entry.id), max_instances, min_confidence, refine, own), own

        workers = min(self.cfg.solve_threads, len(entries))
        if workers > 1:  # each object's search is independent and seeded alike: same poses either way
            with ThreadPoolExecutor(workers, thread_name_prefix="pose-solve") as pool:
                outcomes = list(pool.map(solve_one, entries))
        else:
            outcomes = [solve_one(entry) for entry in entries]
        timings = dict.fromkeys(_SOLVE_STAGES, 0.0)  # summed over objects (threads overlap)
        poses: list[PoseResult] = []
        not_found: list[int] = []
        for entry, (found, own) in zip(entries, outcomes):
            timings = {stage: timings[stage] + own[stage] for stage in timings}
            if found:
                poses.extend(found)
            else:
                not_found.append(entry.id)
        if not refine:
            timings.pop("refine")
        # The extra-crop stages exist only where they can run: on checkpoints that cut crops.
        if not (self.cfg.recentre and scene.crop_source is not None):
            timings.pop("recentre")
        if not (self.cfg.fallback and scene.crop_source is not None):
            timings.pop("fallback")
        timings.pop("proposal_crops")
        if searched_free is not None:
            free_poses, free_missing, free_timings = searched_free
            poses = sorted([*poses, *free_poses], key=lambda p: (p.object_id, p.instance))
            not_found = sorted([*not_found, *free_missing])
            timings = {**free_timings, **{k: v + free_timings.get(k, 0.0) for k, v in timings.items()}}
        return poses, not_found, timings

    def _solve_proposals(
        self, scene: PreparedScene, scene_feats: SceneFeatures, entries: list[ObjectEntry], max_instances: int, min_confidence: float,
        refine: bool, should_stop: Callable[[], bool] | None = None,
    ) -> tuple[list[PoseResult], list[int], dict[str, float]]:
        """`solve` for the objects of `entries`, which have no box: each object's proposal crops
        (`fcgf6d.detection_free`)."""
        assert scene.proposals is not None
        unknown = [e.id for e in entries if e.id not in scene.proposals]
        if unknown:
            raise ValueError(f"the scene was prepared with proposals for other objects; objects {unknown} have none")
        timings = dict.fromkeys(("registration", "refine", "proposal_crops"), 0.0)
        searches = {e.id: ObjectSearch(self.bundle, self.cfg, self.confidence_model, e, self._cloud_features, refine, timings) for e in entries}
        candidates = search_proposals(
            self.bundle, searches, self._cloud_features, scene, scene_feats, max_instances, self.cfg.proposal_stop_confidence, self.cfg.seed, timings,
            should_stop,
        )
        poses: list[PoseResult] = []
        not_found: list[int] = []
        for entry in entries:
            chosen = choose_instances(entry, list(candidates[entry.id].values()), max_instances, min_confidence, self.instance_threshold)
            poses.extend(chosen)
            if not chosen:
                not_found.append(entry.id)
        if not refine:
            timings.pop("refine")
        return poses, not_found, {"proposals": scene.timings_ms.get("proposals", 0.0), **timings}

    def _search_regions(
        self, scene: PreparedScene, scene_feats: SceneFeatures, entry: ObjectEntry, boxes: list[tuple[float, float, float, float]] | None
    ) -> list[tuple[np.ndarray, torch.Tensor, SceneCrop | None]]:
        """(scene points (C, 3) mm, their features (C, F), the crop or None) to match the object
        against: the in-box points of its detection crops when the checkpoint uses crops, else the
        whole scene's points inside its boxes (or all of them)."""
        crops = [(scene.crops[i], scene_feats.crops[i]) for i in crops_of(scene, entry.id, boxes)]
        if crops:
            return [in_box_region(c, f) for c, f in crops]
        rows = np.arange(len(scene.points_mm)) if not boxes else np.flatnonzero(points_in_boxes(scene.pixels, boxes))
        whole = scene_feats.whole
        return [(scene.points_mm[rows], whole[torch.as_tensor(rows, device=whole.device)], None)]

    def _solve_object(
        self,
        scene: PreparedScene,
        scene_feats: SceneFeatures,
        entry: ObjectEntry,
        boxes: list[tuple[float, float, float, float]] | None,
        max_instances: int,
        min_confidence: float,
        refine: bool,
        timings: dict[str, float],
    ) -> list[PoseResult]:
        removal_mm = max(2.0 * self.bundle.preprocess.voxel_mm, 0.05 * entry.diameter_mm)
        accepted: list[np.ndarray] = []  # posed model points of the accepted instances
        search = ObjectSearch(self.bundle, self.cfg, self.confidence_model, entry, self._cloud_features, refine, timings)
        obj_points = search.obj_points
        results: list[PoseResult] = []
        for region_mm, feats, crop in self._search_regions(scene, scene_feats, entry, boxes):
            # Region points no accepted pose explains yet (regions of two boxes may overlap).
            active = np.ones(len(region_mm), bool)
            for posed in accepted:
                active &= ~_points_near(region_mm, posed, removal_mm)
            first_here = len(results)
            while len(results) < max_instances:
                scene_idx = np.flatnonzero(active)
                best = search.best(scene, region_mm, feats, scene_idx)
                if best is None:
                    break
                pose = pose_result(entry, len(results), best)
                if pose.confidence < min_confidence or (results and pose.confidence < self.instance_threshold):
                    break
                results.append(pose)
                # Remove the scene points the accepted pose explains, then look for another instance.
                posed = obj_points @ pose.R.T + pose.t
                accepted.append(posed)
                active[scene_idx[_points_near(region_mm[scene_idx], posed, removal_mm)]] = False
            if crop is None or scene.crop_source is None:
                continue
            # The crop's first pose again from crops cut elsewhere in the box; later instances of
            # the region keep the poses found beside the first one.
            first = results[first_here] if len(results) > first_here else None
            if first is not None and self.cfg.recentre:
                first = more_confident(first, search.recentred(scene, crop, first))
            # Fall back when the pose is probably wrong, or when the crop gave none and the
            # object may still have an instance here.
            doubtful = first.confidence < self.instance_threshold if first is not None else len(results) < max_instances
            if self.cfg.fallback and doubtful:
                first = more_confident(first, search.fallback(scene, crop, first_here))
            if first is None:
                continue
            if len(results) == first_here:  # only the fallback found a pose here: the loop's rules
                if first.confidence < min_confidence or (results and first.confidence < self.instance_threshold):
                    continue
                results.append(first)
                accepted.append(obj_points @ first.R.T + first.t)
            elif first is not results[first_here]:
                results[first_here] = first
                accepted[first_here] = obj_points @ first.R.T + first.t
        return results

    def estimate(self, frame: Frame, **kwargs) -> EstimateResult:
        """prepare + scene_features + solve for one frame."""
        scene = self.prepare(frame, kwargs.get("detections", ()), objects=kwargs.get("objects"))
        start = time.perf_counter()
        feats = self.scene_features([scene])[0]
        network_ms = (time.perf_counter() - start) * 1e3
        poses, not_found, timings = self.solve(scene, feats, **kwargs)
        timings = {"preprocess": scene.timings_ms["preprocess"], "network": network_ms, **timings}
        timings["total"] = sum(timings.values())
        return EstimateResult(poses=poses, not_found=not_found, timings_ms=timings)


def _points_near(points: np.ndarray, reference: np.ndarray, radius: float) -> np.ndarray:
    """Boolean mask of `points` (N, 3) within `radius` mm of any of `reference` (M, 3)."""
    dist, _ = cKDTree(reference).query(points, k=1, distance_upper_bound=radius)
    return np.isfinite(dist)
