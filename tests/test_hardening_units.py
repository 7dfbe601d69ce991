"""Issue 21 fixes below HTTP: object references, voxel keys, the admin token, dangling aliases,
the solve's cancellation, the request cost budget and the compute threads' priority (real objects, no mocks)."""

from __future__ import annotations

import gc
import json
import os
import sys
import threading

import numpy as np
import pytest
import torch

from fcgf6d.geometry import voxelize
from model_store import ModelStore, NotFound
from service.decode import decode_estimate, parse_objects
from service.errors import ApiError
from service.loader import resolve_served
from service.multipart import FormPart
from service.settings import Settings, admin_token

pytestmark = pytest.mark.unit


def _part(name: str, text: str) -> FormPart:
    return FormPart(name=name, data=text.encode())


def test_voxel_keys_of_a_huge_extent_do_not_overflow():
    """A focal length of 0.001 px back-projects to ~1e8 mm: packed int64 keys would wrap."""
    rng = np.random.default_rng(0)
    points = np.concatenate([rng.uniform(-3e8, 3e8, (500, 3)), rng.uniform(0, 30, (500, 3))])
    vox = voxelize(points, 6.0, mode="first")
    expected = np.unique(np.floor(points / 6.0).astype(np.int64), axis=0)
    assert np.array_equal(np.sort(vox.coords.astype(np.int64), axis=0), np.sort(expected, axis=0))
    assert np.array_equal(np.floor(points[vox.representative] / 6.0).astype(np.int64), vox.coords)


def test_object_refs_are_validated_in_linear_time():
    refs = parse_objects(_part("objects", json.dumps(list(range(1000, 1000 + 1000)) * 1)))
    assert len(refs) == 1000
    assert parse_objects(_part("objects", '[3, 3, "3", "ape", "ape", 1]')) == [3, "ape", 1]
    with pytest.raises(ApiError) as exc:
        parse_objects(_part("objects", json.dumps(list(range(20)))), catalogue_size=8)
    assert (exc.value.status, exc.value.code) == (400, "invalid_objects")
    assert parse_objects(_part("objects", '["²"]')) == ["²"]  # a name (not int("²")): unknown_object later
    for text in (json.dumps([10**4000]), json.dumps(["9" * 5000]), "9" * 5000, "[" * 2000 + "]" * 2000):
        with pytest.raises(ApiError) as exc:
            parse_objects(_part("objects", text))
        assert (exc.value.status, exc.value.code) == (400, "invalid_objects"), text[:20]


def test_bundle_object_by_ref_refuses_odd_digits(service_server):
    bundle = service_server.engine.model.bundle
    for ref in ("²", "٣", "9" * 5000, "-" + "1" * 30):
        with pytest.raises(KeyError):
            bundle.object_by_ref(ref)
    assert bundle.object_by_ref("1").id == 1


def test_cost_budget_is_checked_before_decoding(rendered_frames):
    frame = rendered_frames[0]
    parts = {name: FormPart(name=name, data=data) for name, (_, data, _) in frame.parts().items()}
    parts["detections"] = _part("detections", json.dumps([{"object_id": 1, "bbox": [1, 1, 50, 50]}] * 9))
    parts["max_instances"] = _part("max_instances", "2")
    pixels = frame.depth.size
    kwargs = dict(max_image_pixels=10**7, max_instances_cap=10, max_detections=64, catalogue_size=8)
    # 9 detections + 8 objects (all of them) = 17 searches x 2 instances
    decode_estimate(parts, max_request_cost=pixels * 17 * 2, **kwargs)
    with pytest.raises(ApiError) as exc:
        decode_estimate(parts, max_request_cost=pixels * 17 * 2 - 1, **kwargs)
    assert (exc.value.status, exc.value.code) == (422, "over_budget")


def test_admin_token_from_value_or_file(tmp_path):
    assert admin_token(Settings()) is None
    assert admin_token(Settings(admin_token="")) is None  # compose's empty ${POSE_ADMIN_TOKEN:-}
    assert admin_token(Settings(admin_token="s3cret")) == b"s3cret"
    secret = tmp_path / "token"
    secret.write_text("from-a-file\n")
    assert admin_token(Settings(admin_token_file=secret)) == b"from-a-file"
    secret.write_text("  \n")
    with pytest.raises(ValueError, match="empty"):
        admin_token(Settings(admin_token_file=secret))
    with pytest.raises(ValueError, match="cannot read"):
        admin_token(Settings(admin_token_file=tmp_path / "missing"))


def test_dangling_alias_is_an_error_not_latest(tmp_path, publish_tiny_model):
    root = tmp_path / "store"
    publish_tiny_model(root, seed=0)
    publish_tiny_model(root, seed=1, promote=None)  # 2: published, not promoted
    store = ModelStore(root)
    assert resolve_served(store, "lmo@production", True)[0].version == 1
    assert resolve_served(store, "lmo@staging", True)[0].version == 2  # a missing alias still falls back
    aliases = root / "lmo" / "aliases.json"
    doc = json.loads(aliases.read_text())
    doc["aliases"]["production"] = 99
    doc["counter"] += 1
    aliases.write_text(json.dumps(doc))
    with pytest.raises(NotFound, match="99"):
        resolve_served(store, "lmo@production", True)


def test_solve_stops_when_asked(service_server, rendered_frames, monkeypatch):
    from fcgf6d.estimator import Frame
    from fcgf6d.frames import Cancelled
    from fcgf6d.search import ObjectSearch

    estimator = service_server.engine.model.estimator
    frame = rendered_frames[0]
    scene = estimator.prepare(Frame(frame.rgb, frame.depth, frame.K, 1.0), estimator.request())
    feats = estimator.scene_features([scene])[0]
    calls: list[int] = []
    searched: set[int] = set()
    best = ObjectSearch.best

    def spied(self, *args, **kwargs):  # the real search, noting whose it is
        searched.add(self.entry.id)
        return best(self, *args, **kwargs)

    def stop_after_two() -> bool:
        calls.append(1)
        return len(calls) > 2

    monkeypatch.setattr(ObjectSearch, "best", spied)
    with pytest.raises(Cancelled):
        estimator.solve(scene, feats, should_stop=stop_after_two)
    # Checked before each object (in the search threads at once): once it said stop, no other
    # object was searched.
    assert len(calls) >= 3 and len(searched) == 2, (len(calls), searched)
    poses, not_found, _ = estimator.solve(scene, feats, estimator.request([1]), should_stop=lambda: False)
    assert len(poses) + len(not_found) == 1


def test_compose_monitoring_has_no_default_credentials_and_binds_loopback():
    import yaml

    from conftest import REPO

    text = (REPO / "docker-compose.yml").read_text()
    compose = yaml.safe_load(text)
    grafana = compose["services"]["grafana"]
    env = grafana["environment"]
    assert "GF_SECURITY_ADMIN_PASSWORD" not in env and env["GF_SECURITY_ADMIN_PASSWORD__FILE"].startswith("/run/secrets/")
    assert grafana["secrets"] == ["grafana_admin_password"] and "file" in compose["secrets"]["grafana_admin_password"]
    assert env["GF_AUTH_ANONYMOUS_ENABLED"] == "${GRAFANA_ANONYMOUS:-false}"
    assert not any("enable-lifecycle" in arg and not arg.lstrip().startswith("#") for arg in compose["services"]["prometheus"]["command"])
    ports = [p for name in ("prometheus", "grafana") for p in compose["services"][name]["ports"]]
    ports += compose["x-service"]["ports"]
    assert ports and all(p.startswith(("127.0.0.1:", "${POSE_BIND:-127.0.0.1}:")) for p in ports), ports


def test_retry_after_follows_the_queue():
    from service.engine import Engine
    from service.metrics import ServiceMetrics

    engine = Engine(Settings(solve_workers=2, queue_size=8, retry_after_s=2, max_retry_after_s=30), ServiceMetrics())
    try:
        assert engine.retry_after_s() == 2  # nothing measured yet: the floor
        for _ in range(3):
            with engine.admit():
                pass
        assert engine.retry_after_s() == 2  # instant requests: the floor
        engine._service_s, engine._admitted = 3.0, 7  # 8 requests of 3 s on 2 workers: 12 s
        assert engine.retry_after_s() == 12
        engine._service_s = 100.0
        assert engine.retry_after_s() == 30  # capped
    finally:
        engine._admitted = 0
        engine.cpu_pool.shutdown()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="per-thread nice values are Linux's")
def test_compute_threads_run_below_the_event_loop():
    from service.engine import Engine
    from service.metrics import ServiceMetrics

    def own_nice() -> int:
        return os.getpriority(os.PRIO_PROCESS, threading.get_native_id())

    base = own_nice()
    if base >= 19:
        pytest.skip("this process already runs at the lowest priority")

    def network_nice(clouds) -> list[torch.Tensor]:  # stands in for a pass: runs where passes run
        return [torch.tensor([own_nice()])]

    class Cloud:
        coords = np.zeros((1, 3), np.int32)

    engine = Engine(Settings(solve_workers=1, compute_nice=5), ServiceMetrics())
    level = Engine(Settings(solve_workers=1, compute_nice=0), ServiceMetrics())
    try:
        assert engine.cpu_pool.submit(own_nice).result() == min(19, base + 5)
        assert int(engine.device.submit(network_nice, [Cloud()]).result(10).features[0]) == min(19, base + 5)
        assert level.cpu_pool.submit(own_nice).result() == base
        assert own_nice() == base  # the caller (the event loop's thread) keeps its priority
    finally:
        for eng in (engine, level):
            eng.cpu_pool.shutdown()
            eng.device.close()


def test_freeze_heap_takes_the_live_objects_out_of_the_collectors_reach():
    from service.engine import freeze_heap

    before = gc.get_freeze_count()
    kept = [[i] for i in range(20_000)]  # lists: always tracked by the collector
    try:
        frozen = freeze_heap(collect=True)
        # (other threads of the suite may free frozen objects meanwhile: the count only shrinks)
        assert frozen >= before + len(kept) and gc.get_freeze_count() >= len(kept)
        assert sum(gc.get_count()) < 1_000  # the young generations were emptied into the frozen one
    finally:
        gc.unfreeze()  # other tests start from an unfrozen heap
    assert gc.get_freeze_count() == 0


def test_a_reload_unfreezes_the_heap_and_freezes_it_again_without_the_old_model():
    """The first model is frozen with the heap; after a swap it must still be freed (its estimator
    and search policy form a cycle that a frozen heap would keep forever)."""
    import asyncio
    import weakref

    import torch

    from model_store import default_root
    from service.engine import Engine
    from service.loader import load_model
    from service.metrics import ServiceMetrics

    store = ModelStore(default_root())
    settings = Settings(request_timeout_s=0.05, compute_nice=0)
    resolved = resolve_served(store, settings.model, True)[0]

    async def reload_twice() -> None:
        engine = Engine(settings, ServiceMetrics())
        try:
            first = load_model(store, resolved, settings.model, torch.device("cpu"), settings.estimator, warmup=False)
            engine.swap(first)
            assert gc.get_freeze_count() > 0
            old_estimator = weakref.ref(first.estimator)
            del first
            engine.swap(load_model(store, resolved, settings.model, torch.device("cpu"), settings.estimator, warmup=False))
            assert gc.get_freeze_count() == 0  # unfrozen at once: the old model is collectable
            await asyncio.sleep(settings.request_timeout_s + 1.3)  # the refreeze: request_timeout_s + 1 s later
            assert gc.get_freeze_count() > 0
            assert old_estimator() is None  # collected before the heap was frozen again
        finally:
            await engine.stop()
            gc.unfreeze()

    asyncio.run(reload_twice())


def test_the_event_loop_lag_probe_sees_a_stall():
    import asyncio
    import time

    from service.engine import Engine
    from service.metrics import ServiceMetrics

    metrics = ServiceMetrics()

    async def stall() -> None:
        engine = Engine(Settings(compute_nice=0), metrics)
        engine.start()
        try:
            await asyncio.sleep(0.35)  # a few quiet probes
            time.sleep(0.3)  # blocks the loop, as a GIL-holding thread or a collection would
            await asyncio.sleep(0.25)
        finally:
            await engine.stop()

    asyncio.run(stall())
    count = metrics.registry.get_sample_value("pose_event_loop_lag_seconds_count")
    under_150ms = metrics.registry.get_sample_value("pose_event_loop_lag_seconds_bucket", {"le": "0.15"})
    assert count is not None and under_150ms is not None
    assert count >= 4
    assert count - under_150ms >= 1  # the stalled wake-up, 0.2-0.3 s late
    assert under_150ms >= 1  # the quiet ones (a busy machine may delay one of those too)
    assert metrics.registry.get_sample_value("pose_event_loop_lag_seconds_bucket", {"le": "0.5"}) == count
