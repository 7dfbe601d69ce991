"""Unit tests of the service's small modules: image headers, multipart, decoding, overlay, client encoding."""

from __future__ import annotations

import asyncio
import json

import cv2
import numpy as np
import pytest

from service.client import encode_request, load_intrinsics, retry_delay
from service.decode import decode_estimate, parse_detections, parse_intrinsics, parse_objects
from service.errors import ApiError
from service.imaging import decode_depth, decode_rgb, read_header
from service.metrics import ServiceMetrics
from service.multipart import FormPart, is_multipart, read_multipart
from service.overlay import draw_overlay, object_colour, project_points
from service.warmup import synthetic_frame

pytestmark = pytest.mark.unit


def _part(name: str, text: str | bytes) -> FormPart:
    return FormPart(name, text.encode() if isinstance(text, str) else text)


def test_read_header_png_and_jpeg():
    rgb = np.zeros((30, 50, 3), np.uint8)
    png = read_header(cv2.imencode(".png", rgb)[1].tobytes())
    assert (png.format, png.width, png.height, png.bit_depth, png.color) == ("png", 50, 30, 8, "RGB")
    depth = read_header(cv2.imencode(".png", np.zeros((7, 9), np.uint16))[1].tobytes())
    assert (depth.width, depth.height, depth.bit_depth, depth.color) == (9, 7, 16, "grayscale")
    jpeg = read_header(cv2.imencode(".jpg", rgb, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])[1].tobytes())
    assert (jpeg.format, jpeg.width, jpeg.height) == ("jpeg", 50, 30)
    assert read_header(b"GIF89a....") is None and read_header(b"\x89PNG\r\n\x1a\n") is None


def test_decode_images_and_pixel_limit():
    rgb = np.random.default_rng(0).integers(0, 255, (20, 30, 3), dtype=np.uint8)
    png = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))[1].tobytes()
    np.testing.assert_array_equal(decode_rgb(png, 10_000), rgb)  # RGB order, lossless
    rgba = cv2.imencode(".png", np.dstack([cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), np.full((20, 30), 255, np.uint8)]))[1].tobytes()
    np.testing.assert_array_equal(decode_rgb(rgba, 10_000), rgb)
    with pytest.raises(ApiError, match="more than the server's limit"):
        decode_rgb(png, 599)
    depth = np.arange(600, dtype=np.uint16).reshape(20, 30) * 50
    np.testing.assert_array_equal(decode_depth(cv2.imencode(".png", depth)[1].tobytes(), 10_000), depth)
    with pytest.raises(ApiError, match="16-bit single-channel"):
        decode_depth(png, 10_000)


def _body(boundary: str, parts: list[tuple[str, bytes, str | None]]) -> bytes:
    out = b""
    for name, data, filename in parts:
        disposition = f'form-data; name="{name}"' + (f'; filename="{filename}"' if filename else "")
        out += f"--{boundary}\r\nContent-Disposition: {disposition}\r\n\r\n".encode() + data + b"\r\n"
    return out + f"--{boundary}--\r\n".encode()


def test_read_multipart_streams_into_memory():
    body = _body("b0undary", [("rgb", b"\x00\x01" * 5000, "a.png"), ("objects", b"[1, 5]", None)])

    async def chunks():
        for i in range(0, len(body), 777):  # boundaries split across chunks
            yield body[i : i + 777]

    parts = asyncio.run(read_multipart(chunks(), "multipart/form-data; boundary=b0undary"))
    assert parts["rgb"].data == b"\x00\x01" * 5000 and parts["rgb"].filename == "a.png"
    assert parts["objects"].data == b"[1, 5]" and parts["objects"].filename is None
    assert is_multipart("multipart/form-data; boundary=x") and not is_multipart("application/json")

    async def truncated():
        yield body[:-20]

    with pytest.raises(ApiError, match="closing boundary"):
        asyncio.run(read_multipart(truncated(), "multipart/form-data; boundary=b0undary"))


def test_parse_text_parts():
    K = parse_intrinsics(_part("intrinsics", '{"fx": 500, "fy": 510, "cx": 320, "cy": 240}'))
    np.testing.assert_array_equal(K, [[500, 0, 320], [0, 510, 240], [0, 0, 1]])
    np.testing.assert_array_equal(parse_intrinsics(_part("intrinsics", json.dumps({"K": K.tolist()}))), K)
    with pytest.raises(ApiError, match="no skew"):
        parse_intrinsics(_part("intrinsics", '{"K": [[500, 1, 320], [0, 510, 240], [0, 0, 1]]}'))
    assert parse_objects(_part("objects", '[5, "can", "5", 1]')) == [5, "can", 1]
    assert parse_objects(_part("objects", '"ape"')) == ["ape"]
    assert parse_detections(_part("detections", '[{"object_id": "can", "bbox": [1, 2, 3, 4]}]'), max_detections=4) == [
        ("can", (1.0, 2.0, 3.0, 4.0))
    ]


def test_decode_estimate_reports_cheap_errors_first():
    parts = {"rgb": _part("rgb", b"not decoded yet"), "depth": _part("depth", b"x"), "intrinsics": _part("intrinsics", "{}")}
    with pytest.raises(ApiError) as info:
        decode_estimate(parts, max_image_pixels=100, max_instances_cap=3, max_detections=4)
    assert (info.value.status, info.value.code) == (400, "invalid_intrinsics")


def test_synthetic_frame_is_valid():
    frame = synthetic_frame(160, 120, seed=1)
    assert frame.rgb.shape == (120, 160, 3) and frame.depth.shape == (120, 160) and frame.depth.dtype == np.uint16
    assert 600 < np.median(frame.depth) < 1200 and frame.depth.min() > 0


def test_overlay_draws_the_projected_outline():
    K = np.array([[200.0, 0, 80], [0, 200, 60], [0, 0, 1]])
    rng = np.random.default_rng(0)
    cube = rng.uniform(-20, 20, (800, 3))
    uv = project_points(cube, np.eye(3), np.array([0.0, 0, 400]), K)
    assert uv.shape == (800, 2) and np.all(np.abs(uv - [80, 60]) <= 200 * 20 / 380 + 1e-6)

    class P:
        object_id, object_name, instance, confidence = 5, "can", 0, 0.5

        def rotation(self):
            return np.eye(3)

        def translation(self):
            return np.array([0.0, 0.0, 400.0])

    canvas = draw_overlay(np.zeros((120, 160, 3), np.uint8), K, [P()], {5: cube})
    colour = np.array(object_colour(5))
    drawn = np.all(canvas == colour, axis=2)
    rows, cols = np.nonzero(drawn)
    assert drawn.sum() > 20  # the contour (and label) in the object's colour
    assert abs(np.median(cols) - 80) < 20 and rows.max() <= 60 + 200 * 20 / 380 + 5
    assert canvas[60, 80].tolist() == [0, 0, 0]  # an outline, not a filled mask


def test_client_encoding_round_trip(tmp_path):
    rgb = np.random.default_rng(0).integers(0, 255, (8, 10, 3), dtype=np.uint8)
    depth = np.full((8, 10), 900, np.uint16)
    (tmp_path / "camera.json").write_text(json.dumps({"fx": 1.0, "fy": 2.0, "cx": 3.0, "cy": 4.0, "depth_scale": 0.1, "width": 10}))
    parts = encode_request(rgb, depth, tmp_path / "camera.json", objects=[1, "can"], refine=True)
    assert set(parts) == {"rgb", "depth", "intrinsics", "depth_scale", "objects", "refine"}
    np.testing.assert_array_equal(decode_rgb(parts["rgb"][1], 100), rgb)
    np.testing.assert_array_equal(decode_depth(parts["depth"][1], 100), depth)
    assert parts["depth_scale"][1] == b"0.1" and parts["refine"][1] == b"true"
    K, scale = load_intrinsics({"cam_K": [1, 0, 3, 0, 2, 4, 0, 0, 1]})
    np.testing.assert_array_equal(K, [[1, 0, 3], [0, 2, 4], [0, 0, 1]])
    assert scale is None


def test_model_info_keeps_one_label_set():
    metrics = ServiceMetrics()
    metrics.set_model("lmo", "1", None)
    metrics.set_model("lmo", "2", ("lmo", "1"))
    text = metrics.render().decode()
    assert 'pose_model_info{name="lmo",version="2"} 1.0' in text and 'version="1"' not in text


def test_the_stage_names_are_the_ones_metrics_and_the_schema_know() -> None:
    """fcgf6d.frames.ESTIMATE_STAGES is the one list: every stage is a `timings_ms` field of the
    response schema and a label the stage histogram is created with."""
    from fcgf6d.frames import ESTIMATE_STAGES, SOLVE_STAGES
    from service.metrics import STAGES
    from service.schemas import Timings

    assert set(SOLVE_STAGES) <= set(ESTIMATE_STAGES)
    assert set(ESTIMATE_STAGES) <= set(Timings.model_fields), set(ESTIMATE_STAGES) - set(Timings.model_fields)
    assert STAGES == ("decode", *ESTIMATE_STAGES)
    exposed = ServiceMetrics().render().decode()
    for stage in STAGES:
        assert f'pose_stage_duration_seconds_count{{stage="{stage}"}}' in exposed, stage


def test_client_retries_only_503s_after_a_jittered_retry_after() -> None:
    assert retry_delay(400, 2.0, 0, 5.0) is None and retry_delay(500, None, 0, 5.0) is None
    delays = [retry_delay(503, 2.0, 0, 60.0) for _ in range(200)]
    assert all(d is not None and 2.0 <= d <= 3.0 for d in delays)
    assert len({round(d, 3) for d in delays if d is not None}) > 100  # spread, not one beat
    assert retry_delay(503, 30.0, 0, 5.0) == 5.0  # capped
    # Without a Retry-After: 0.5 s doubling per attempt, stretched as well.
    assert 2.0 <= (retry_delay(503, None, 2, 60.0) or 0) <= 3.0
