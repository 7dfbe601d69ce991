"""End-to-end tests of the pose service's endpoints: a real server, real HTTP, a real (tiny) model."""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest
from scipy.spatial import cKDTree

pytestmark = pytest.mark.server

REPO = Path(__file__).resolve().parents[1]

STAGES = ("decode", "preprocess", "network", "registration", "total")


def _check_estimate(body: dict, frame, asked: list[int], max_instances: int = 1) -> None:
    assert set(body) >= {"model", "image", "poses", "not_found", "timings_ms"}
    assert body["model"] == {"name": "lmo", "version": "1"}
    assert body["image"] == {"width": frame.rgb.shape[1], "height": frame.rgb.shape[0]}
    poses = body["poses"]
    assert [(p["object_id"], p["instance"]) for p in poses] == sorted((p["object_id"], p["instance"]) for p in poses)
    found = {p["object_id"] for p in poses}
    assert found.isdisjoint(body["not_found"])
    assert found | set(body["not_found"]) == set(asked)
    assert body["not_found"] == sorted(body["not_found"])
    for pose in poses:
        assert set(pose) == {"object_id", "object_name", "instance", "R", "t", "confidence", "inliers"}
        R, t = np.asarray(pose["R"]), np.asarray(pose["t"])
        assert R.shape == (3, 3) and t.shape == (3,)
        assert np.all(np.isfinite(R)) and np.all(np.isfinite(t))
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-4)
        assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-4)
        assert 0.0 <= pose["confidence"] <= 1.0
        assert pose["inliers"] >= 0 and 0 <= pose["instance"] < max_instances
    timings = body["timings_ms"]
    for stage in STAGES:
        assert timings[stage] >= 0.0, stage
    assert timings["total"] >= timings["decode"]


def test_probes_and_catalogue(service_server, lmo_catalogue):
    url = service_server.url
    assert httpx.get(f"{url}/healthz").json() == {"status": "ok"}
    ready = httpx.get(f"{url}/readyz")
    assert ready.status_code == 200 and ready.json()["model"] == {"name": "lmo", "version": "1"}

    model = httpx.get(f"{url}/v1/model").json()
    assert (model["name"], model["version"], model["ref"], model["device"]) == ("lmo", "1", "lmo@production", "cpu")
    assert model["config"]["purpose"] == "service tests" and "memorised" in model["metrics"]["note"]
    assert model["created_at"] and model["preprocess"]["voxel_mm"] == 6.0

    objects = httpx.get(f"{url}/v1/objects").json()["objects"]
    assert [(o["id"], o["name"]) for o in objects] == [(o.id, o.name) for o in lmo_catalogue]
    for got, obj in zip(objects, lmo_catalogue):
        assert got["diameter_mm"] == pytest.approx(obj.diameter_mm) and got["symmetric"] == obj.symmetric
        assert got["num_points"] > 0


def test_object_points_extension(service_server, lmo_catalogue):
    url = service_server.url
    by_id = httpx.get(f"{url}/v1/objects/5/points", params={"max_points": 50}).json()
    by_name = httpx.get(f"{url}/v1/objects/can/points", params={"max_points": 50}).json()
    assert by_id == by_name and by_id["name"] == "can" and len(by_id["points_mm"]) == 50
    points = np.asarray(by_id["points_mm"])
    can = next(o for o in lmo_catalogue if o.id == 5)
    # Model-frame points: on the can's surface (up to depth noise), not in camera coordinates.
    distance, _ = cKDTree(can.vertices).query(points)
    assert np.median(distance) < 8.0 and distance.max() < 0.15 * can.diameter_mm, distance
    missing = httpx.get(f"{url}/v1/objects/99/points")
    assert missing.status_code == 404 and missing.json()["error"]["code"] == "unknown_object"
    bad = httpx.get(f"{url}/v1/objects/5/points", params={"max_points": 0})
    assert bad.status_code == 422 and bad.json()["error"]["code"] == "invalid_request"


def test_estimate_on_rendered_frames(service_server, rendered_frames, lmo_catalogue, pose_errors):
    for frame in rendered_frames:
        asked = frame.object_ids
        response = httpx.post(f"{service_server.url}/estimate", files=frame.parts(objects=asked), timeout=60)
        assert response.status_code == 200, response.text
        assert response.headers["content-type"] == "application/json"
        body = response.json()
        _check_estimate(body, frame, asked)
        assert "refine" not in body["timings_ms"]
        # The test model memorised these frames (conftest), so every object is found at its true
        # pose: this checks units, the R/t convention and the pixel order through the whole path.
        assert body["not_found"] == []
        errors = pose_errors(body["poses"], frame, lmo_catalogue)
        assert all(e["matched"] and e["success"] for e in errors), errors


def test_estimate_every_object_by_default_and_names(service_server, rendered_frames, lmo_catalogue):
    frame = rendered_frames[0]
    body = httpx.post(f"{service_server.url}/estimate", files=frame.parts(), timeout=60).json()
    _check_estimate(body, frame, [o.id for o in lmo_catalogue])
    # Names and ids name the same objects, and the same frame gives the same answer.
    names = {o.id: o.name for o in lmo_catalogue}
    ids = frame.object_ids[:2]
    by_id = httpx.post(f"{service_server.url}/estimate", files=frame.parts(objects=ids), timeout=60).json()
    by_name = httpx.post(f"{service_server.url}/estimate", files=frame.parts(objects=[names[i] for i in ids]), timeout=60).json()
    assert by_id["poses"] == by_name["poses"] and by_id["not_found"] == by_name["not_found"]


def test_estimate_options(service_server, rendered_frames):
    frame = rendered_frames[1]
    target = frame.instances[0]
    x, y, w, h = target["bbox_visib"]
    parts = frame.parts(
        objects=[target["obj_id"]],
        detections=[{"object_id": target["obj_id"], "bbox": [x, y, max(w, 1), max(h, 1)]}],
        max_instances=2,
        min_confidence=0.0,
        refine="true",
        depth_scale=1.0,
    )
    body = httpx.post(f"{service_server.url}/estimate", files=parts, timeout=60).json()
    _check_estimate(body, frame, [target["obj_id"]], max_instances=2)
    assert body["timings_ms"]["refine"] >= 0.0
    # min_confidence drops every pose below it: with 1.0 nothing passes but a perfect score.
    strict = httpx.post(
        f"{service_server.url}/estimate", files=frame.parts(objects=[target["obj_id"]], min_confidence=1.0), timeout=60
    ).json()
    assert all(p["confidence"] >= 1.0 for p in strict["poses"])


def test_empty_depth_finds_nothing(service_server, rendered_frames):
    frame = rendered_frames[0]
    parts = frame.parts(objects=[1, 5])
    parts["depth"] = ("depth.png", cv2.imencode(".png", np.zeros_like(frame.depth))[1].tobytes(), "image/png")
    body = httpx.post(f"{service_server.url}/estimate", files=parts, timeout=60).json()
    assert body["poses"] == [] and body["not_found"] == [1, 5]


def test_request_id_round_trip(service_server):
    url = service_server.url
    given = httpx.get(f"{url}/healthz", headers={"X-Request-ID": "client-42.a"})
    assert given.headers["x-request-id"] == "client-42.a"
    generated = httpx.get(f"{url}/healthz").headers["x-request-id"]
    assert len(generated) == 32 and int(generated, 16) >= 0
    # Ids that could break a log line are replaced; errors carry the id too.
    replaced = httpx.get(f"{url}/healthz", headers={"X-Request-ID": "bad id\twith spaces"}).headers["x-request-id"]
    assert replaced != "bad id\twith spaces" and len(replaced) == 32
    error = httpx.post(f"{url}/estimate", json={}, headers={"X-Request-ID": "err-1"})
    assert error.status_code == 415 and error.headers["x-request-id"] == "err-1"


def test_metrics_after_requests(service_server, rendered_frames):
    before = service_server.metrics()
    frame = rendered_frames[2]
    bodies = [
        httpx.post(f"{service_server.url}/estimate", files=frame.parts(objects=frame.object_ids), timeout=60).json() for _ in range(2)
    ]
    httpx.post(f"{service_server.url}/estimate", content=b"{}", headers={"content-type": "application/json"})
    after = service_server.metrics()

    def delta(name: str, **labels: str) -> float:
        key = (name, tuple(sorted(labels.items())))
        return after.get(key, 0.0) - before.get(key, 0.0)

    assert delta("pose_requests_total", endpoint="/estimate", status="200") == 2
    assert delta("pose_requests_total", endpoint="/estimate", status="415") == 1
    assert delta("pose_request_duration_seconds_count", endpoint="/estimate") == 3
    for stage in ("decode", "preprocess", "network", "registration"):
        assert delta("pose_stage_duration_seconds_count", stage=stage) == 2, stage
    assert ("pose_stage_duration_seconds_count", (("stage", "refine"),)) in after
    assert after[("pose_inflight_requests", ())] == 0
    returned: dict[str, int] = {}
    for body in bodies:
        for pose in body["poses"]:
            returned[pose["object_name"]] = returned.get(pose["object_name"], 0) + 1
    for name, count in returned.items():
        assert delta("pose_estimates_total", object=name) == count
    assert after[("pose_model_info", (("name", "lmo"), ("version", "1")))] == 1
    assert sum(1 for (name, _), _v in after.items() if name == "pose_model_info") == 1
    for result in ("success", "failure"):
        assert ("pose_model_reloads_total", (("result", result),)) in after
    assert after[("process_resident_memory_bytes", ())] > 0
    assert delta("pose_batch_size_count") == 2


def test_openapi_documents_the_contract(service_server):
    spec = httpx.get(f"{service_server.url}/openapi.json").json()
    assert {"EstimateResponse", "Pose", "ErrorResponse", "ObjectsResponse"} <= set(spec["components"]["schemas"])
    body = spec["paths"]["/estimate"]["post"]["requestBody"]["content"]["multipart/form-data"]["schema"]
    assert body["required"] == ["rgb", "depth", "intrinsics"]
    assert httpx.get(f"{service_server.url}/docs").status_code == 200


def test_python_clients(service_server, rendered_frames):
    from service.client import AsyncPoseClient, PoseClient, PoseServiceError

    frame = rendered_frames[0]
    with PoseClient(service_server.url) as client:
        assert client.ready()
        assert client.model().version == "1"
        assert [o.id for o in client.objects().objects][:2] == [1, 5]
        result = client.estimate(frame.rgb, frame.depth, frame.K, objects=frame.object_ids)
        raw = httpx.post(f"{service_server.url}/estimate", files=frame.parts(objects=frame.object_ids), timeout=60).json()
        # numpy arrays in, the same answer as the raw PNG upload.
        assert [p.model_dump() for p in result.poses] == raw["poses"]
        for pose in result.poses:
            assert pose.matrix().shape == (4, 4)
        with pytest.raises(PoseServiceError) as info:
            client.estimate(frame.rgb, frame.depth, frame.K, objects=[99])
        assert info.value.status == 400 and info.value.code == "unknown_object" and info.value.request_id

    async def run_async() -> list[int]:
        async with AsyncPoseClient(service_server.url) as client:
            results = await asyncio.gather(*(client.estimate(frame.rgb, frame.depth, frame.K, objects=frame.object_ids) for _ in range(3)))
            return [len(r.poses) for r in results]

    counts = asyncio.run(run_async())
    assert counts == [len(result.poses)] * 3


def test_client_cli_table_and_overlay(service_server, rendered_frames, tmp_path):
    frame = rendered_frames[0]
    (tmp_path / "rgb.png").write_bytes(frame.rgb_png)
    (tmp_path / "depth.png").write_bytes(frame.depth_png)
    (tmp_path / "camera.json").write_text(
        json.dumps({"fx": frame.K[0, 0], "fy": frame.K[1, 1], "cx": frame.K[0, 2], "cy": frame.K[1, 2], "depth_scale": 1.0})
    )
    overlay = tmp_path / "overlay.png"
    ids = ",".join(map(str, frame.object_ids))
    run = subprocess.run(
        [
            sys.executable,
            "-m",
            "service.client",
            "--url",
            service_server.url,
            "estimate",
            "--rgb",
            str(tmp_path / "rgb.png"),
            "--depth",
            str(tmp_path / "depth.png"),
            "--intrinsics",
            str(tmp_path / "camera.json"),
            "--objects",
            ids,
            "--overlay",
            str(overlay),
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.returncode == 0, run.stderr
    lines = run.stdout.splitlines()
    assert lines[0] == f"model lmo@1, image {frame.rgb.shape[1]}x{frame.rgb.shape[0]}"
    assert lines[1].split()[:4] == ["id", "name", "inst", "conf"]
    drawn = cv2.imread(str(overlay), cv2.IMREAD_COLOR)
    assert drawn.shape == frame.rgb.shape
    # The test model recognises its own frames: there are poses, and the overlay draws them.
    assert "no poses" not in run.stdout
    assert np.any(drawn != cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR))


def test_concurrent_requests_share_one_network_pass(live_server, model_store_root, rendered_frames):
    """Frames waiting together go through ONE scene-network pass and get the answers they get alone."""
    with live_server(model_store=model_store_root, max_batch=3, batch_wait_ms=2000, warmup=False, reload_poll_s=0) as server:
        url = f"{server.url}/estimate"
        alone = [httpx.post(url, files=f.parts(objects=f.object_ids), timeout=60).json() for f in rendered_frames]
        assert all(body["timings_ms"]["batch_size"] == 1 for body in alone)

        async def together() -> list[dict]:
            async with httpx.AsyncClient(timeout=60) as client:
                answers = await asyncio.gather(*(client.post(url, files=f.parts(objects=f.object_ids)) for f in rendered_frames))
                return [a.json() for a in answers]

        batched = asyncio.run(together())
        assert max(body["timings_ms"]["batch_size"] for body in batched) > 1
        for one, many in zip(alone, batched):
            assert [(p["object_id"], p["instance"]) for p in one["poses"]] == [(p["object_id"], p["instance"]) for p in many["poses"]]
            for a, b in zip(one["poses"], many["poses"]):
                np.testing.assert_allclose(a["R"], b["R"], atol=1e-4)
                np.testing.assert_allclose(a["t"], b["t"], atol=0.1)
        passes = server.metrics()[("pose_batch_size_count", ())]
        assert passes < len(alone) + len(batched)


def test_unexpected_failure_is_a_json_500(service_server, rendered_frames, monkeypatch):
    """An internal fault (injected into the engine) is answered as JSON 500 and changes nothing."""

    async def broken(request):
        raise RuntimeError("injected fault")

    monkeypatch.setattr(service_server.engine, "estimate", broken)
    response = httpx.post(f"{service_server.url}/estimate", files=rendered_frames[0].parts(), headers={"X-Request-ID": "boom"})
    assert response.status_code == 500 and response.headers["content-type"] == "application/json"
    error = response.json()["error"]
    assert error["code"] == "internal_error" and "boom" in error["message"] and "injected" not in error["message"]
    monkeypatch.undo()
    assert httpx.post(f"{service_server.url}/estimate", files=rendered_frames[0].parts(objects=[1]), timeout=60).status_code == 200
