"""Issue 33 row 6 on a real server and store: a version carries probe poses, and a version whose
networks do not belong together (scene network swapped for the object network, every checksum
consistent) is refused at warm-up while the old one keeps serving."""

from __future__ import annotations

import json

import httpx
import numpy as np
import pytest

from test_hardening import ADMIN, _normal, hardened_server

pytestmark = pytest.mark.server


def _version_files(store, ref: str) -> tuple[dict[str, bytes], dict]:
    resolved = store.resolve(ref)
    manifest = store.verify(resolved)
    files = {p.name: p.read_bytes() for p in resolved.path.iterdir() if p.name != "manifest.json"}
    from model_store.manifest import STORE_KEYS

    keep = {k: v for k, v in manifest.items() if k not in STORE_KEYS}
    return files, keep


def _probes_of(store, ref: str, frames) -> list:
    """Probes from the test frames the tiny model memorised: each boxed instance it poses right."""
    from conftest import TEST_ESTIMATOR_SEED
    from fcgf6d.bundle import load_bundle_from_store
    from fcgf6d.estimator import EstimatorConfig, Frame, PoseEstimator
    from fcgf6d.metrics import add_or_adds
    from fcgf6d.probes import Probe, crop_frame, probe_answer

    bundle = load_bundle_from_store(store, store.resolve(ref), "cpu")
    estimator = PoseEstimator(bundle, EstimatorConfig(seed=TEST_ESTIMATOR_SEED))
    probes = []
    for frame in frames:
        for inst in frame.instances:
            entry = bundle.objects[inst["obj_id"]]
            if inst["visib_fract"] < 0.7 or any(p.object_id == entry.id for p in probes):
                continue
            # The whole frame (a margin past its edges): the memorised features are those of whole frames.
            crop, box = crop_frame(Frame(frame.rgb, frame.depth, frame.K), tuple(inst["bbox_visib"]), margin=100.0)
            pose = probe_answer(estimator, Probe(crop, entry.id, box, np.eye(3), np.zeros(3), 0.0))
            points = entry.points_mm.numpy().astype(np.float64)
            if pose is not None and add_or_adds(points, inst["R"], inst["t"], pose.R, pose.t, entry.symmetric) < 0.1 * entry.diameter_mm:
                probes.append(Probe(crop, entry.id, box, pose.R, pose.t, pose.confidence))
    assert len(probes) >= 2, "the tiny model poses the frames it memorised"
    return probes[:3]


def test_a_version_whose_networks_are_swapped_is_refused_by_its_probes(tmp_path, publish_tiny_model, rendered_frames):
    from fcgf6d.probes import probe_files
    from model_store import ModelStore

    root = tmp_path / "store"
    publish_tiny_model(root, seed=0)
    store = ModelStore(root)
    probes = _probes_of(store, "lmo@1", rendered_frames)
    files, manifest = _version_files(store, "lmo@1")
    probed = {**files, **probe_files(probes, len(probes) - 1)}
    with_probes = store.publish("lmo", probed, {**manifest, "probes": {"count": len(probes), "min_agreeing": len(probes) - 1}})
    with hardened_server(model_store=root, warmup=True) as (server, _):
        store.promote("lmo", with_probes, "production")
        outcome = httpx.post(f"{server.url}/v1/reload", headers=ADMIN, timeout=120).json()
        assert outcome["result"] == "success" and outcome["model"]["version"] == str(with_probes), outcome  # its probes agree
        # The same version with the scene network's file holding the object network's weights.
        swapped = {
            **probed,
            "scene_net.safetensors": probed["object_net.safetensors"],
            "object_net.safetensors": probed["scene_net.safetensors"],
        }
        broken = store.publish("lmo", swapped, {**manifest, "probes": {"count": len(probes), "min_agreeing": len(probes) - 1}})
        store.promote("lmo", broken, "production")
        outcome = httpx.post(f"{server.url}/v1/reload", headers=ADMIN, timeout=120).json()
        assert outcome["result"] == "failure" and "probe" in outcome["message"], outcome
        assert outcome["model"]["version"] == str(with_probes)
        ready = httpx.get(f"{server.url}/readyz").json()
        assert ready["reload"]["result"] == "failure" and "WarmupError" in ready["reload"]["message"], ready
        _normal(server, rendered_frames[0])
        # Without its probes the swapped version loads and runs: the probes are what catches it.
        unprobed = {k: v for k, v in swapped.items() if not k.startswith("probes.")}
        blind = store.publish("lmo", unprobed, manifest)
        store.promote("lmo", blind, "production")
        outcome = httpx.post(f"{server.url}/v1/reload", headers=ADMIN, timeout=120).json()
        assert outcome["result"] == "success", outcome
    assert json.loads((root / "lmo" / "versions" / str(with_probes) / "probes.json").read_text())["probes"]
