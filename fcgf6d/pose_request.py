"""`PoseRequest`: what one estimate asks, resolved against the model once.

The caller names objects by id or name and gives boxes; `resolve_request` turns that into the
model's entries, each asked-for object's boxes, and the instance counts, and checks the numbers.
`PoseEstimator.prepare` cuts crops and proposals for exactly that request and keeps it on the
scene; `PoseEstimator.solve` searches it, or a part of it (`PoseRequest.part`: evaluation and
calibration solve one object or one box at a time on a scene prepared for all of them).
docs/ARCHITECTURE.md ("One request") tells the whole flow.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

from fcgf6d.bundle import ModelBundle, ObjectEntry
from fcgf6d.frames import Detection

__all__ = ["PoseRequest", "resolve_request"]


@dataclass(frozen=True)
class PoseRequest:
    """One estimate's question in the model's terms.

    objects: the entries asked for, sorted by id, each once.
    detections: the boxes of asked-for objects, in the order given; an object without one is
        searched without a box (around its proposals).
    max_instances: instances per object, >= 1.
    min_confidence: in [0, 1]; poses below it are dropped.
    refine: ICP on the full-resolution depth after RANSAC.
    instances: {object id: instances it is prepared for} (with `proposals_per_instance` it
        multiplies an object's proposals); every asked-for object has one, `max_instances`
        unless the caller said otherwise.
    """

    objects: tuple[ObjectEntry, ...]
    detections: tuple[Detection, ...] = ()
    max_instances: int = 1
    min_confidence: float = 0.0
    refine: bool = False
    instances: Mapping[int, int] = field(default_factory=dict)

    @property
    def ids(self) -> list[int]:
        return [e.id for e in self.objects]

    @property
    def boxes(self) -> dict[int, list[tuple[float, float, float, float]]]:
        """{object id: its boxes, in order}, for the objects that have any."""
        out: dict[int, list[tuple[float, float, float, float]]] = {}
        for det in self.detections:
            out.setdefault(int(det.object_id), []).append(det.bbox)
        return out

    @property
    def box_free(self) -> list[int]:
        """Ids of the asked-for objects without a box, sorted."""
        boxed = {int(d.object_id) for d in self.detections}
        return [i for i in self.ids if i not in boxed]

    def part(self, objects: Sequence[int], detections: Sequence[Detection] = (), max_instances: int | None = None) -> PoseRequest:
        """The part of this request that asks for `objects` (ids) with `detections`, to solve on
        the scene prepared for all of it.

        Raises:
            ValueError: as `require_part_of`.
        """
        wanted = set(objects)
        part = PoseRequest(
            objects=tuple(e for e in self.objects if e.id in wanted),
            detections=tuple(detections),
            max_instances=self.max_instances if max_instances is None else _instances(max_instances),
            min_confidence=self.min_confidence,
            refine=self.refine,
            instances={i: n for i, n in self.instances.items() if i in wanted},
        )
        extra = sorted(wanted - set(part.ids))  # ids `self` does not ask for have no entry here
        if extra:
            raise ValueError(f"objects {extra} are not part of the prepared request (objects {self.ids})")
        part.require_part_of(self)
        return part

    def require_part_of(self, whole: PoseRequest) -> None:
        """Check that a scene prepared for `whole` can answer this request.

        Raises:
            ValueError: an object or box `whole` does not ask for, or an object that has boxes
                there asked for without one (the scene has no proposals for it).
        """
        extra = sorted(set(self.ids) - set(whole.ids))
        if extra:
            raise ValueError(f"objects {extra} are not part of the prepared request (objects {whole.ids})")
        prepared = {(int(d.object_id), tuple(d.bbox)) for d in whole.detections}
        unprepared = [(d.object_id, d.bbox) for d in self.detections if (int(d.object_id), tuple(d.bbox)) not in prepared]
        if unprepared:
            raise ValueError(f"boxes {unprepared} were not prepared with the scene")
        lost_box = sorted(set(self.box_free) - set(whole.box_free))
        if lost_box:
            raise ValueError(f"objects {lost_box} were prepared with boxes; ask for them with one of those boxes")


def resolve_request(
    bundle: ModelBundle,
    objects: Sequence[int | str] | None = None,
    detections: Sequence[Detection] = (),
    max_instances: int = 1,
    min_confidence: float = 0.0,
    refine: bool = False,
    instances: Mapping[int, int] | None = None,
) -> PoseRequest:
    """The request for `objects` (ids or names; None: every object of `bundle`) with
    `detections` as box priors: boxes of objects not asked for are dropped (nothing would
    answer them).

    Raises:
        KeyError: an object reference or a detection's object the model does not know (the
            message lists the catalogue).
        ValueError: `max_instances` < 1, `min_confidence` outside [0, 1], or an `instances`
            count < 1.
    """
    entries = (
        [bundle.objects[i] for i in sorted(bundle.objects)]
        if objects is None
        else sorted({e.id: e for e in (bundle.object_by_ref(o) for o in objects)}.values(), key=lambda e: e.id)
    )
    for det in detections:
        bundle.object_by_ref(int(det.object_id))
    asked = {e.id for e in entries}
    if not (math.isfinite(min_confidence) and 0.0 <= min_confidence <= 1.0):
        raise ValueError(f"min_confidence must be in [0, 1], got {min_confidence}")
    limit = _instances(max_instances)
    counts = {i: limit for i in asked}
    for i, n in (instances or {}).items():
        if i in asked:
            counts[i] = _instances(n)
    return PoseRequest(
        objects=tuple(entries),
        detections=tuple(d for d in detections if int(d.object_id) in asked),
        max_instances=limit,
        min_confidence=float(min_confidence),
        refine=bool(refine),
        instances=counts,
    )


def _instances(n: int) -> int:
    if n < 1:
        raise ValueError(f"max_instances must be >= 1, got {n}")
    return int(n)
