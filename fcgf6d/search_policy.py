"""The object search: every candidate region of the objects asked for, searched in rounds under one rule.

A region is where an object may be: one of its detection boxes (the box's crop; on checkpoints
without crops the whole scene's points in the box, or everywhere) or, for an object asked for
without a box, one of its proposals (`fcgf6d.proposals`). Round 0 searches the crops prepared
with the frame. A region's plan may ask for more crops, and each later round cuts every crop the
plans asked for and puts them through the scene network in ONE batched pass:

- a proposal object whose best pose scores below `proposal_stop_confidence` (or that wants more
  instances) asks for the crop of its next-ranked proposal ("proposal_crops"), while that one's
  colour evidence reaches `proposal_min_score`;
- with `recentre`, a box region's pose asks for a crop of the box centred on the posed model
  ("recentre"); a doubtful pose (below the calibrated threshold, or none) asks, with `fallback`,
  for crops of the box at the fallback centres, each re-centred on its pose with `recentre`
  ("fallback").

Every search matches, registers and verifies as `ObjectSearch.best` does. A region keeps its most
confident pose (`more_confident`); with `proposal_exclusion_share`, after every round the poses of
the objects searched without boxes are checked against each other (`fcgf6d.exclusion`): an excluded
pose neither settles its object nor is chosen. Each object's answer is chosen from its regions'
poses by `fcgf6d.instances.choose_instances` (re-scored by `rescored` where the reported confidence
is not the ranking one). The cut and the network share of a round's crops count in their stage; the
searches in "registration" (and "refine").
"""

from __future__ import annotations

import time
from collections.abc import Callable, Generator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np
import torch
from scipy.spatial import cKDTree

from fcgf6d.bundle import ModelBundle, ObjectEntry
from fcgf6d.crops import crops_of, cut_crop, fallback_centres, in_box_region
from fcgf6d.estimator_config import EstimatorConfig
from fcgf6d.exclusion import excluded_candidates
from fcgf6d.frames import (
    SOLVE_STAGES,
    Cancelled,
    Detection,
    PoseResult,
    PreparedScene,
    SceneCrop,
    SceneFeatures,
    points_in_boxes,
)
from fcgf6d.instances import accepts, choose_instances, rescored
from fcgf6d.proposals import proposal_box
from fcgf6d.registration import ConfidenceModel
from fcgf6d.search import CloudFeatures, ObjectSearch, more_confident, pose_result

__all__ = ["Region", "SearchPolicy"]

Box = tuple[float, float, float, float]


@dataclass
class Region:
    """One place an object may be: its best pose so far, and further instances found in it."""

    entry: ObjectEntry
    bbox: Box | None  # None: the whole scene
    crop: SceneCrop | None  # the first crop searched (None: whole-scene points)
    best: PoseResult | None = None
    extra: list[PoseResult] = field(default_factory=list)

    def offer(self, pose: PoseResult | None) -> None:
        self.best = more_confident(self.best, pose)


@dataclass
class _CropRequest:
    """A crop a plan asks for: of the object's `bbox` around `centre_mm`, counted in `stage`;
    its pose is offered to `region`."""

    entry: ObjectEntry
    bbox: Box
    centre_mm: np.ndarray
    stage: str
    region: Region


# A region's plan: yields the crops it wants next, receives each one's pose (None: no pose).
Plan = Generator[list[_CropRequest], list[PoseResult | None], None]


@dataclass
class _Request:
    """One solve's per-request state."""

    scene: PreparedScene
    max_instances: int
    min_confidence: float
    searches: dict[int, ObjectSearch]
    timings: dict[str, float]
    should_stop: Callable[[], bool] | None
    regions: dict[int, list[Region]] = field(default_factory=dict)
    proposal_objects: list[int] = field(default_factory=list)  # searched without boxes
    excluded: set[int] = field(default_factory=set)  # id() of poses scene exclusion removed
    # id(pose) -> (the pose, its support_cells); holding the pose keeps its id from being reused
    supports: dict[int, tuple[PoseResult, np.ndarray]] = field(default_factory=dict)

    def stop_if_asked(self, where: str) -> None:
        if self.should_stop is not None and self.should_stop():
            raise Cancelled(f"the search stopped {where}")


class SearchPolicy:
    """The search of a request's objects with one estimator's settings (see the module doc).

    Args:
        confidence_model: the confidence that ranks candidates, stops the proposal search and
            decides what is doubtful.
        instance_threshold: its decision threshold: a pose below it is doubtful (falls back), and
            second and later instances must reach it.
        reported: (model, threshold) of the confidence reported to the caller, when it is not
            `confidence_model` (a checkpoint whose section keeps a "ranking"): the chosen poses
            are re-scored with it, and `min_confidence` and the instance rule apply to that score.
    """

    def __init__(
        self,
        bundle: ModelBundle,
        cfg: EstimatorConfig,
        confidence_model: ConfidenceModel,
        cloud_features: CloudFeatures,
        instance_threshold: float,
        reported: tuple[ConfidenceModel, float] | None = None,
    ) -> None:
        self.bundle, self.cfg, self.confidence_model = bundle, cfg, confidence_model
        self.cloud_features, self.instance_threshold, self.reported = cloud_features, instance_threshold, reported
        # The outline evidence costs 0.5-1.5 ms per scored pose: computed for every candidate only
        # where it ranks them (or everything is collected); for the chosen poses alone where only
        # the reported confidence scores it.
        self.outline = cfg.evidence_features == "all" or "outline_continuity" in confidence_model.feature_names
        self.outline_for_report = not self.outline and reported is not None and "outline_continuity" in reported[0].feature_names

    def solve(
        self,
        scene: PreparedScene,
        scene_feats: SceneFeatures,
        objects: Sequence[tuple[ObjectEntry, list[Box] | None]],
        max_instances: int,
        min_confidence: float,
        refine: bool,
        should_stop: Callable[[], bool] | None = None,
    ) -> tuple[list[PoseResult], list[int], dict[str, float]]:
        """Poses of `objects` ((entry, its boxes or None) each) in one prepared frame: (poses by
        object then instance, ids without a pose, stage timings in ms summed over objects)."""
        # The caller's floor is on the reported score; a separate ranking searches without one.
        search_floor = min_confidence if self.reported is None else 0.0
        request = _Request(scene, max_instances, search_floor, {}, dict.fromkeys(SOLVE_STAGES, 0.0), should_stop)
        regions = self._search(request, scene_feats, objects, refine)
        poses: list[PoseResult] = []
        not_found: list[int] = []
        for entry, _ in objects:
            candidates = [p for p in _poses_of(regions[entry.id]) if id(p) not in request.excluded]
            chosen = choose_instances(entry, candidates, max_instances, search_floor, self.instance_threshold)
            chosen = self.report(request.searches[entry.id], scene, chosen, min_confidence)
            poses.extend(chosen)
            if not chosen:
                not_found.append(entry.id)
        return sorted(poses, key=lambda p: (p.object_id, p.instance)), not_found, request.timings

    def report(self, search: ObjectSearch, scene: PreparedScene, chosen: list[PoseResult], min_confidence: float) -> list[PoseResult]:
        """The chosen poses of `search`'s object as the caller gets them: with the reported
        confidence when it is not the ranking one (its outline computed first where only it
        scores one), and those that pass `min_confidence` and the instance rule on it."""
        if self.outline_for_report:
            chosen = [search.with_outline(scene, p) for p in chosen]
        return rescored(chosen, *self.reported, min_confidence) if self.reported is not None else chosen

    def object_search(self, entry: ObjectEntry, refine: bool, timings: dict[str, float]) -> ObjectSearch:
        """The search of one object under this policy's settings and ranking confidence."""
        return ObjectSearch(self.bundle, self.cfg, self.confidence_model, entry, self.cloud_features, refine, timings, self.outline)

    def search(
        self,
        scene: PreparedScene,
        scene_feats: SceneFeatures,
        objects: Sequence[tuple[ObjectEntry, list[Box] | None]],
        max_instances: int,
        min_confidence: float,
        refine: bool,
        should_stop: Callable[[], bool] | None = None,
    ) -> tuple[dict[int, list[Region]], dict[str, float]]:
        """Every object's searched regions ({id: regions}: its boxes in order, or its proposals
        by rank) and the stage timings; `solve` chooses among them."""
        request = _Request(scene, max_instances, min_confidence, {}, dict.fromkeys(SOLVE_STAGES, 0.0), should_stop)
        return self._search(request, scene_feats, objects, refine), request.timings

    def _search(
        self, request: _Request, scene_feats: SceneFeatures, objects: Sequence[tuple[ObjectEntry, list[Box] | None]], refine: bool
    ) -> dict[int, list[Region]]:
        """`search` within `request` (which keeps each object's `ObjectSearch`): the regions."""
        scene, timings = request.scene, request.timings
        plans: list[Plan] = []
        for entry, boxes in objects:
            request.searches[entry.id] = self.object_search(entry, refine, timings)
            proposals = scene.proposals.get(entry.id) if scene.proposals is not None and boxes is None else None
            request.regions[entry.id] = self._first_regions(request, entry, boxes, scene_feats, proposals)
            if proposals is not None:
                request.proposal_objects.append(entry.id)
                plans.append(self._proposal_plan(request, entry, proposals))
            elif scene.crop_source is not None:
                plans.extend(self._box_plan(request, region) for region in request.regions[entry.id] if region.crop is not None)
        self._exclude(request)
        self._run_plans(request, plans)
        return request.regions

    def _exclude(self, request: _Request) -> None:
        """Scene exclusion (`fcgf6d.exclusion`) among the objects searched without boxes: their
        regions' poses that it removes, into `request.excluded`."""
        share = self.cfg.proposal_exclusion_share
        if share is None or len(request.proposal_objects) < 2:
            return
        poses = {oid: _poses_of(request.regions[oid]) for oid in request.proposal_objects}

        def support(oid: int, index: int) -> np.ndarray:
            pose = poses[oid][index]
            if id(pose) not in request.supports:
                request.supports[id(pose)] = (pose, request.searches[oid].support(request.scene, pose))
            return request.supports[id(pose)][1]

        confidences = {oid: [p.confidence for p in found] for oid, found in poses.items()}
        removed = excluded_candidates(confidences, support, share, self.cfg.proposal_exclusion_confidence)
        request.excluded = {id(poses[oid][i]) for oid, indices in removed.items() for i in indices}

    # ------------------------------------------------------------------ round 0

    def _first_regions(
        self, request: _Request, entry: ObjectEntry, boxes: list[Box] | None, scene_feats: SceneFeatures, proposals: list | None
    ) -> list[Region]:
        """The object's regions searched in round 0, in order; each region's points explained by
        an earlier region's accepted poses are left out (two boxes may overlap)."""
        scene = request.scene
        wanted = boxes if proposals is None else [p.bbox for p in proposals[:1]]
        indices = crops_of(scene, entry.id, wanted)
        spans: list[tuple[Box | None, np.ndarray, torch.Tensor, SceneCrop | None]]
        if indices:
            spans = [(scene.crops[i].bbox, *in_box_region(scene.crops[i], scene_feats.crops[i])) for i in indices]
        elif proposals is not None:  # no proposal, or its crop had too few points: an empty region
            return [Region(entry, proposals[0].bbox, None)] if proposals else []
        else:
            rows = np.arange(len(scene.points_mm)) if not boxes else np.flatnonzero(points_in_boxes(scene.pixels, boxes))
            whole = scene_feats.whole
            spans = [(None, scene.points_mm[rows], whole[torch.as_tensor(rows, device=whole.device)], None)]
        search = request.searches[entry.id]
        limit = 1 if proposals is not None else request.max_instances  # a proposal is one candidate instance
        removal_mm = max(2.0 * self.bundle.preprocess.voxel_mm, 0.05 * entry.diameter_mm)
        accepted: list[np.ndarray] = []  # posed model points of the poses found so far
        regions = []
        for bbox, region_mm, feats, crop in spans:
            request.stop_if_asked(f"before object {entry.id}")
            region = Region(entry, bbox, crop)
            active = np.ones(len(region_mm), bool)
            for posed in accepted:
                active &= ~_points_near(region_mm, posed, removal_mm)
            found: list[PoseResult] = []
            while len(found) < limit:
                scene_idx = np.flatnonzero(active)
                best = search.best(scene, region_mm, feats, scene_idx)
                if best is None:
                    break
                pose = pose_result(entry, 0, best)
                accepted_here = accepts(pose.confidence, len(accepted), request.min_confidence, self.instance_threshold)
                if found and not accepted_here:
                    break
                found.append(pose)
                if not accepted_here:
                    break  # kept as the region's candidate; explains nothing yet
                # Remove the scene points the pose explains, then look for another instance.
                posed = search.obj_points @ pose.R.T + pose.t
                accepted.append(posed)
                active[scene_idx[_points_near(region_mm[scene_idx], posed, removal_mm)]] = False
            region.best, region.extra = (found[0], found[1:]) if found else (None, [])
            regions.append(region)
        return regions

    # ------------------------------------------------------------------ plans

    def _proposal_plan(self, request: _Request, entry: ObjectEntry, proposals: list) -> Plan:
        """The object's later-ranked proposals, one per round, while it is unsettled."""
        regions = request.regions[entry.id]
        stop = self.cfg.proposal_stop_confidence
        for rank, proposal in enumerate(proposals):
            if rank > 0:
                settled = any(r.best is not None and r.best.confidence >= stop and id(r.best) not in request.excluded for r in regions)
                if (request.max_instances == 1 and settled) or proposal.score < self.cfg.proposal_min_score:
                    return  # proposals come best-scored first: the rest have less colour evidence still
                regions.append(Region(entry, proposal.bbox, None))
                yield [_CropRequest(entry, proposal.bbox, proposal.centre_mm, "proposal_crops", regions[-1])]
            elif not regions:
                continue
            region = regions[-1]
            if self.cfg.proposal_recentre and region.best is not None and region.best.confidence < stop:
                centre = request.searches[entry.id].posed_centre(region.best)
                bbox = proposal_box(centre, entry.diameter_mm, request.scene.K, request.scene.depth_mm.shape, self.cfg.proposal.box_radius)
                yield [_CropRequest(entry, bbox, centre, "proposal_crops", region)]

    def _box_plan(self, request: _Request, region: Region) -> Plan:
        """Re-centred and fallback crops of one box region (see the module doc)."""
        search, scene = request.searches[region.entry.id], request.scene
        assert region.crop is not None and region.bbox is not None and scene.crop_source is not None
        diameter = region.entry.diameter_mm
        if self.cfg.recentre and region.best is not None:
            centre = search.posed_centre(region.best)
            crop_centre = region.crop.centre_mm
            if crop_centre is None or np.linalg.norm(centre - crop_centre) >= self.cfg.recentre_min_shift * diameter:
                yield [_CropRequest(region.entry, region.bbox, centre, "recentre", region)]
        floor = max(self.instance_threshold, request.min_confidence)
        if not self.cfg.fallback or (region.best is not None and region.best.confidence >= floor):
            return
        points_mm, _, pixels = scene.crop_source
        centres = fallback_centres(
            points_mm,
            pixels,
            region.bbox,
            scene.K,
            diameter,
            self.cfg.fallback_ray_quantiles,
            self.cfg.fallback_depth_bands,
        )
        poses = yield [_CropRequest(region.entry, region.bbox, c, "fallback", region) for c in centres]
        found = [p for p in poses if p is not None]
        if self.cfg.recentre and found:
            yield [_CropRequest(region.entry, region.bbox, search.posed_centre(p), "fallback", region) for p in found]

    def _run_plans(self, request: _Request, plans: list[Plan]) -> None:
        """Drive the plans round by round: each round's crops in one network pass, then searched;
        every pose is offered to its region (and scene exclusion redone) before the plans see them."""
        asks = [(plan, wanted) for plan in plans if (wanted := _advance(plan, None))]
        rounds = 0
        while asks:
            rounds += 1
            request.stop_if_asked(f"before round {rounds}")
            jobs = [(plan, ask) for plan, wanted in asks for ask in wanted]
            poses = self._search_fresh_crops(request, [ask for _, ask in jobs])
            by_plan: dict[int, list[PoseResult | None]] = {}
            for (plan, ask), pose in zip(jobs, poses):
                ask.region.offer(pose)
                by_plan.setdefault(id(plan), []).append(pose)
            self._exclude(request)
            asks = [(plan, wanted) for plan, _ in asks if (wanted := _advance(plan, by_plan[id(plan)]))]

    def _search_fresh_crops(self, request: _Request, asks: list[_CropRequest]) -> list[PoseResult | None]:
        """Cut each asked crop from the full-resolution cloud, ONE network pass for all, then
        search each: a pose (instance 0) or None per ask."""
        assert request.scene.crop_source is not None
        crops: list[SceneCrop | None] = []
        for ask in asks:
            start = time.perf_counter()
            rng = np.random.default_rng(self.cfg.seed)  # the same crop for the same centre, whatever ran before
            det = Detection(ask.entry.id, ask.bbox)
            crops.append(cut_crop(*request.scene.crop_source, None, det, self.bundle, rng, centre=ask.centre_mm))
            request.timings[ask.stage] += (time.perf_counter() - start) * 1e3
        cut = [(c, ask) for c, ask in zip(crops, asks) if c is not None and c.in_box.any()]
        start = time.perf_counter()
        feats = self.cloud_features([c for c, _ in cut])
        network_ms = (time.perf_counter() - start) * 1e3
        voxels = sum(len(c.coords) for c, _ in cut) or 1
        for c, ask in cut:  # the batched pass, shared by the crops' voxel counts
            request.timings[ask.stage] += network_ms * len(c.coords) / voxels
        by_crop = {id(c): f for (c, _), f in zip(cut, feats)}

        def search_one(item: tuple[SceneCrop | None, _CropRequest]) -> PoseResult | None:
            crop, ask = item
            entry = ask.entry
            if crop is None or id(crop) not in by_crop:
                return None
            request.stop_if_asked(f"before a crop of object {entry.id}")
            region_mm, region_feats, _ = in_box_region(crop, by_crop[id(crop)])
            best = request.searches[entry.id].best(request.scene, region_mm, region_feats, np.arange(len(region_mm)))
            return None if best is None else pose_result(entry, 0, best)

        items = list(zip(crops, asks))
        workers = min(self.cfg.solve_threads, len(items))
        if workers > 1:  # each search is independent and seeded alike: the same poses either way
            with ThreadPoolExecutor(workers, thread_name_prefix="pose-solve") as pool:
                return list(pool.map(search_one, items))
        return [search_one(item) for item in items]


def _poses_of(regions: Sequence[Region]) -> list[PoseResult]:
    """Every pose the regions found (each one's best, then its further instances)."""
    return [p for r in regions for p in (r.best, *r.extra) if p is not None]


def _advance(plan: Plan, poses: list[PoseResult | None] | None) -> list[_CropRequest]:
    """The plan's next asks after it receives `poses` (None: start it); [] once it is done."""
    try:
        wanted = next(plan) if poses is None else plan.send(poses)
    except StopIteration:
        return []
    return wanted


def _points_near(points: np.ndarray, reference: np.ndarray, radius: float) -> np.ndarray:
    """Boolean mask of `points` (N, 3) within `radius` mm of any of `reference` (M, 3)."""
    dist, _ = cKDTree(reference).query(points, k=1, distance_upper_bound=radius)
    return np.isfinite(dist)
