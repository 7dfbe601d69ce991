"""Lean installs: the service imports without Open3D, the client without torch or FastAPI, and
the lock pins what the extras install."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

pytestmark = pytest.mark.unit

REPO = Path(__file__).resolve().parents[1]

# A meta-path finder that makes the named top-level packages unimportable in a child process.
_BLOCK = """
import sys
class _Block:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in {blocked!r}:
            raise ImportError("blocked for this test: " + name)
sys.meta_path.insert(0, _Block())
"""


def _python(code: str, blocked: tuple[str, ...] = ()) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-c", _BLOCK.format(blocked=set(blocked)) + code], cwd=REPO, capture_output=True, text=True, timeout=120
    )


def test_the_service_imports_without_open3d_or_the_training_packages() -> None:
    """The `serve` extra has no Open3D (only ICP, `refine`, uses it) and none of the training-only
    packages: `python -m service`'s imports must not need them."""
    run = _python(
        "import service.app, service.__main__, fcgf6d.registration, fcgf6d.estimator; "
        "assert 'open3d' not in sys.modules, 'open3d was imported'",
        blocked=("open3d", "yaml", "tqdm", "tensorboard", "training"),
    )
    assert run.returncode == 0, run.stderr


def test_the_client_imports_without_torch_fastapi_or_open3d() -> None:
    run = _python(
        "import service.client, service.client_cli; print('ok')",
        blocked=("torch", "fastapi", "starlette", "uvicorn", "open3d", "safetensors"),
    )
    assert run.returncode == 0 and run.stdout.strip() == "ok", run.stderr


def test_a_missing_open3d_names_the_extra_that_installs_it() -> None:
    run = _python(
        "import numpy as np\nfrom fcgf6d.registration import refine_icp\n"
        "points = np.random.default_rng(0).random((50, 3)) * 100 + [0, 0, 500]\n"
        "refine_icp(points, None, points, np.eye(3), np.zeros(3), 10.0)",
        blocked=("open3d",),
    )
    assert run.returncode != 0 and "pip install 'fcgf6d-pose[icp]'" in run.stderr, run.stderr


def test_the_client_extra_does_not_pull_in_torch_or_the_server() -> None:
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    client = [*project["dependencies"], *project["optional-dependencies"]["client"]]
    names = {dep.split(">")[0].split("=")[0].split("[")[0].strip().lower() for dep in client}
    assert names.isdisjoint({"torch", "fastapi", "uvicorn", "open3d", "fcgf6d-pose"}), names
    assert {"httpx", "numpy", "opencv-python-headless"} <= names


def test_the_lock_pins_the_installed_versions_of_everything_the_extras_need() -> None:
    """docker/requirements.lock is what `make install` and the Dockerfiles install with; after a
    dependency change, regenerate it with `make lock` (docker/lock.py) from a passing venv."""
    pytest.importorskip("packaging")
    run = subprocess.run([sys.executable, "docker/lock.py", "--check"], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stdout + run.stderr
    lock = (REPO / "docker" / "requirements.lock").read_text()
    assert "\ntorch==" not in lock and "\nopen3d==" not in lock, "torch and open3d are pinned in constraints.txt only"


@pytest.mark.slow
def test_import_bench_reports_each_module_and_whether_open3d_loaded(tmp_path: Path) -> None:
    import json

    out = tmp_path / "imports.json"
    run = subprocess.run(
        [sys.executable, "bench/imports.py", "--repeats", "1", "--modules", "service.app", "open3d", "--json", str(out)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert run.returncode == 0, run.stderr
    records = {(r["params"]["module"], r["metric"]): r["value"] for r in json.loads(out.read_text())}
    assert records[("service.app", "open3d_loaded")] == 0.0 and records[("open3d", "open3d_loaded")] == 1.0
    assert records[("service.app", "import_s")] > 0 and "| service.app |" in run.stdout
