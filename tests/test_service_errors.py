"""Every error of API.md, over real HTTP: status, JSON shape, code; and that bad requests change nothing."""

from __future__ import annotations

import json
import threading
from collections.abc import Callable

import cv2
import httpx
import numpy as np
import pytest

pytestmark = pytest.mark.server

MIB = 1 << 20


def _png(array: np.ndarray) -> bytes:
    return cv2.imencode(".png", array)[1].tobytes()


def _jpeg(array: np.ndarray) -> bytes:
    return cv2.imencode(".jpg", array)[1].tobytes()


def _with(**replace: object) -> Callable:
    """parts(frame) with some parts replaced (bytes: as a file part; str: as text; None: removed)."""

    def build(frame):
        parts = frame.parts()
        for name, value in replace.items():
            if value is None:
                parts.pop(name, None)
            elif callable(value):
                parts[name] = ("x.png", value(frame), "application/octet-stream")
            elif isinstance(value, bytes):
                parts[name] = ("x.bin", value, "application/octet-stream")
            else:
                parts[name] = (None, str(value).encode(), "text/plain")
        return parts

    return build


def _assert_error(response: httpx.Response, status: int, code: str) -> dict:
    assert response.status_code == status, response.text
    assert response.headers["content-type"].startswith("application/json")
    body = response.json()
    assert set(body) == {"error"} and set(body["error"]) == {"code", "message"}
    assert body["error"]["code"] == code, body
    assert len(body["error"]["message"]) > 10
    return body


BAD_REQUESTS = {
    # 400: a part cannot be used.
    "rgb_not_an_image": (400, "invalid_rgb", _with(rgb=b"this is not an image at all")),
    "rgb_truncated_png": (400, "invalid_rgb", _with(rgb=lambda f: f.rgb_png[:200])),
    "rgb_16_bit": (400, "invalid_rgb", _with(rgb=lambda f: _png(f.rgb.astype(np.uint16) * 256))),
    "rgb_grayscale": (400, "invalid_rgb", _with(rgb=lambda f: _png(f.rgb[:, :, 0]))),
    "depth_8_bit": (400, "invalid_depth", _with(depth=lambda f: _png((f.depth // 16).astype(np.uint8)))),
    "depth_rgb_16_bit": (400, "invalid_depth", _with(depth=lambda f: _png(np.dstack([f.depth] * 3)))),
    "depth_jpeg": (400, "invalid_depth", _with(depth=lambda f: _jpeg((f.depth // 16).astype(np.uint8)))),
    "size_mismatch": (400, "size_mismatch", _with(depth=lambda f: _png(f.depth[:-8]))),
    "intrinsics_not_json": (400, "invalid_intrinsics", _with(intrinsics="fx=500")),
    "intrinsics_missing_key": (400, "invalid_intrinsics", _with(intrinsics='{"fx": 500, "fy": 500, "cx": 160}')),
    "intrinsics_nan": (400, "invalid_intrinsics", _with(intrinsics='{"fx": NaN, "fy": 500, "cx": 160, "cy": 120}')),
    "intrinsics_infinite": (400, "invalid_intrinsics", _with(intrinsics='{"fx": 1e999, "fy": 500, "cx": 160, "cy": 120}')),
    "intrinsics_negative_focal": (400, "invalid_intrinsics", _with(intrinsics='{"fx": -500, "fy": 500, "cx": 160, "cy": 120}')),
    "intrinsics_K_shape": (400, "invalid_intrinsics", _with(intrinsics='{"K": [[500, 0, 160], [0, 500, 120]]}')),
    "intrinsics_K_string": (400, "invalid_intrinsics", _with(intrinsics='{"K": [[500, 0, "a"], [0, 500, 120], [0, 0, 1]]}')),
    "depth_scale_zero": (400, "invalid_depth_scale", _with(depth_scale="0")),
    "depth_scale_negative": (400, "invalid_depth_scale", _with(depth_scale="-1.5")),
    "depth_scale_nan": (400, "invalid_depth_scale", _with(depth_scale="nan")),
    "depth_scale_inf": (400, "invalid_depth_scale", _with(depth_scale="inf")),
    "unknown_object_id": (400, "unknown_object", _with(objects="[1, 99]")),
    "unknown_object_name": (400, "unknown_object", _with(objects='["banana"]')),
    "objects_not_json": (400, "invalid_objects", _with(objects="[1, 5")),
    "objects_empty": (400, "invalid_objects", _with(objects="[]")),
    "objects_wrong_items": (400, "invalid_objects", _with(objects="[1.5, true]")),
    "detections_not_a_list": (400, "invalid_detections", _with(detections='{"object_id": 1}')),
    "detections_bbox_short": (400, "invalid_detections", _with(detections='[{"object_id": 1, "bbox": [0, 0, 10]}]')),
    "detections_bbox_empty": (400, "invalid_detections", _with(detections='[{"object_id": 1, "bbox": [0, 0, 0, 10]}]')),
    "detections_unknown_object": (400, "unknown_object", _with(detections='[{"object_id": 77, "bbox": [0, 0, 10, 10]}]')),
    # 422: a part is missing or of the wrong type.
    "missing_rgb": (422, "missing_part", _with(rgb=None)),
    "missing_depth": (422, "missing_part", _with(depth=None)),
    "missing_intrinsics": (422, "missing_part", _with(intrinsics=None)),
    "depth_scale_not_a_number": (422, "invalid_part_type", _with(depth_scale="one")),
    "max_instances_not_int": (422, "invalid_part_type", _with(max_instances="2.5")),
    "max_instances_zero": (422, "invalid_part_type", _with(max_instances="0")),
    "max_instances_over_cap": (422, "invalid_part_type", _with(max_instances="11")),
    "min_confidence_out_of_range": (422, "invalid_part_type", _with(min_confidence="1.5")),
    "min_confidence_not_a_number": (422, "invalid_part_type", _with(min_confidence="high")),
    "refine_not_bool": (422, "invalid_part_type", _with(refine="maybe")),
    "text_part_not_utf8": (422, "invalid_part_type", _with(objects=b"\xff\xfe[1]")),
}


@pytest.mark.parametrize("case", sorted(BAD_REQUESTS))
def test_bad_request(service_server, rendered_frames, case):
    status, code, build = BAD_REQUESTS[case]
    response = httpx.post(f"{service_server.url}/estimate", files=build(rendered_frames[0]), timeout=60)
    _assert_error(response, status, code)


def test_unsupported_media_type(service_server):
    url = f"{service_server.url}/estimate"
    _assert_error(httpx.post(url, json={"rgb": "..."}), 415, "unsupported_media_type")
    _assert_error(httpx.post(url, data={"rgb": "x"}), 415, "unsupported_media_type")
    _assert_error(httpx.post(url, content=b"raw"), 415, "unsupported_media_type")


def test_malformed_multipart(service_server):
    url = f"{service_server.url}/estimate"
    headers = {"content-type": "multipart/form-data; boundary=XYZ"}
    _assert_error(httpx.post(url, content=b"--XYZ\r\nno headers end", headers=headers), 400, "invalid_multipart")
    no_boundary = {"content-type": "multipart/form-data"}
    _assert_error(httpx.post(url, content=b"whatever", headers=no_boundary), 400, "invalid_multipart")
    twice = b'--XYZ\r\nContent-Disposition: form-data; name="rgb"\r\n\r\na\r\n' * 2 + b"--XYZ--\r\n"
    _assert_error(httpx.post(url, content=twice, headers=headers), 400, "invalid_multipart")


def test_body_too_large(service_server, rendered_frames):
    url = f"{service_server.url}/estimate"
    limit = service_server.app.state.settings.max_body_bytes
    headers = {"content-type": "multipart/form-data; boundary=XYZ"}
    # Declared by Content-Length: refused before the body is read.
    big = httpx.post(url, content=b"x" * (limit + 1), headers=headers, timeout=60)
    _assert_error(big, 413, "body_too_large")

    # Chunked, without Content-Length: counted while it streams in.
    def chunks():
        yield b'--XYZ\r\nContent-Disposition: form-data; name="rgb"; filename="a.png"\r\n\r\n'
        for _ in range(limit // MIB + 2):
            yield b"y" * MIB

    streamed = httpx.post(url, content=chunks(), headers=headers, timeout=60)
    _assert_error(streamed, 413, "body_too_large")
    # And the service answers the next request normally.
    ok = httpx.post(url, files=rendered_frames[0].parts(objects=[1]), timeout=60)
    assert ok.status_code == 200


def test_unknown_route_and_method_are_json(service_server):
    _assert_error(httpx.get(f"{service_server.url}/nope"), 404, "not_found")
    _assert_error(httpx.get(f"{service_server.url}/estimate"), 405, "method_not_allowed")


@pytest.mark.slow
def test_bad_requests_do_not_change_state(service_server, rendered_frames):
    frame = rendered_frames[1]
    url = f"{service_server.url}/estimate"
    good = frame.parts(objects=frame.object_ids, max_instances=2)
    first = httpx.post(url, files=good, timeout=60).json()
    for _, _, build in BAD_REQUESTS.values():
        httpx.post(url, files=build(frame), timeout=60)
    httpx.post(url, content=b"x" * 1000, headers={"content-type": "multipart/form-data; boundary=q"})
    second = httpx.post(url, files=good, timeout=60).json()
    assert second["model"] == first["model"] and second["not_found"] == first["not_found"]
    assert [(p["object_id"], p["instance"]) for p in second["poses"]] == [(p["object_id"], p["instance"]) for p in first["poses"]]
    for a, b in zip(first["poses"], second["poses"]):
        np.testing.assert_allclose(a["R"], b["R"], atol=1e-6)
        np.testing.assert_allclose(a["t"], b["t"], atol=1e-3)
        assert a["confidence"] == pytest.approx(b["confidence"], abs=1e-6) and a["inliers"] == b["inliers"]
    assert service_server.metrics()[("pose_inflight_requests", ())] == 0


def test_not_ready_then_ready(live_server, tmp_path, publish_tiny_model, rendered_frames):
    """No model in the store: 503 with Retry-After; publishing one (no alias yet) makes it ready."""
    root = tmp_path / "store"
    with live_server(wait_ready=False, model_store=root, warmup=False) as server:
        server.wait_for(lambda: "not found" in httpx.get(f"{server.url}/readyz").text, 10, "the store to be checked")
        ready = httpx.get(f"{server.url}/readyz")
        body = _assert_error(ready, 503, "not_ready")
        assert ready.headers["retry-after"].isdigit()
        assert "model 'lmo' not found" in body["error"]["message"]
        estimate = httpx.post(f"{server.url}/estimate", files=rendered_frames[0].parts())
        _assert_error(estimate, 503, "not_ready")
        assert estimate.headers["retry-after"].isdigit()
        _assert_error(httpx.get(f"{server.url}/v1/model"), 503, "not_ready")
        assert httpx.get(f"{server.url}/healthz").status_code == 200

        publish_tiny_model(root, seed=0, promote=None)  # no production alias: falls back to latest
        server.wait_for(server.is_ready, 30, "ready after publishing")
        model = httpx.get(f"{server.url}/v1/model").json()
        assert (model["version"], model["ref"]) == ("1", "lmo@production")
        assert httpx.post(f"{server.url}/estimate", files=rendered_frames[0].parts(objects=[1])).status_code == 200


def test_overloaded_queue_answers_503(live_server, model_store_root, rendered_frames):
    frame = rendered_frames[0]
    with live_server(model_store=model_store_root, queue_size=1, warmup=False, reload_poll_s=0) as server:
        statuses: list[int] = []
        retry_after: list[str] = []
        start = threading.Barrier(6)

        def send() -> None:
            start.wait()
            response = httpx.post(f"{server.url}/estimate", files=frame.parts(), timeout=60)
            statuses.append(response.status_code)
            if response.status_code == 503:
                assert response.json()["error"]["code"] == "overloaded"
                retry_after.append(response.headers["retry-after"])
                # Refused before its body was read: the connection closes instead of draining it.
                assert response.headers["connection"] == "close", response.headers

        threads = [threading.Thread(target=send) for _ in range(6)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert set(statuses) <= {200, 503} and 200 in statuses and 503 in statuses, statuses
        assert all(int(value) >= 2 for value in retry_after), retry_after  # at least retry_after_s, more with a queue
        metrics = server.metrics()
        assert metrics[("pose_rejected_requests_total", (("reason", "overloaded"),))] == statuses.count(503)
        # Nothing piled up: the next request is served at once.
        assert httpx.post(f"{server.url}/estimate", files=frame.parts(objects=[1]), timeout=60).status_code == 200


def test_request_timeout_answers_503(live_server, model_store_root, rendered_frames):
    # Without the cost model: it would refuse the request up front (422 over_budget), as it should.
    with live_server(model_store=model_store_root, request_timeout_s=0.001, warmup=False, reload_poll_s=0, admission_model=False) as server:
        response = httpx.post(f"{server.url}/estimate", files=rendered_frames[0].parts(), timeout=60)
        _assert_error(response, 503, "request_timeout")
        assert int(response.headers["retry-after"]) >= 2  # retry_after_s at least
        assert json.loads(httpx.get(f"{server.url}/readyz").text)["ready"] is True
