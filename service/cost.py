"""What a request will cost, predicted from its shape before any heavy work, and its admission.

A request's work is counted in the units the estimator spends it in (docs/service.md, "Cost
model"):
- crops: point clouds through the scene network, each kept with its features until the answer:
  every detection box's crop plus, in the worst case (a doubtful pose), its fallback crops, and
  each box-free object's proposal crops (its proposal count x `max_instances`, capped);
- searches: matching + RANSAC + verification runs: a box crop is searched once per instance
  asked for, a proposal crop once.

`CostModel` turns that work and the image size into seconds and MiB with coefficients fitted on
measurements (`bench/request_cost.py`, the 2-core development CPU); `Admission.check` refuses a request
predicted to exceed the request timeout or the whole memory budget with 422 over_budget; the
engine then holds the predicted MiB and seconds while the request runs (`Engine.reserve`: 503
while they do not fit beside the running requests'), so that the running requests never add more
than the memory budget together, nor more work than they can finish in time.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

from pydantic import BaseModel, ConfigDict, Field

from service.errors import ApiError

__all__ = ["Admission", "CostModel", "RequestShape", "Work", "request_work"]


@dataclass(frozen=True)
class RequestShape:
    """pixels: width x height; boxes: detection boxes; free_proposals: each object searched
    without a box, its proposal crops; instances: `max_instances`."""

    pixels: int
    boxes: int
    free_proposals: tuple[int, ...]
    instances: int


@dataclass(frozen=True)
class Work:
    crops: int
    searches: int


def request_work(shape: RequestShape, fallback_crops: int) -> Work:
    """The worst-case work of `shape` when each doubtful box takes `fallback_crops` more crops."""
    box_crops = shape.boxes * (1 + fallback_crops)
    free = sum(shape.free_proposals)
    return Work(crops=box_crops + free, searches=box_crops * shape.instances + free)


class CostModel(BaseModel):
    """seconds = s_fixed + s_per_mpx Mpx + s_per_crop crops, the request alone on an idle
    server; MiB = mb_fixed + mb_per_mpx Mpx + mb_per_early_crop min(crops, early_crops) +
    mb_per_crop crops, an upper bound of its peak RSS above idle (a request's first crops cost
    the most: later rounds, fallback crops and further proposals, reuse what earlier ones freed).

    Defaults: fitted by `bench/request_cost.py` on the 2-core development CPU with lmo@19, 13
    request shapes from 1 to 192 crops and 0.3 to 2.3 Mpx (docs/service.md, "Cost model"):
    time by non-negative least squares (searches per crop, `max_instances` on boxes, added
    nothing measurable), memory as the tightest upper envelope of every case.
    """

    model_config = ConfigDict(extra="forbid")

    s_fixed: float = Field(0.0, ge=0)
    s_per_mpx: float = Field(3.73, ge=0)
    s_per_crop: float = Field(0.121, ge=0)
    mb_fixed: float = Field(0.0, ge=0)
    mb_per_mpx: float = Field(319.0, ge=0)
    mb_per_early_crop: float = Field(6.3, ge=0)
    early_crops: int = Field(64, ge=0)
    mb_per_crop: float = Field(1.67, ge=0)

    def seconds(self, shape: RequestShape, work: Work) -> float:
        return self.s_fixed + self.s_per_mpx * shape.pixels / 1e6 + self.s_per_crop * work.crops

    def mebibytes(self, shape: RequestShape, work: Work) -> float:
        early = min(work.crops, self.early_crops)
        return self.mb_fixed + self.mb_per_mpx * shape.pixels / 1e6 + self.mb_per_early_crop * early + self.mb_per_crop * work.crops


@dataclass(frozen=True)
class Admission:
    """The served model's side of admission.

    resolve: an object reference (id or name) -> its id, None when unknown (refused later);
    proposals_of: (object id, instances) -> that object's proposal crops when searched without
        a box; every_object: the catalogue's ids (a request without `objects` asks for all);
    fallback_crops: crops a doubtful box adds; seconds_limit / mebibytes_limit: the most one
        request may be predicted to take (a share of the request timeout; the memory budget).
    """

    cost: CostModel
    resolve: Callable[[int | str], int | None]
    proposals_of: Callable[[int, int], int]
    every_object: Sequence[int]
    fallback_crops: int
    seconds_limit: float
    mebibytes_limit: float

    def shape(self, pixels: int, boxed: Sequence[int | str], objects: Sequence[int | str] | None, instances: int) -> RequestShape:
        """The shape of a request for `objects` (None: all) with boxes for `boxed` (one reference
        per box); unknown references are left out (the request is refused for them later)."""
        known = [i for i in (self.resolve(ref) for ref in (self.every_object if objects is None else objects)) if i is not None]
        with_box = {self.resolve(ref) for ref in boxed}
        free = tuple(self.proposals_of(i, instances) for i in dict.fromkeys(known) if i not in with_box)
        return RequestShape(pixels=pixels, boxes=len(boxed), free_proposals=free, instances=instances)

    def check(self, shape: RequestShape, size: str) -> tuple[float, float]:
        """The predicted (peak MiB, seconds) of `shape` (what the request reserves while it runs).

        Raises:
            ApiError: 422 over_budget when it is predicted past the time or the memory limit.
        """
        work = request_work(shape, self.fallback_crops)
        seconds, mebibytes = self.cost.seconds(shape, work), self.cost.mebibytes(shape, work)
        what = (
            f"this request ({size} pixels, {shape.boxes} detections, {len(shape.free_proposals)} objects without a box, "
            f"max_instances {shape.instances}: {work.crops} crops, {work.searches} searches)"
        )
        advice = "send fewer detections or objects, a lower max_instances or a smaller image, or split it into several requests"
        if seconds > self.seconds_limit:
            raise ApiError(
                422,
                "over_budget",
                f"{what} would take about {seconds:.1f} s, more than this server admits ({self.seconds_limit:g} s, a share of its request timeout); {advice}",
            )
        if mebibytes > self.mebibytes_limit:
            raise ApiError(
                422,
                "over_budget",
                f"{what} would need about {mebibytes:.0f} MiB, more than this server's memory budget of {self.mebibytes_limit:.0f} MiB; {advice}",
            )
        return mebibytes, seconds
