"""Turn the multipart parts of `POST /estimate` into a validated `EstimateInput`.

Status codes follow API.md: 422 when a part is missing or of the wrong type (a number that is
not a number), 400 when a part has the right type but cannot be used (an image that does not
decode, intrinsics that are not finite, an unknown object, ...). Nothing here touches the model
except `resolve_objects`, which maps names and ids onto the served catalogue.
"""

from __future__ import annotations

import json
import math
import re
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from fcgf6d.bundle import ModelBundle
from fcgf6d.estimator import Detection, Frame
from fcgf6d.geometry import intrinsics_matrix
from service.cost import Admission
from service.errors import ApiError
from service.imaging import decode_depth, decode_rgb, read_header
from service.multipart import FormPart

__all__ = ["EstimateInput", "ObjectRef", "decode_estimate", "request_cost", "resolve_detections", "resolve_objects"]

ObjectRef = int | str
REQUIRED_PARTS = ("rgb", "depth", "intrinsics")
# Bounds that keep validation linear and cheap whatever the client sends (issue 21).
MAX_OBJECT_REFS = 1024  # entries of the objects list before de-duplication
MAX_ID = 2**31 - 1  # object ids are small integers; bigger ones are refused, not hashed as bignums
MAX_NAME_CHARS = 128
MIN_FOCAL_PX, MAX_FOCAL_PX, MAX_CENTRE_PX = 1.0, 1e6, 1e6  # below 1 px the field of view is ~180 degrees
TEXT_PART_BYTES = {"intrinsics": 4096, "objects": 64 * 1024, "detections": 64 * 1024}
SCALAR_PART_BYTES = 256  # depth_scale, max_instances, min_confidence, refine
_ID_TEXT = re.compile(r"-?[0-9]{1,10}")  # ASCII digits: "²".isdigit() is True but int("²") fails
# int() and float() also take other scripts' digits ("٥" is 5) and underscores ("1_0" is 10):
# scalar parts are plain ASCII decimals (inf and nan parse, to be refused by the range checks).
_INT_TEXT = re.compile(r"[+-]?[0-9]{1,18}")
_FLOAT_TEXT = re.compile(r"[+-]?(([0-9]+(\.[0-9]*)?|\.[0-9]+)([eE][+-]?[0-9]{1,3})?|inf|infinity|nan)", re.IGNORECASE)


@dataclass(frozen=True)
class EstimateInput:
    """A decoded, validated estimate request (object references not yet resolved).

    frame: the RGB-D frame (rgb (H, W, 3) uint8, depth (H, W) uint16, K (3, 3) float64).
    objects: ids or names asked for, de-duplicated in request order; None = every object.
    detections: (object id or name, (x, y, w, h) pixels) priors.
    decode_ms: time spent decoding the parts.
    """

    frame: Frame
    objects: list[ObjectRef] | None
    detections: list[tuple[ObjectRef, tuple[float, float, float, float]]]
    max_instances: int
    min_confidence: float
    refine: bool
    decode_ms: float
    predicted_mb: float = 0.0  # the cost model's peak memory (MiB) and time (s) of this request (0: not predicted)
    predicted_s: float = 0.0

    @property
    def width(self) -> int:
        return int(self.frame.depth.shape[1])

    @property
    def height(self) -> int:
        return int(self.frame.depth.shape[0])


def _text(part: FormPart) -> str:
    limit = TEXT_PART_BYTES.get(part.name, SCALAR_PART_BYTES)
    if len(part.data) > limit:
        raise ApiError(413, "part_too_large", f"part {part.name!r} is {len(part.data)} bytes; at most {limit} are accepted")
    try:
        return part.data.decode("utf-8").strip()
    except UnicodeDecodeError:
        raise ApiError(422, "invalid_part_type", f"part {part.name!r} must be UTF-8 text") from None


def _json(part: FormPart, code: str, expected: str) -> Any:
    text = _text(part)
    try:
        return json.loads(text)
    except ValueError as exc:  # also int strings past Python's 4300-digit limit
        raise ApiError(400, code, f"{part.name} must be JSON ({expected}); {exc}") from None
    except RecursionError:  # e.g. "[" * 100000: json recurses once per nesting level
        raise ApiError(400, code, f"{part.name} is nested too deeply; expected {expected}") from None


def _finite_number(value: Any) -> bool:
    if not isinstance(value, (int, float)) or isinstance(value, bool):
        return False
    try:
        return math.isfinite(value)
    except OverflowError:  # an int too large for a float (JSON allows 4300 digits)
        return False


def parse_intrinsics(part: FormPart) -> np.ndarray:
    """`{"fx", "fy", "cx", "cy"}` or `{"K": 3x3}` -> (3, 3) float64, finite, positive focal lengths."""
    expected = 'an object {"fx": .., "fy": .., "cx": .., "cy": ..} or {"K": [[fx,0,cx],[0,fy,cy],[0,0,1]]}'
    value = _json(part, "invalid_intrinsics", expected)
    if not isinstance(value, dict):
        raise ApiError(400, "invalid_intrinsics", f"intrinsics must be {expected}")
    if "K" in value:
        K = value["K"]
        rows_ok = isinstance(K, list) and len(K) == 3 and all(isinstance(r, list) and len(r) == 3 for r in K)
        if not rows_ok or not all(_finite_number(v) for r in K for v in r):
            raise ApiError(400, "invalid_intrinsics", "intrinsics K must be a 3x3 list of finite numbers")
        matrix = np.asarray(K, dtype=np.float64)
        if matrix[0, 1] != 0 or matrix[1, 0] != 0 or not np.array_equal(matrix[2], [0.0, 0.0, 1.0]):
            raise ApiError(400, "invalid_intrinsics", "intrinsics K must be [[fx,0,cx],[0,fy,cy],[0,0,1]] (no skew)")
    else:
        missing = [k for k in ("fx", "fy", "cx", "cy") if k not in value]
        if missing:
            raise ApiError(400, "invalid_intrinsics", f"intrinsics lacks {missing}; expected {expected}")
        bad = [k for k in ("fx", "fy", "cx", "cy") if not _finite_number(value[k])]
        if bad:
            raise ApiError(400, "invalid_intrinsics", f"intrinsics {bad} must be finite numbers")
        matrix = intrinsics_matrix(value["fx"], value["fy"], value["cx"], value["cy"])
    fx, fy, cx, cy = matrix[0, 0], matrix[1, 1], matrix[0, 2], matrix[1, 2]
    if not (MIN_FOCAL_PX <= fx <= MAX_FOCAL_PX and MIN_FOCAL_PX <= fy <= MAX_FOCAL_PX):
        raise ApiError(
            400,
            "invalid_intrinsics",
            f"focal lengths must be in [{MIN_FOCAL_PX:g}, {MAX_FOCAL_PX:g}] pixels, got fx={fx}, fy={fy}",
        )
    if abs(cx) > MAX_CENTRE_PX or abs(cy) > MAX_CENTRE_PX:
        raise ApiError(400, "invalid_intrinsics", f"the principal point must be within {MAX_CENTRE_PX:g} pixels, got cx={cx}, cy={cy}")
    return matrix


def _number(part: FormPart) -> float:
    text = _text(part)
    if not _FLOAT_TEXT.fullmatch(text):
        raise ApiError(422, "invalid_part_type", f"{part.name} must be a decimal number in ASCII (e.g. 0.5), got {text[:40]!r}")
    return float(text)


def parse_depth_scale(part: FormPart) -> float:
    """Millimetres per depth unit: a finite, positive number."""
    scale = _number(part)
    if not math.isfinite(scale) or scale <= 0:
        raise ApiError(400, "invalid_depth_scale", f"depth_scale must be finite and positive (mm per depth unit), got {scale}")
    return scale


def parse_max_instances(part: FormPart, cap: int) -> int:
    text = _text(part)
    if not _INT_TEXT.fullmatch(text):
        raise ApiError(422, "invalid_part_type", f"max_instances must be an integer in ASCII digits (e.g. 2), got {text[:40]!r}")
    value = int(text)
    if not 1 <= value <= cap:
        raise ApiError(422, "invalid_part_type", f"max_instances must be between 1 and {cap} (server limit), got {value}")
    return value


def parse_min_confidence(part: FormPart) -> float:
    value = _number(part)
    if not 0.0 <= value <= 1.0:  # also false for NaN
        raise ApiError(422, "invalid_part_type", f"min_confidence must be a number in [0, 1], got {value}")
    return value


def parse_refine(part: FormPart) -> bool:
    text = _text(part).lower()
    if text in ("true", "1", "yes", "on"):
        return True
    if text in ("false", "0", "no", "off"):
        return False
    raise ApiError(422, "invalid_part_type", f"refine must be a boolean (true or false), got {text[:40]!r}")


def _object_ref(value: Any) -> ObjectRef | None:
    """An id (int, or ASCII digits as text) or a name; None for anything else, ids beyond
    `MAX_ID` and names longer than `MAX_NAME_CHARS`."""
    if isinstance(value, bool):
        return None
    if isinstance(value, int):
        return value if abs(value) <= MAX_ID else None
    if isinstance(value, str) and value.strip():
        text = value.strip()
        if _ID_TEXT.fullmatch(text):
            number = int(text)
            return number if abs(number) <= MAX_ID else None
        return text if len(text) <= MAX_NAME_CHARS else None
    return None


def _shown(item: Any) -> str:
    """A short repr for messages (a 1 MiB string is not echoed back)."""
    text = repr(item)
    return text if len(text) <= 64 else f"{text[:61]}..."


def parse_objects(part: FormPart, catalogue_size: int | None = None) -> list[ObjectRef]:
    """A JSON list of object ids or names (a single id or name is accepted too), de-duplicated
    in request order (a dict: linear time), at most `catalogue_size` distinct ones."""
    value = _json(part, "invalid_objects", 'a list of object ids or names, e.g. [1, 5, "can"]')
    items = value if isinstance(value, list) else [value]
    if not items:
        raise ApiError(400, "invalid_objects", "objects is an empty list; leave the part out to look for every object")
    if len(items) > MAX_OBJECT_REFS:
        raise ApiError(400, "invalid_objects", f"objects has {len(items)} entries; at most {MAX_OBJECT_REFS} are accepted")
    refs: dict[ObjectRef, None] = {}
    for item in items:
        ref = _object_ref(item)
        if ref is None:
            raise ApiError(
                400,
                "invalid_objects",
                f"objects must hold object ids (integers up to {MAX_ID}) or names (up to {MAX_NAME_CHARS} characters), got {_shown(item)}",
            )
        refs[ref] = None
    if catalogue_size is not None and len(refs) > catalogue_size:
        raise ApiError(400, "invalid_objects", f"objects names {len(refs)} distinct objects but the model knows only {catalogue_size}")
    return list(refs)


def parse_detections(part: FormPart, max_detections: int) -> list[tuple[ObjectRef, tuple[float, float, float, float]]]:
    """`[{"object_id": 5, "bbox": [x, y, w, h]}, ..]` with finite numbers and w, h > 0 (pixels),
    at most `max_detections` of them."""
    expected = 'a list like [{"object_id": 5, "bbox": [x, y, w, h]}]'
    value = _json(part, "invalid_detections", expected)
    if not isinstance(value, list):
        raise ApiError(400, "invalid_detections", f"detections must be {expected}")
    if len(value) > max_detections:
        raise ApiError(400, "invalid_detections", f"at most {max_detections} detections per request (server limit), got {len(value)}")
    detections = []
    for i, item in enumerate(value):
        if not isinstance(item, dict) or "object_id" not in item or "bbox" not in item:
            raise ApiError(400, "invalid_detections", f"detections[{i}] must be an object with object_id and bbox")
        ref = _object_ref(item["object_id"])
        if ref is None:
            raise ApiError(400, "invalid_detections", f"detections[{i}].object_id must be an object id or name")
        bbox = item["bbox"]
        if not isinstance(bbox, list) or len(bbox) != 4 or not all(_finite_number(v) for v in bbox):
            raise ApiError(400, "invalid_detections", f"detections[{i}].bbox must be 4 finite numbers [x, y, w, h]")
        if bbox[2] <= 0 or bbox[3] <= 0:
            raise ApiError(400, "invalid_detections", f"detections[{i}].bbox width and height must be positive, got {bbox}")
        detections.append((ref, (float(bbox[0]), float(bbox[1]), float(bbox[2]), float(bbox[3]))))
    return detections


def request_cost(pixels: int, searches: int, max_instances: int) -> int:
    """The work budget unit of one request: pixels x object searches x instances per search.

    Preprocessing grows with the pixels, the pose search with the searches (one per detection
    box plus one per object without a box) and each search with the instances asked for.
    """
    return pixels * max(1, searches) * max_instances


def decode_estimate(
    parts: Mapping[str, FormPart],
    *,
    max_image_pixels: int,
    max_instances_cap: int,
    max_detections: int,
    max_request_cost: int | None = None,
    catalogue_size: int | None = None,
    admission: Admission | None = None,
) -> EstimateInput:
    """Validate and decode every part of an estimate request (CPU work: call it off the event loop).

    Every check before the image decode is linear in the part sizes, and the cost budget
    (`request_cost` <= `max_request_cost`) and the served model's cost model (`admission`:
    predicted time and memory, `service.cost`) are checked from the image headers, so an
    expensive request is refused before any heavy work. `catalogue_size` (objects of the served
    model) bounds the distinct objects and stands for "every object" in the budget.

    Raises:
        ApiError: 422 for a missing part or a wrong type, 400 for a part that cannot be used,
            413 part_too_large / 422 over_budget for requests beyond the server's limits.
    """
    start = time.perf_counter()
    missing = [name for name in REQUIRED_PARTS if name not in parts]
    if missing:
        raise ApiError(
            422,
            "missing_part",
            f"missing part(s) {missing}; send rgb, depth and intrinsics as multipart/form-data parts",
        )
    # Cheap text parts first, so a typo is reported before any image is decoded.
    K = parse_intrinsics(parts["intrinsics"])
    depth_scale = parse_depth_scale(parts["depth_scale"]) if "depth_scale" in parts else 1.0
    objects = parse_objects(parts["objects"], catalogue_size) if "objects" in parts else None
    detections = parse_detections(parts["detections"], max_detections) if "detections" in parts else []
    max_instances = parse_max_instances(parts["max_instances"], max_instances_cap) if "max_instances" in parts else 1
    min_confidence = parse_min_confidence(parts["min_confidence"]) if "min_confidence" in parts else 0.0
    refine = parse_refine(parts["refine"]) if "refine" in parts else False
    predicted_mb = predicted_s = 0.0
    if max_request_cost is not None or admission is not None:
        header = read_header(parts["rgb"].data)  # None: decode_rgb below says what is wrong
        if header is not None and header.width * header.height <= max_image_pixels:  # else: invalid_rgb below
            n_objects = len(objects) if objects is not None else (catalogue_size or 1)
            cost = request_cost(header.width * header.height, len(detections) + n_objects, max_instances)
            if max_request_cost is not None and cost > max_request_cost:
                raise ApiError(
                    422,
                    "over_budget",
                    f"this request would cost {cost:,} units ({header.width}x{header.height} pixels x "
                    f"{len(detections) + n_objects} searches ({len(detections)} detections + {n_objects} objects) x "
                    f"{max_instances} instances), more than the server's budget of {max_request_cost:,}; "
                    "send fewer detections or objects, a lower max_instances or a smaller image",
                )
            if admission is not None:
                shape = admission.shape(header.width * header.height, [ref for ref, _ in detections], objects, max_instances)
                predicted_mb, predicted_s = admission.check(shape, f"{header.width}x{header.height}")
    rgb = decode_rgb(parts["rgb"].data, max_image_pixels)
    depth = decode_depth(parts["depth"].data, max_image_pixels)
    if rgb.shape[:2] != depth.shape:
        raise ApiError(
            400,
            "size_mismatch",
            f"rgb is {rgb.shape[1]}x{rgb.shape[0]} but depth is {depth.shape[1]}x{depth.shape[0]} (width x height); "
            "send a depth image aligned with the rgb image",
        )
    return EstimateInput(
        frame=Frame(rgb=rgb, depth=depth, K=K, depth_scale=depth_scale),
        objects=objects,
        detections=detections,
        max_instances=max_instances,
        min_confidence=min_confidence,
        refine=refine,
        decode_ms=(time.perf_counter() - start) * 1e3,
        predicted_mb=predicted_mb,
        predicted_s=predicted_s,
    )


def _lookup(bundle: ModelBundle, ref: ObjectRef, where: str) -> int:
    try:
        return bundle.object_by_ref(ref).id
    except KeyError:
        known = ", ".join(f"{e.id} ({e.name})" for e in sorted(bundle.objects.values(), key=lambda e: e.id))
        raise ApiError(400, "unknown_object", f"{where} names unknown object {ref!r}; model {bundle.name} knows {known}") from None


def resolve_objects(bundle: ModelBundle, refs: list[ObjectRef] | None) -> list[int]:
    """Object ids asked for (every object of the model when `refs` is None), sorted.

    Raises:
        ApiError: 400 unknown_object listing the catalogue.
    """
    if refs is None:
        return sorted(bundle.objects)
    return sorted({_lookup(bundle, ref, "objects") for ref in refs})


def resolve_detections(bundle: ModelBundle, detections: list[tuple[ObjectRef, tuple[float, float, float, float]]]) -> list[Detection]:
    """Detection priors with object ids resolved against the catalogue (400 unknown_object)."""
    return [Detection(object_id=_lookup(bundle, ref, "detections"), bbox=bbox) for ref, bbox in detections]
