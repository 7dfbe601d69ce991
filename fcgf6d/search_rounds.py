"""The later rounds of a search: what each region's plan asks for, and how a round runs.

`fcgf6d.search_policy` (its module doc tells the rule) searches round 0 and starts a plan per
region; `run_plans` drives them: each round cuts every crop the plans asked for, sends them
through the network (`SearchPolicy.submit`) and searches each as its pass comes back.

A round's searches cannot start before its pass, and the next round's pass cannot start before
they end: alone, a request would keep the device idle while it searches. So where passes run
aside (the service's device thread) and the request is alone (`SearchThreads.alone`), each crop
a proposal plan asks for names the crop it would ask for next (`CropRequest.lookahead`), and that
one is cut and sent ahead as a speculative pass (`prefetch`), which the device runs only when
nothing else waits. The next round takes it from `SearchRequest.prefetched` if its plan does ask
for it (one still waiting for the device is withdrawn and goes with the round's own pass);
what is left at the end is cancelled. The crops are the same whenever they are cut (each is
seeded by the estimator's seed), so only the pass a crop shares changes, by float summation order.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Generator, Sequence
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from fcgf6d.bundle import ObjectEntry
from fcgf6d.crops import cut_crop, fallback_centres, in_box_region
from fcgf6d.frames import Cancelled, Detection, PoseResult, PreparedScene, SceneCrop, StageTimes
from fcgf6d.passes import PassResult, PassSlot
from fcgf6d.search import ObjectSearch, more_confident, pose_result

if TYPE_CHECKING:
    from fcgf6d.search_policy import SearchPolicy

__all__ = [
    "Box",
    "CropAhead",
    "CropRequest",
    "Plan",
    "Prefetched",
    "Region",
    "SearchRequest",
    "box_plan",
    "cancel_prefetched",
    "poses_of",
    "prefetch",
    "proposal_lookahead",
    "proposal_plan",
    "run_plans",
]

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


@dataclass(frozen=True)
class CropAhead:
    """A crop a plan will probably ask for next: the object's `bbox` around `centre_mm`."""

    entry: ObjectEntry
    bbox: Box
    centre_mm: np.ndarray

    @property
    def key(self) -> tuple[int, Box, tuple[float, ...]]:
        return self.entry.id, self.bbox, tuple(float(v) for v in self.centre_mm)


@dataclass
class CropRequest:
    """A crop a plan asks for: of the object's `bbox` around `centre_mm`, counted in `stage`;
    its pose is offered to `region`. `lookahead`: the crop the plan would ask for after it."""

    entry: ObjectEntry
    bbox: Box
    centre_mm: np.ndarray
    stage: str
    region: Region
    lookahead: CropAhead | None = None

    @property
    def key(self) -> tuple[int, Box, tuple[float, ...]]:
        return CropAhead(self.entry, self.bbox, self.centre_mm).key


@dataclass(frozen=True)
class Prefetched:
    """A crop cut ahead (None: too few points) with its cut time (ms) and its speculative pass."""

    crop: SceneCrop | None
    cut_ms: float
    slot: PassSlot | None


# A region's plan: yields the crops it wants next, receives each one's pose (None: no pose).
Plan = Generator[list[CropRequest], list[PoseResult | None], None]


@dataclass
class SearchRequest:
    """One solve's per-request state."""

    scene: PreparedScene
    max_instances: int
    min_confidence: float
    searches: dict[int, ObjectSearch]
    timings: StageTimes
    should_stop: Callable[[], bool] | None
    regions: dict[int, list[Region]] = field(default_factory=dict)
    proposal_objects: list[int] = field(default_factory=list)  # searched without boxes
    excluded: set[int] = field(default_factory=set)  # id() of poses scene exclusion removed
    # id(pose) -> (the pose, its support_cells); holding the pose keeps its id from being reused
    supports: dict[int, tuple[PoseResult, np.ndarray]] = field(default_factory=dict)
    # Each pose with its reported confidence (SearchPolicy.reported_pose), made once however
    # often the rounds, the exclusion and the choice ask; the pose is kept so its id stays its own.
    reported_poses: dict[int, tuple[PoseResult, PoseResult]] = field(default_factory=dict)
    first_passes: list[Future[PassResult]] = field(default_factory=list)  # round 0's, in submission order
    # The crops sent ahead (`prefetch`) that no round has taken yet, by `CropAhead.key`.
    prefetched: dict[tuple[int, Box, tuple[float, ...]], Prefetched] = field(default_factory=dict)
    # Once it sends passes ahead, the request searches in one thread: the device thread takes the other core.
    speculating: bool = False

    def stop_if_asked(self, where: str) -> None:
        if self.should_stop is not None and self.should_stop():
            raise Cancelled(f"the search stopped {where}")


def proposal_plan(policy: SearchPolicy, request: SearchRequest, entry: ObjectEntry, proposals: list) -> Plan:
    """The object's later-ranked proposals, one per round, while it is unsettled."""
    regions = request.regions[entry.id]
    stop = policy.cfg.proposal_stop_confidence
    for rank, proposal in enumerate(proposals[1:], start=1):  # the first-ranked one was searched in round 0
        settled = any(
            r.best is not None and id(r.best) not in request.excluded and policy.choosing_confidence(request, entry.id, r.best) >= stop
            for r in regions
        )
        if (request.max_instances == 1 and settled) or proposal.score < policy.cfg.proposal_min_score:
            return  # proposals come best-scored first: the rest have less colour evidence still
        regions.append(Region(entry, proposal.bbox, None))
        ahead = proposal_lookahead(policy, entry, proposals, rank + 1)
        yield [CropRequest(entry, proposal.bbox, proposal.centre_mm, "proposal_crops", regions[-1], ahead)]


def proposal_lookahead(policy: SearchPolicy, entry: ObjectEntry, proposals: list, rank: int) -> CropAhead | None:
    """The crop of the object's proposal `rank`, the one its plan asks for next while unsettled
    (None: there is none, or its colour evidence is too weak to be searched)."""
    if rank >= len(proposals) or proposals[rank].score < policy.cfg.proposal_min_score:
        return None
    return CropAhead(entry, proposals[rank].bbox, proposals[rank].centre_mm)


def box_plan(policy: SearchPolicy, request: SearchRequest, region: Region) -> Plan:
    """The fallback crops of one box region whose pose is doubtful (see the module doc)."""
    scene = request.scene
    assert region.crop is not None and region.bbox is not None and scene.crop_source is not None
    floor = max(policy.ranking_threshold, request.min_confidence)
    if not policy.cfg.fallback or (region.best is not None and region.best.confidence >= floor):
        return
    points_mm, _, pixels = scene.crop_source
    centres = fallback_centres(
        points_mm,
        pixels,
        region.bbox,
        scene.K,
        region.entry.diameter_mm,
        policy.cfg.fallback_ray_quantiles,
        policy.cfg.fallback_depth_bands,
    )
    yield [CropRequest(region.entry, region.bbox, c, "fallback", region) for c in centres]


def run_plans(policy: SearchPolicy, request: SearchRequest, plans: list[Plan]) -> None:
    """Drive the plans round by round: each round's crops in one network pass, then searched;
    every pose is offered to its region (and scene exclusion redone) before the plans see them."""
    asks = [(plan, wanted) for plan in plans if (wanted := _advance(plan, None))]
    rounds = 0
    while asks:
        rounds += 1
        request.stop_if_asked(f"before round {rounds}")
        jobs = [(plan, ask) for plan, wanted in asks for ask in wanted]
        poses = search_fresh_crops(policy, request, [ask for _, ask in jobs])
        by_plan: dict[int, list[PoseResult | None]] = {}
        for (plan, ask), pose in zip(jobs, poses):
            ask.region.offer(pose)
            by_plan.setdefault(id(plan), []).append(pose)
        policy.exclude(request)
        asks = [(plan, wanted) for plan, _ in asks if (wanted := _advance(plan, by_plan[id(plan)]))]


def _cut(policy: SearchPolicy, request: SearchRequest, ask: CropAhead | CropRequest) -> tuple[SceneCrop | None, float]:
    """The crop `ask` names, cut from the full-resolution cloud (None: too few points), and its cut time in ms."""
    assert request.scene.crop_source is not None
    start = time.perf_counter()
    rng = np.random.default_rng(policy.cfg.seed)  # the same crop for the same centre, whatever ran before
    crop = cut_crop(*request.scene.crop_source, Detection(ask.entry.id, ask.bbox), policy.bundle, rng, centre=ask.centre_mm)
    return (crop if crop is not None and crop.in_box.any() else None), (time.perf_counter() - start) * 1e3


def prefetch(policy: SearchPolicy, request: SearchRequest, aheads: Sequence[CropAhead | None]) -> None:
    """Cut the crops `aheads` name and send them ahead in one speculative pass (module doc);
    nothing unless the policy prefetches for this request now (`SearchPolicy.prefetches`)."""
    aheads = [a for a in aheads if a is not None and a.key not in request.prefetched]
    if not aheads or not policy.prefetches():
        return
    cut = [(ahead, *_cut(policy, request, ahead)) for ahead in aheads]
    clouds = [crop for _, crop, _ in cut if crop is not None]
    future = policy.submit(request, clouds, speculative=True)
    request.speculating = True
    voxels = sum(len(c.coords) for c in clouds) or 1
    index = 0
    for ahead, crop, cut_ms in cut:
        slot = None if crop is None else PassSlot(future, index, len(crop.coords) / voxels)
        index += crop is not None
        request.prefetched[ahead.key] = Prefetched(crop, cut_ms, slot)


def cancel_prefetched(request: SearchRequest) -> None:
    """Withdraw the speculative passes no round took (one already running ends unread)."""
    for ahead in request.prefetched.values():
        if ahead.slot is not None:
            ahead.slot.future.cancel()
    request.prefetched.clear()


def search_fresh_crops(policy: SearchPolicy, request: SearchRequest, asks: list[CropRequest]) -> list[PoseResult | None]:
    """Cut each asked crop from the full-resolution cloud (or take it from `request.prefetched`),
    put the fresh ones through the network in `crop_passes` passes, send the plans' lookaheads
    ahead (`prefetch`), and search each crop as its pass comes back: a pose (instance 0) or None
    per ask."""
    cut: dict[int, SceneCrop] = {}
    ready: dict[int, PassSlot] = {}
    for k, ask in enumerate(asks):
        ahead = request.prefetched.pop(ask.key, None)
        crop, cut_ms = (ahead.crop, ahead.cut_ms) if ahead is not None else _cut(policy, request, ask)
        request.timings.add(ask.stage, cut_ms)
        if crop is None:
            continue
        cut[k] = crop
        # A speculative pass still waiting behind others is withdrawn: its crop goes in this round's pass.
        if ahead is not None and ahead.slot is not None and not ahead.slot.future.cancel():
            ready[k] = ahead.slot
    fresh = [k for k in cut if k not in ready]
    ready.update(zip(fresh, policy.submit_in_passes(request, [cut[k] for k in fresh])))
    prefetch(policy, request, [ask.lookahead for ask in asks])

    def search_one(k: int) -> PoseResult | None:
        if k not in ready:
            return None
        slot = ready[k]
        feats = slot.features()
        entry = asks[k].entry
        request.timings.add(asks[k].stage, slot.future.result().network_ms * slot.share)  # the pass, shared by voxel count
        request.stop_if_asked(f"before a crop of object {entry.id}")
        region_mm, region_feats, _ = in_box_region(cut[k], feats)
        best = request.searches[entry.id].best(request.scene, region_mm, region_feats, np.arange(len(region_mm)))
        return None if best is None else pose_result(entry, 0, best)

    # Each search is independent and seeded alike: the same poses in any thread.
    return policy.threads.map(search_one, list(range(len(asks))), request.speculating)


def poses_of(regions: Sequence[Region]) -> list[PoseResult]:
    """Every pose the regions found (each one's best, then its further instances)."""
    return [p for r in regions for p in (r.best, *r.extra) if p is not None]


def _advance(plan: Plan, poses: list[PoseResult | None] | None) -> list[CropRequest]:
    """The plan's next asks after it receives `poses` (None: start it); [] once it is done."""
    try:
        wanted = next(plan) if poses is None else plan.send(poses)
    except StopIteration:
        return []
    return wanted
