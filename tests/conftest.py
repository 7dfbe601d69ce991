"""Shared fixtures: a small real model in a temporary model store, rendered test frames, and live
servers (uvicorn in a thread, real HTTP).

Heavy imports (torch, open3d, the renderer) happen inside the fixtures, so collecting unrelated
tests stays fast and does not depend on those packages importing.

Fixtures:
    lmo_catalogue      the 8 LM-O objects (fcgf6d.objects.ObjectModel), session-wide.
    publish_tiny_model (store_root, seed, promote="production") -> version: a tiny random-weight
                       UNet pair whose object-feature caches are memorised from rendered_frames
                       (so poses on those frames match ground truth), published.
    model_store_root   a session store holding lmo@1 promoted to production.
    rendered_frames    3 seeded synthetic 320x240 frames (RenderedFrame) with ground truth.
    live_server        factory: live_server(**settings) -> context manager yielding a LiveServer.
    service_server     one LiveServer on model_store_root per test module (do not reload it).
    pose_errors        compare poses with ground truth: pose_errors(poses, frame, catalogue) -> list.
    wait_until         wait_until(predicate, timeout_s, what): poll until true, else fail (no sleeps).

Tiers: every test module sets one of the markers unit / model / server / deploy / onboard (checked
at collection); `slow` marks tests over ~4 s. `make test` runs all, `make test-fast` the fast units.
"""

from __future__ import annotations

import contextlib
import json
import socket
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from paths import LMO_MODELS

REPO = Path(__file__).resolve().parents[1]


def pytest_sessionstart(session: pytest.Session) -> None:
    """The suite runs on data rendered from the shared LM-O models: refuse to run without them
    rather than skipping half the tests."""
    if not LMO_MODELS.is_dir():
        raise pytest.UsageError(f"LM-O models not found at {LMO_MODELS}: they are vendored in data/lmo (or set FCGF6D_SHARED)")


TIERS = ("unit", "model", "server", "deploy", "onboard")  # pyproject.toml [tool.pytest.ini_options] markers


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Every test belongs to exactly one tier (`pytestmark = pytest.mark.unit` in its module), so
    `make test-fast` (`-m "unit and not slow"`) cannot silently drop a new test module."""
    for item in items:
        tiers = sorted({mark.name for mark in item.iter_markers() if mark.name in TIERS})
        if len(tiers) != 1:
            raise pytest.UsageError(f"{item.nodeid}: needs exactly one tier marker of {TIERS}, has {tiers}")


def wait_until(predicate: Callable[[], bool], timeout_s: float = 30.0, what: str = "condition", poll_s: float = 0.05) -> None:
    """Return as soon as `predicate()` is true; fail naming `what` after `timeout_s` seconds.
    Tests wait for the state they need instead of sleeping a guessed time."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() >= deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(poll_s)


@pytest.fixture(scope="session", name="wait_until")
def wait_until_fixture() -> Callable[..., None]:
    """`wait_until(predicate, timeout_s=30, what="...")`, as a fixture for test modules."""
    return wait_until


# The tiny test network: 2 x 75k parameters, a 20 ms CPU pass on a 3,000-voxel scene.
TINY_UNET = dict(
    arch="custom",
    block="basic",
    layers=(1,) * 8,
    planes=(8, 16, 16, 16, 16, 16, 16, 16),
    init_dim=8,
    in_channels=3,
    out_channels=16,
    first_kernel=3,
)
TINY_PREPROCESS = dict(voxel_mm=6.0, scene_points=3000, object_points=256)
TEST_ESTIMATOR_SEED = 0
FRAME_SIZE = (320, 240)


@dataclass(frozen=True)
class RenderedFrame:
    """A synthetic frame: rgb (H, W, 3) uint8, depth (H, W) uint16 mm, K (3, 3), PNG bytes, and
    ground truth `instances` as dicts {obj_id, R (3, 3), t (3,) mm, visib_fract, bbox_visib [x, y, w, h],
    mask_visib (H, W) bool}."""

    rgb: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    rgb_png: bytes
    depth_png: bytes
    instances: list[dict[str, Any]]

    @property
    def object_ids(self) -> list[int]:
        return sorted({int(i["obj_id"]) for i in self.instances})

    def parts(self, **extra: Any) -> dict[str, tuple[str | None, bytes, str]]:
        """httpx `files=` for POST /estimate; `extra` parts as JSON (lists, dicts) or text."""
        files: dict[str, tuple[str | None, bytes, str]] = {
            "rgb": ("rgb.png", self.rgb_png, "image/png"),
            "depth": ("depth.png", self.depth_png, "image/png"),
            "intrinsics": (None, json.dumps({"K": self.K.tolist()}).encode(), "application/json"),
        }
        for name, value in extra.items():
            text = json.dumps(value) if isinstance(value, (list, dict)) else str(value)
            files[name] = (None, text.encode(), "text/plain")
        return files


@pytest.fixture(scope="session")
def lmo_catalogue():
    from fcgf6d.objects import LMO_NAMES, load_catalogue

    return load_catalogue(LMO_MODELS, names=LMO_NAMES)


def _memorised_objects(estimator, catalogue, frames, fallback) -> list:
    """Object-feature caches copied from the scene network's own features on `frames`.

    For every ground-truth instance, the prepared scene points inside its visible mask are
    moved into the model frame (R^T (p - t)) and keep their scene features. A model whose cache
    was built like this recognises exactly these frames, so the whole pipeline (HTTP, decoding,
    batching, matching, RANSAC, the pose convention) can be checked against ground truth
    without a trained network. Objects seen in no frame keep their `fallback` entry.
    """
    import torch
    from scipy.spatial import cKDTree

    from fcgf6d.bundle import ObjectEntry
    from fcgf6d.estimator import Frame

    seen: dict[int, list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {}
    for frame in frames:
        scene = estimator.prepare(Frame(frame.rgb, frame.depth, frame.K, 1.0), estimator.request())
        feats = estimator.scene_features([scene])[0].whole.float().cpu().numpy()
        rows, cols = scene.pixels[:, 0], scene.pixels[:, 1]
        for inst in frame.instances:
            inside = inst["mask_visib"][rows, cols]
            if inside.sum() >= 10:
                model_points = (scene.points_mm[inside].astype(np.float64) - inst["t"]) @ inst["R"]
                seen.setdefault(inst["obj_id"], []).append((model_points, scene.colors[inside], feats[inside]))
    entries = []
    by_id = {o.id: o for o in catalogue}
    for entry in fallback:
        if entry.id not in seen:
            entries.append(entry)
            continue
        points, colors, features = (np.concatenate(parts) for parts in zip(*seen[entry.id]))
        obj = by_id[entry.id]
        _, nearest = cKDTree(obj.vertices).query(points)
        entries.append(
            ObjectEntry(
                id=entry.id,
                name=entry.name,
                diameter_mm=entry.diameter_mm,
                symmetric=entry.symmetric,
                points_mm=torch.from_numpy(points.astype(np.float32)),
                colors=torch.from_numpy(colors.astype(np.float32)),
                normals=torch.from_numpy(np.asarray(obj.vertex_normals[nearest], np.float32)),
                features=torch.from_numpy(features.astype(np.float32)),
                symmetries_discrete=entry.symmetries_discrete,
            )
        )
    return entries


@contextlib.contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """Run with `n` torch intra-op threads, then restore the previous count.

    On this project's shared 2-core machines, two OpenMP threads competing with other processes
    make small sparse-conv passes over 10x slower than one thread.
    """
    import torch

    previous = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def _publish(store_root: Path, catalogue, frames, seed: int, promote: str | None) -> int:
    with torch_threads(1):
        return _publish_tiny(store_root, catalogue, frames, seed, promote)


def _publish_tiny(store_root: Path, catalogue, frames, seed: int, promote: str | None) -> int:
    import torch
    from safetensors.torch import load

    from fcgf6d.bundle import FORMAT_VERSION, PreprocessConfig, bundle_files, load_bundle
    from fcgf6d.estimator import EstimatorConfig, PoseEstimator
    from fcgf6d.nets import UNetConfig, build_unet
    from fcgf6d.registration import ConfidenceModel
    from model_store import ModelStore
    from training.publish import build_object_cache

    network = UNetConfig(**TINY_UNET)
    preprocess = PreprocessConfig(**TINY_PREPROCESS)
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        scene_net, object_net = build_unet(network).eval(), build_unet(network).eval()
    manifest = {
        "checkpoint_format": FORMAT_VERSION,
        "config": {"purpose": "service tests", "seed": seed},
        "network": network.model_dump(mode="json"),
        "preprocess": preprocess.model_dump(mode="json"),
        "metrics": {"note": "random weights, object caches memorised from the test frames"},
        "seed": seed,
        "command": "tests/conftest.py",
        "code_revision": "test",
        # The memorised caches suit the paper's matching (mutual nearest neighbours, the pose with
        # most inliers): the manifest narrows the production defaults for this model, as a real
        # checkpoint's does.
        "estimator": {"matching_top_k": 1, "hypotheses": 1, "sampling": "uniform", "ransac_iterations": 10_000, "fallback": False},
        # The service refuses a version without a confidence section (unless --allow-uncalibrated):
        # the estimator's default weights, written out, so that the service serves it with the
        # confidences it always had. Not fitted: `uncalibrated_version` publishes one without.
        "confidence": {
            "model": ConfidenceModel.default().model_dump(mode="json"),
            "threshold": 0.5,
            "calibration": {"note": "tests/conftest.py: the default weights, not fitted to anything"},
        },
    }
    files = bundle_files(scene_net, object_net, build_object_cache(object_net, catalogue, preprocess, seed=seed))
    bundle = load_bundle(
        {**manifest, "name": "lmo", "version": "candidate"},
        load(files["scene_net.safetensors"]),
        load(files["objects.safetensors"]),
        json.loads(files["objects.json"]),
        "cpu",
    )
    # The service's estimator must prepare frames exactly like this one: same seed, same preprocessing.
    estimator = PoseEstimator(bundle, EstimatorConfig(seed=TEST_ESTIMATOR_SEED))
    objects = _memorised_objects(estimator, catalogue, frames, [bundle.objects[i] for i in sorted(bundle.objects)])
    store = ModelStore(store_root)
    version = store.publish("lmo", bundle_files(scene_net, object_net, objects), manifest)
    if promote:
        store.promote("lmo", version, promote)
    return version


@pytest.fixture(scope="session")
def publish_tiny_model(lmo_catalogue, rendered_frames) -> Callable[..., int]:
    """publish_tiny_model(store_root, seed=0, promote="production") -> the new version number."""

    def publish(store_root: Path, seed: int = 0, promote: str | None = "production") -> int:
        return _publish(Path(store_root), lmo_catalogue, rendered_frames, seed, promote)

    return publish


@pytest.fixture(scope="session")
def model_store_root(tmp_path_factory, publish_tiny_model) -> Path:
    root = tmp_path_factory.mktemp("model_store")
    publish_tiny_model(root, seed=0)
    return root


def _render(catalogue, count: int, seed: int) -> list[RenderedFrame]:
    from training.synth.config import CameraConfig, SynthConfig, ViewConfig
    from training.synth.writer import render_scene

    cfg = SynthConfig(camera=CameraConfig().scaled(*FRAME_SIZE), view=ViewConfig(shadows=False), frames_per_scene=1)
    return [rendered_frame(*render_scene(catalogue, cfg, seed, scene_id, nthreads=1)) for scene_id in range(count)]


def rendered_frame(frame: Any) -> RenderedFrame:
    """A `RenderedFrame` (PNG bytes, instances as dicts) of one frame from `render_scene`."""
    import cv2

    instances = [
        {
            "obj_id": int(i.obj_id),
            "R": np.asarray(i.R_m2c),
            "t": np.asarray(i.t_m2c),
            "visib_fract": float(i.visib_fract),
            "bbox_visib": list(i.bbox_visib),
            "mask_visib": np.asarray(i.mask_visib, bool),
        }
        for i in frame.instances
    ]
    return RenderedFrame(
        rgb=frame.rgb,
        depth=frame.depth_mm,
        K=np.asarray(frame.K, np.float64),
        rgb_png=cv2.imencode(".png", cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR))[1].tobytes(),
        depth_png=cv2.imencode(".png", frame.depth_mm)[1].tobytes(),
        instances=instances,
    )


@pytest.fixture(scope="session")
def rendered_frames(lmo_catalogue) -> list[RenderedFrame]:
    return _render(lmo_catalogue, count=3, seed=7)


@pytest.fixture(scope="session")
def one_frame_split(tmp_path_factory) -> Path:
    """A BOP split on disk of one full-size rendered frame (seed 4243), for the CLIs that read one."""
    from training.synth.config import SynthConfig
    from training.synth.writer import render_split

    out = tmp_path_factory.mktemp("one_frame") / "split"
    render_split(LMO_MODELS, out, scenes=1, seed=4243, cfg=SynthConfig.model_validate({"frames_per_scene": 1}), workers=1, progress=False)
    return out


# ------------------------------------------------------------------------------ live servers


@dataclass
class LiveServer:
    """A running app: `url`, the FastAPI `app` (its state holds engine, reloader, metrics)."""

    url: str
    app: Any

    @property
    def engine(self):
        return self.app.state.engine

    def metrics(self) -> dict[tuple[str, tuple[tuple[str, str], ...]], float]:
        """/metrics parsed: (sample name, sorted labels) -> value."""
        import httpx
        from prometheus_client.parser import text_string_to_metric_families

        text = httpx.get(f"{self.url}/metrics", timeout=10).text
        return {
            (s.name, tuple(sorted(s.labels.items()))): s.value for family in text_string_to_metric_families(text) for s in family.samples
        }

    def wait_for(self, predicate: Callable[[], bool], timeout_s: float = 30.0, what: str = "condition") -> None:
        wait_until(predicate, timeout_s, what)

    def is_ready(self) -> bool:
        import httpx

        return httpx.get(f"{self.url}/readyz", timeout=10).status_code == 200


TEST_SETTINGS: dict[str, Any] = dict(
    device="cpu",
    reload_poll_s=0.2,
    solve_workers=2,
    log_level="warning",
    shutdown_grace_s=5,
    cpu_threads=1,
)


def torch_thread_count() -> int:
    import torch

    return torch.get_num_threads()


@contextlib.contextmanager
def _serve(settings_kwargs: dict[str, Any], wait_ready: bool) -> Iterator[LiveServer]:
    import uvicorn

    from fcgf6d.estimator import EstimatorConfig
    from service.app import create_app
    from service.settings import Settings

    kwargs = {**TEST_SETTINGS, **settings_kwargs}
    kwargs.setdefault("estimator", EstimatorConfig(ransac_iterations=200, seed=TEST_ESTIMATOR_SEED))
    app = create_app(Settings(**kwargs))
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    config = uvicorn.Config(app, log_config=None, access_log=False, lifespan="on", timeout_graceful_shutdown=5)
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True, name=f"uvicorn-{port}")
    live = LiveServer(url=f"http://127.0.0.1:{port}", app=app)
    threads = contextlib.ExitStack()
    threads.enter_context(torch_threads(torch_thread_count()))  # the app's cpu_threads is process-wide: restore it
    thread.start()
    try:
        live.wait_for(lambda: server.started, 30, "uvicorn to start")
        if wait_ready:
            live.wait_for(live.is_ready, 60, "/readyz to turn 200")
        yield live
    finally:
        server.should_exit = True
        thread.join(timeout=30)
        sock.close()
        threads.close()


@pytest.fixture(scope="session")
def live_server() -> Callable[..., contextlib.AbstractContextManager[LiveServer]]:
    """live_server(wait_ready=True, **settings) -> context manager yielding a LiveServer."""

    def start(wait_ready: bool = True, **settings: Any) -> contextlib.AbstractContextManager[LiveServer]:
        return _serve(settings, wait_ready)

    return start


@pytest.fixture(scope="module")
def service_server(live_server, model_store_root) -> Iterator[LiveServer]:
    """A server on the session store (lmo@production = 1) shared by a module; do not reload it.

    Module-scoped so that its process-wide torch thread setting ends with the module."""
    with live_server(model_store=model_store_root, reload_poll_s=0) as server:
        yield server


# ------------------------------------------------------------------------ ground truth


def compare_poses_to_ground_truth(poses: list[dict[str, Any]], frame: RenderedFrame, catalogue) -> list[dict[str, Any]]:
    """Match each returned pose to the ground-truth instance of its object with the lowest error.

    Args:
        poses: the `poses` list of an /estimate answer (dicts with object_id, R, t).
        frame: the frame with its ground truth.
        catalogue: ObjectModel list (vertices in mm, diameter_mm, symmetric).

    Returns:
        One dict per pose: object_id, instance, add_mm, adds_mm, error_mm (ADD-S for symmetric
        objects, else ADD), threshold_mm (0.1 x diameter), success (error < threshold), and
        matched (whether the object is in the frame's ground truth at all).
    """
    from fcgf6d import metrics

    objects = {o.id: o for o in catalogue}
    rows = []
    for pose in poses:
        obj = objects[int(pose["object_id"])]
        points = np.asarray(obj.vertices, np.float64)
        R, t = np.asarray(pose["R"], np.float64), np.asarray(pose["t"], np.float64)
        if len(points) > 2000:  # a fixed subsample keeps ADD-S cheap
            points = points[np.linspace(0, len(points) - 1, 2000).astype(np.int64)]
        candidates = [g for g in frame.instances if g["obj_id"] == obj.id]
        best = None
        for gt in candidates:
            add, adds = metrics.add(points, gt["R"], gt["t"], R, t), metrics.adds(points, gt["R"], gt["t"], R, t)
            error = adds if obj.symmetric else add
            if best is None or error < best[2]:
                best = (add, adds, error)
        threshold = 0.1 * float(obj.diameter_mm)
        add, adds, error = best if best is not None else (float("inf"),) * 3
        rows.append(
            {
                "object_id": obj.id,
                "instance": int(pose.get("instance", 0)),
                "add_mm": add,
                "adds_mm": adds,
                "error_mm": error,
                "threshold_mm": threshold,
                "success": error < threshold,
                "matched": best is not None,
            }
        )
    return rows


@pytest.fixture(scope="session")
def pose_errors() -> Callable[..., list[dict[str, Any]]]:
    """The ground-truth comparison `compare_poses_to_ground_truth(poses, frame, catalogue)`."""
    return compare_poses_to_ground_truth
