"""Deployment beyond one machine: the compose `scale` profile, its Envoy and Prometheus config, and
the Kubernetes manifests in deploy/k8s (validated against the Kubernetes schemas by kubernetes-validate,
then checked for what a cluster needs to route, probe, scale and schedule replicas on GPUs).
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import yaml

from deploy_util import active_profiles, api_metric_names, enabled_services, read_dotenv, unmet_dependencies
from test_deploy import compose_config, compose_env, container_ports, require_tool, run_compose, volume_mounts

pytestmark = pytest.mark.deploy

ROOT = Path(__file__).resolve().parents[1]
DOCKER = ROOT / "docker"
K8S = ROOT / "deploy" / "k8s"
SCALE_SERVICES = {"minio", "models-upload", "pose", "lb"}


@pytest.fixture(scope="module")
def scale() -> dict[str, Any]:
    return compose_config("scale")


def test_scale_profile_config_is_valid() -> None:
    result = run_compose("scale", "config", "-q")
    assert result.returncode == 0, result.stderr


def test_scale_profile_starts_the_bucket_the_replicas_and_the_balancer(scale: dict[str, Any]) -> None:
    profiles = active_profiles(["scale"], compose_env(), read_dotenv(ROOT / ".env"))
    enabled = enabled_services(scale, profiles)
    assert SCALE_SERVICES <= enabled and not {"service", "service-cpu"} & enabled
    assert not unmet_dependencies(scale, enabled)
    for other in (None, "cpu"):  # the profile adds nothing to the others
        assert not SCALE_SERVICES & enabled_services(
            compose_config(other), active_profiles([other] if other else [], compose_env(), read_dotenv(ROOT / ".env"))
        )


def test_replicas_follow_the_bucket_and_publish_no_port(scale: dict[str, Any]) -> None:
    services = scale["services"]
    pose, upload = services["pose"], services["models-upload"]
    env = pose["environment"]
    assert env["POSE_MODEL_STORE"].startswith("s3://") and env["AWS_ENDPOINT_URL"] == "http://minio:9000"
    assert float(env["POSE_RELOAD_POLL_S"]) > 0
    assert "ports" not in pose and "8000" in [str(p) for p in pose["expose"]]  # `--scale pose=3` cannot clash
    assert pose["depends_on"]["models-upload"]["condition"] == "service_completed_successfully"
    assert upload["depends_on"]["minio"]["condition"] == "service_healthy"
    command = upload["command"]
    assert command[:5] == ["python", "-m", "model_store", "copy", "/models"]
    assert command[5] == env["POSE_MODEL_STORE"] and command[command.index("--ref") + 1] == env["POSE_MODEL"]
    for key in ("AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY"):
        assert upload["environment"][key] == env[key]
    assert services["minio"]["environment"]["MINIO_ROOT_USER"] == env["AWS_ACCESS_KEY_ID"]
    assert all(p.startswith("127.0.0.1:") for p in map(str, services["minio"].get("ports", [])))


def test_balancer_routes_only_to_ready_replicas(scale: dict[str, Any]) -> None:
    lb = scale["services"]["lb"]
    (config_path,) = [a for a in lb["command"] if a.endswith(".yaml")]
    assert Path(volume_mounts(lb)[config_path][0]) == DOCKER / "envoy-scale.yaml"
    assert 8000 in container_ports(lb)
    envoy = yaml.safe_load((DOCKER / "envoy-scale.yaml").read_text())
    (listener,) = envoy["static_resources"]["listeners"]
    assert listener["address"]["socket_address"]["port_value"] == 8000
    (cluster,) = envoy["static_resources"]["clusters"]
    assert cluster["type"] == "STRICT_DNS"  # every A record of `pose`: every replica
    (endpoint,) = cluster["load_assignment"]["endpoints"][0]["lb_endpoints"]
    assert endpoint["endpoint"]["address"]["socket_address"] == {"address": "pose", "port_value": 8000}
    (check,) = cluster["health_checks"]
    assert check["http_health_check"]["path"] == "/readyz"
    assert cluster["common_lb_config"]["healthy_panic_threshold"]["value"] == 0  # never to unready ones
    route = listener["filter_chains"][0]["filters"][0]["typed_config"]["route_config"]["virtual_hosts"][0]["routes"][0]
    assert route["route"]["cluster"] == cluster["name"]


def test_prometheus_scrapes_every_replica_as_the_pose_service_job() -> None:
    prom = yaml.safe_load((DOCKER / "prometheus.yml").read_text())
    (job,) = [j for j in prom["scrape_configs"] if j["job_name"] == "pose-replicas"]
    (dns,) = job["dns_sd_configs"]
    assert dns["names"] == ["pose"] and dns["type"] == "A" and dns["port"] == 8000
    assert {"target_label": "job", "replacement": "pose-service"} in job["relabel_configs"]
    promtool = require_tool("promtool", "apt-get install prometheus")
    result = subprocess.run([promtool, "check", "config", "prometheus.yml"], cwd=DOCKER, capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr


# ------------------------------------------------------------------------------ Kubernetes


def _manifests() -> dict[str, dict[str, Any]]:
    docs = [d for path in sorted(K8S.glob("*.yaml")) for d in yaml.safe_load_all(path.read_text()) if d]
    return {d["kind"]: d for d in docs}


def _validator() -> str:
    path = shutil.which("kubernetes-validate") or shutil.which("kubernetes-validate", path=str(Path(sys.executable).parent))
    if path is None:
        pytest.fail("kubernetes-validate is not installed: pip install kubernetes-validate (in the dev extras)", pytrace=False)
    return path


def test_manifests_pass_the_kubernetes_schemas() -> None:
    files = sorted(map(str, K8S.glob("*.yaml")))
    assert len(files) >= 4
    result = subprocess.run([_validator(), "--strict", "-k", "1.30.0", *files], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stdout + result.stderr


def test_validator_rejects_a_broken_manifest(tmp_path: Path) -> None:
    broken = yaml.safe_load((K8S / "deployment.yaml").read_text())
    broken["spec"]["template"]["spec"]["containers"][0]["readinesProbe"] = {"httpGet": {"path": "/readyz"}}
    (tmp_path / "broken.yaml").write_text(yaml.safe_dump(broken))
    result = subprocess.run(
        [_validator(), "--strict", "-k", "1.30.0", str(tmp_path / "broken.yaml")], capture_output=True, text=True, timeout=120
    )
    assert result.returncode != 0 and "readinesProbe" in result.stdout + result.stderr


def test_deployment_probes_gpu_store_and_service() -> None:
    m = _manifests()
    deployment, service, hpa, pdb = m["Deployment"], m["Service"], m["HorizontalPodAutoscaler"], m["PodDisruptionBudget"]
    pod = deployment["spec"]["template"]
    (container,) = pod["spec"]["containers"]
    port = {p["name"]: p["containerPort"] for p in container["ports"]}["http"]
    assert port == 8000
    assert container["readinessProbe"]["httpGet"] == {"path": "/readyz", "port": "http"}
    assert container["livenessProbe"]["httpGet"] == {"path": "/healthz", "port": "http"}
    assert container["startupProbe"]["httpGet"]["path"] == "/healthz"
    assert container["resources"]["limits"]["nvidia.com/gpu"] == 1 == container["resources"]["requests"]["nvidia.com/gpu"]
    env = {e["name"]: e.get("value") for e in container["env"]}
    assert env["POSE_MODEL_STORE"].startswith("s3://") and env["POSE_DEVICE"] == "cuda"
    mounts = {v["mountPath"]: v["name"] for v in container["volumeMounts"]}
    assert env["POSE_MODEL_CACHE"] in mounts  # the cache is writable although the root file system is not
    assert container["securityContext"]["readOnlyRootFilesystem"] is True
    assert pod["spec"]["securityContext"]["runAsUser"] == 10001
    assert pod["spec"]["terminationGracePeriodSeconds"] > 15  # > POSE_SHUTDOWN_GRACE_S
    labels = pod["metadata"]["labels"]
    assert deployment["spec"]["selector"]["matchLabels"].items() <= labels.items()
    assert service["spec"]["selector"].items() <= labels.items()
    assert pdb["spec"]["selector"]["matchLabels"].items() <= labels.items()
    assert service["spec"]["ports"][0]["targetPort"] == "http"
    assert hpa["spec"]["scaleTargetRef"] == {"apiVersion": "apps/v1", "kind": "Deployment", "name": deployment["metadata"]["name"]}


def test_hpa_scales_on_a_metric_of_the_contract() -> None:
    hpa = _manifests()["HorizontalPodAutoscaler"]
    (metric,) = hpa["spec"]["metrics"]
    assert metric["type"] == "Pods" and metric["pods"]["metric"]["name"] == "pose_inflight_requests"
    assert "pose_inflight_requests" in api_metric_names(ROOT / "docs" / "API.md")
    assert hpa["spec"]["minReplicas"] >= 1 and hpa["spec"]["maxReplicas"] > hpa["spec"]["minReplicas"]
