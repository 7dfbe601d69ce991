"""Every metric the Grafana dashboard queries is exposed by a running service."""

from __future__ import annotations

from pathlib import Path

import httpx
from prometheus_client.parser import text_string_to_metric_families

from deploy_util import dashboard_metric_names
import pytest

pytestmark = pytest.mark.server

DASHBOARD = Path(__file__).resolve().parents[1] / "docker" / "grafana" / "dashboards" / "pose-service.json"


def test_dashboard_metrics_are_exposed(service_server, rendered_frames):
    frame = rendered_frames[0]
    assert httpx.post(f"{service_server.url}/estimate", files=frame.parts(), timeout=60).status_code == 200
    text = httpx.get(f"{service_server.url}/metrics").text
    exposed = {family.name for family in text_string_to_metric_families(text)}
    # The parser names counters without their _total suffix; count both spellings.
    exposed |= {f"{name}_total" for name in exposed}
    wanted = dashboard_metric_names(DASHBOARD)
    assert wanted, "the dashboard queries no metric"
    assert not wanted - exposed, f"queried by the dashboard but not exposed: {sorted(wanted - exposed)}"
