"""The object search: every candidate region of the objects asked for, searched in rounds under one rule.

A region is where an object may be: one of its detection boxes (the box's crop; on checkpoints
without crops the whole scene's points in the box, or everywhere) or, for an object asked for
without a box, one of its proposals (`fcgf6d.proposals`). Round 0 searches the crops prepared
with the frame. A region's plan may ask for more crops, and each later round cuts every crop the
plans asked for and puts them through the scene network together:

- a proposal object whose best pose scores below `proposal_stop_confidence` (or that wants more
  instances) asks for the crop of its next-ranked proposal ("proposal_crops"), while that one's
  colour evidence reaches `proposal_min_score`;
- with `fallback`, a box region whose pose is doubtful (below the calibrated threshold, or none)
  asks for crops of the box at the fallback centres ("fallback").

The search never runs the network itself: a round's clouds go to `passes` (`fcgf6d.passes`; in
the service, the engine's device thread) in `crop_passes` consecutive passes, and each object is
searched (in a thread of the search pool, `solve_threads`) as soon as its pass is back, so that
registration of the first objects overlaps the network pass of the next (docs/ARCHITECTURE.md).
Round 0 may also be given its features, computed beforehand (`PoseEstimator.scene_features`).

Every search matches, registers and verifies as `ObjectSearch.best` does. A region keeps its most
confident pose (`more_confident`); with `proposal_exclusion_share`, after every round the poses of
the objects searched without boxes are checked against each other (`fcgf6d.exclusion`): an excluded
pose neither settles its object nor is chosen. Each object's answer is chosen from its regions'
poses by `fcgf6d.instances.choose_instances` (re-scored by `rescored` where the reported confidence
is not the ranking one). The cut and the network share of a later round's crops count in their
stage; round 0's passes in "network" (with "queue", the wait for the device); the searches in
"registration" (and "refine").
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from concurrent.futures import Future
from typing import Any

import numpy as np
import torch
from scipy.spatial import cKDTree

from fcgf6d.bundle import ModelBundle, ObjectEntry
from fcgf6d.crops import crops_of, in_box_region
from fcgf6d.estimator_config import EstimatorConfig
from fcgf6d.exclusion import excluded_candidates
from fcgf6d.frames import (
    SOLVE_STAGES,
    PoseResult,
    PreparedScene,
    SceneCrop,
    SceneFeatures,
    StageTimes,
    points_in_boxes,
)
from fcgf6d.instances import accepts, choose_instances, rescored
from fcgf6d.passes import NetworkFn, PassResult, PassSlot, SearchThreads, split_passes
from fcgf6d.registration import ConfidenceModel
from fcgf6d.search import ObjectSearch, pose_result
from fcgf6d.search_rounds import (
    Box,
    Plan,
    Region,
    SearchRequest,
    box_plan,
    cancel_prefetched,
    poses_of,
    prefetch,
    proposal_lookahead,
    proposal_plan,
    run_plans,
)

__all__ = ["Region", "SearchPolicy"]


class SearchPolicy:
    """The search of a request's objects with one estimator's settings (see the module doc).

    Args:
        network: the scene network of the estimator: features of each cloud, on the device.
        confidence_model: the confidence that ranks candidates, stops the proposal search and
            decides what is doubtful.
        ranking_threshold: its decision threshold: a pose below it is doubtful (falls back), and
            second and later instances must reach it.
        reported: (model, threshold) of the confidence reported to the caller, when it is not
            `confidence_model` (a checkpoint whose section keeps a "ranking"): the chosen poses
            are re-scored with it, and `min_confidence` and the instance rule apply to that score.
    Attributes:
        threads: where its network passes and searches run (`SearchThreads.use`); at first the
            passes run in the calling thread.
    """

    def __init__(
        self,
        bundle: ModelBundle,
        cfg: EstimatorConfig,
        confidence_model: ConfidenceModel,
        network: NetworkFn,
        ranking_threshold: float,
        reported: tuple[ConfidenceModel, float] | None = None,
    ) -> None:
        self.bundle, self.cfg, self.confidence_model = bundle, cfg, confidence_model
        self.network, self.ranking_threshold, self.reported = network, ranking_threshold, reported
        # The outline evidence costs 0.5-1.5 ms per scored pose: computed for every candidate only
        # where it ranks them (or everything is collected); for the chosen poses alone where only
        # the reported confidence scores it.
        self.outline = cfg.evidence_features == "all" or "outline_continuity" in confidence_model.feature_names
        self.outline_for_report = not self.outline and reported is not None and "outline_continuity" in reported[0].feature_names
        self.threads = SearchThreads(cfg.solve_threads)

    def submit(self, request: SearchRequest, clouds: Sequence[Any], speculative: bool = False) -> Future[PassResult]:
        return self.threads.passes.submit(self.network, clouds, owner=request, speculative=speculative)

    def prefetches(self) -> bool:
        """Whether a request sends the crops its proposal plans will probably ask for ahead
        (`fcgf6d.search_rounds.prefetch`): with `prefetch_proposals`, passes that run aside, and
        the request alone (beside another one the device has its passes to run)."""
        return self.cfg.prefetch_proposals and self.threads.passes.runs_aside and self.threads.alone

    def submit_in_passes(self, request: SearchRequest, clouds: Sequence[Any]) -> list[PassSlot]:
        """`clouds` submitted in `crop_passes` consecutive passes of about equal size (in one
        beside other requests: their passes fill the device, and more, smaller passes batch
        less), each cloud's slot (its pass, its place in it, its share of the pass's voxels), in order."""
        slots: list[PassSlot] = []
        sizes = [len(c.coords) for c in clouds]
        parts = self.cfg.crop_passes if self.threads.alone else 1
        for group in split_passes(list(range(len(clouds))), sizes, parts):
            future = self.submit(request, [clouds[i] for i in group])
            voxels = sum(sizes[i] for i in group)
            slots += [PassSlot(future, n, sizes[i] / voxels) for n, i in enumerate(group)]
        return slots

    def solve(
        self,
        scene: PreparedScene,
        scene_feats: SceneFeatures | None,
        objects: Sequence[tuple[ObjectEntry, list[Box] | None]],
        max_instances: int,
        min_confidence: float,
        refine: bool,
        should_stop: Callable[[], bool] | None = None,
    ) -> tuple[list[PoseResult], list[int], dict[str, float]]:
        """Poses of `objects` ((entry, its boxes or None) each) in one prepared frame: (poses by
        object then instance, ids without a pose, stage timings in ms summed over objects).
        `scene_feats` None: round 0's features come through `passes` too."""
        # The caller's floor is on the reported score; a separate ranking searches without one.
        search_floor = min_confidence if self.reported is None else 0.0
        request = SearchRequest(scene, max_instances, search_floor, {}, StageTimes(SOLVE_STAGES), should_stop)
        with self.threads.solving():
            regions = self._search(request, scene_feats, objects, refine)
        poses: list[PoseResult] = []
        not_found: list[int] = []
        for entry, _ in objects:
            search = request.searches[entry.id]
            # Every candidate is checked against its look-alikes before the ranking: a region
            # whose pose is turned back to front may hold the object another region only resembles.
            candidates = [search.resolve_look_alike(scene, p) for p in poses_of(regions[entry.id]) if id(p) not in request.excluded]
            if self.chooses_by_reported and self.reported is not None:
                # Chosen by the confidence the caller gets (fitted on this checkpoint's renders,
                # colour included); the ranking one still leads each region's own search.
                scored = [self.reported_pose(request, entry.id, p) for p in candidates]
                chosen = choose_instances(entry, scored, max_instances, min_confidence, self.reported[1])
            else:
                chosen = choose_instances(entry, candidates, max_instances, search_floor, self.ranking_threshold)
                chosen = self.report(search, scene, chosen, min_confidence)
            poses.extend(chosen)
            if not chosen:
                not_found.append(entry.id)
        timings = request.timings.as_dict()
        if request.first_passes:  # every one is back: each object waited for its own
            first = [f.result() for f in request.first_passes]
            timings["network"] = sum(p.network_ms for p in first)
            timings["queue"] = first[0].wait_ms
            timings["batch_size"] = max(p.batch_size for p in first)
        return sorted(poses, key=lambda p: (p.object_id, p.instance)), not_found, timings

    def report(self, search: ObjectSearch, scene: PreparedScene, chosen: list[PoseResult], min_confidence: float) -> list[PoseResult]:
        """The chosen poses of `search`'s object as the caller gets them: with the reported
        confidence when it is not the ranking one (its outline computed first where only it
        scores one), and those that pass `min_confidence` and the instance rule on it."""
        if self.outline_for_report:
            chosen = [search.with_outline(scene, p) for p in chosen]
        return rescored(chosen, *self.reported, min_confidence) if self.reported is not None else chosen

    def object_search(self, entry: ObjectEntry, refine: bool, timings: StageTimes) -> ObjectSearch:
        """The search of one object under this policy's settings and ranking confidence."""
        return ObjectSearch(self.bundle, self.cfg, self.confidence_model, entry, refine, timings, self.outline)

    def search(
        self,
        scene: PreparedScene,
        scene_feats: SceneFeatures | None,
        objects: Sequence[tuple[ObjectEntry, list[Box] | None]],
        max_instances: int,
        min_confidence: float,
        refine: bool,
    ) -> tuple[dict[int, list[Region]], dict[str, float]]:
        """Every object's searched regions ({id: regions}: its boxes in order, or its proposals
        by rank) and the stage timings, which `solve` chooses among (tests read the regions)."""
        request = SearchRequest(scene, max_instances, min_confidence, {}, StageTimes(SOLVE_STAGES), None)
        with self.threads.solving():
            regions = self._search(request, scene_feats, objects, refine)
        return regions, request.timings.as_dict()

    def _search(
        self,
        request: SearchRequest,
        scene_feats: SceneFeatures | None,
        objects: Sequence[tuple[ObjectEntry, list[Box] | None]],
        refine: bool,
    ) -> dict[int, list[Region]]:
        """`search` within `request` (which keeps each object's `ObjectSearch`): the regions."""
        scene = request.scene
        firsts = []
        for entry, boxes in objects:
            request.searches[entry.id] = self.object_search(entry, refine, request.timings)
            proposals = scene.proposals.get(entry.id) if scene.proposals is not None and boxes is None else None
            wanted = boxes if proposals is None else [p.bbox for p in proposals[:1]]
            firsts.append((entry, boxes, proposals, crops_of(scene, entry.id, wanted)))
        features = self._first_features(request, scene_feats, firsts)
        try:
            if scene.crop_source is not None:
                prefetch(self, request, [proposal_lookahead(self, entry, p, 1) for entry, _, p, _ in firsts if p is not None])
            found = self.threads.map(
                lambda f: self._first_regions(request, f[0], f[1], f[2], f[3], features), firsts, request.speculating, request.first_passes
            )
            plans: list[Plan] = []
            for (entry, _, proposals, _), regions in zip(firsts, found):
                request.regions[entry.id] = regions
                if proposals is not None:
                    request.proposal_objects.append(entry.id)
                    plans.append(proposal_plan(self, request, entry, proposals))
                elif scene.crop_source is not None:
                    plans.extend(box_plan(self, request, region) for region in regions if region.crop is not None)
            self.exclude(request)
            run_plans(self, request, plans)
        finally:
            cancel_prefetched(request)
        return request.regions

    def exclude(self, request: SearchRequest) -> None:
        """Scene exclusion (`fcgf6d.exclusion`) among the objects searched without boxes: their
        regions' poses that it removes, into `request.excluded`."""
        share = self.cfg.proposal_exclusion_share
        if share is None or len(request.proposal_objects) < 2:
            return
        poses = {oid: poses_of(request.regions[oid]) for oid in request.proposal_objects}

        def support(oid: int, index: int) -> np.ndarray:
            pose = poses[oid][index]
            if id(pose) not in request.supports:
                request.supports[id(pose)] = (pose, request.searches[oid].support(request.scene, pose))
            return request.supports[id(pose)][1]

        confidences = {oid: [self.choosing_confidence(request, oid, p) for p in found] for oid, found in poses.items()}
        removed = excluded_candidates(confidences, support, share, self.cfg.proposal_exclusion_confidence)
        request.excluded = {id(poses[oid][i]) for oid, indices in removed.items() for i in indices}

    @property
    def chooses_by_reported(self) -> bool:
        """Whether candidates compete by the reported confidence (`choose_by_reported`, on a
        checkpoint whose ranking confidence is another one)."""
        return self.cfg.choose_by_reported and self.reported is not None

    def reported_pose(self, request: SearchRequest, oid: int, pose: PoseResult) -> PoseResult:
        """`pose` with the reported confidence (its outline computed first where only that one
        scores it), once per pose and request."""
        assert self.reported is not None
        if id(pose) not in request.reported_poses:
            outlined = request.searches[oid].with_outline(request.scene, pose) if self.outline_for_report else pose
            request.reported_poses[id(pose)] = (pose, dataclasses.replace(outlined, confidence=float(self.reported[0](outlined.evidence))))
        return request.reported_poses[id(pose)][1]

    def choosing_confidence(self, request: SearchRequest, oid: int, pose: PoseResult) -> float:
        """The confidence by which `pose` competes with other objects' candidates and settles
        its own object's search: the reported one where `chooses_by_reported`, else the ranking one."""
        return self.reported_pose(request, oid, pose).confidence if self.chooses_by_reported else pose.confidence

    # ------------------------------------------------------------------ round 0

    def _first_features(
        self, request: SearchRequest, scene_feats: SceneFeatures | None, firsts: list[tuple[ObjectEntry, Any, Any, list[int]]]
    ) -> Callable[[int | None], torch.Tensor]:
        """Round 0's features: crop i's (`None`: the whole-scene sample's), waiting for its pass.

        Given `scene_feats`, those. Else the whole-scene sample (when an object is searched in it)
        goes first, then the objects' crops in `crop_passes` passes of about equal size, in the
        objects' order: the first objects' searches start while the rest is in the network."""
        if scene_feats is not None:
            return lambda i: scene_feats.whole if i is None else scene_feats.crops[i]
        scene = request.scene
        ready: dict[int | None, PassSlot] = {}
        if scene.has_whole and any(not indices and proposals is None for _, _, proposals, indices in firsts):
            ready[None] = PassSlot(self.submit(request, [scene]), 0, 1.0)
        wanted = [i for *_, indices in firsts for i in indices]
        ready.update(zip(wanted, self.submit_in_passes(request, [scene.crops[i] for i in wanted])))
        request.first_passes.extend(dict.fromkeys(slot.future for slot in ready.values()))
        dim = next(iter(self.bundle.objects.values())).features.shape[1]

        def features(i: int | None) -> torch.Tensor:
            if i not in ready:  # an empty whole-scene sample
                return torch.zeros((0, dim), device=self.bundle.device)
            return ready[i].features()

        return features

    def _first_regions(
        self,
        request: SearchRequest,
        entry: ObjectEntry,
        boxes: list[Box] | None,
        proposals: list | None,
        indices: list[int],
        features: Callable[[int | None], torch.Tensor],
    ) -> list[Region]:
        """The object's regions searched in round 0, in order; each region's points explained by
        an earlier region's accepted poses are left out (two boxes may overlap)."""
        scene = request.scene
        spans: list[tuple[Box | None, np.ndarray, torch.Tensor, SceneCrop | None]]
        if indices:
            spans = [(scene.crops[i].bbox, *in_box_region(scene.crops[i], features(i))) for i in indices]
        elif proposals is not None:  # no proposal, or its crop had too few points: an empty region
            return [Region(entry, proposals[0].bbox, None)] if proposals else []
        else:
            rows = np.arange(len(scene.points_mm)) if not boxes else np.flatnonzero(points_in_boxes(scene.pixels, boxes))
            whole = features(None)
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
                accepted_here = accepts(pose.confidence, len(accepted), request.min_confidence, self.ranking_threshold)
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


def _points_near(points: np.ndarray, reference: np.ndarray, radius: float) -> np.ndarray:
    """Boolean mask of `points` (N, 3) within `radius` mm of any of `reference` (M, 3)."""
    dist, _ = cKDTree(reference).query(points, k=1, distance_upper_bound=radius)
    return np.isfinite(dist)
