"""Prometheus metrics of one app instance (names and labels are part of API.md).

Each app owns a `CollectorRegistry`, so several apps in one process (tests) do not share
counters. Label sets that a dashboard queries are created up front with value 0, so that
`rate()` and `absent()` work before the first event.
"""

from __future__ import annotations

from prometheus_client import (
    CONTENT_TYPE_LATEST,
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    generate_latest,
)
from prometheus_client import gc_collector, platform_collector, process_collector

from fcgf6d.frames import ESTIMATE_STAGES

__all__ = ["CONTENT_TYPE_LATEST", "STAGES", "ServiceMetrics"]

STAGES = ("decode", *ESTIMATE_STAGES)  # the stages fcgf6d.frames lists, plus the service's decoding
LATENCY_BUCKETS_S = (0.005, 0.01, 0.025, 0.05, 0.075, 0.1, 0.15, 0.25, 0.5, 0.75, 1.0, 1.5, 2.5, 5.0, 10.0, 30.0)
STAGE_BUCKETS_S = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)


class ServiceMetrics:
    """The service's metric families, registered in their own registry."""

    def __init__(self, registry: CollectorRegistry | None = None) -> None:
        self.registry = registry if registry is not None else CollectorRegistry()
        reg = self.registry
        process_collector.ProcessCollector(registry=reg)
        platform_collector.PlatformCollector(registry=reg)
        gc_collector.GCCollector(registry=reg)

        # Contract (API.md).
        self.requests = Counter("pose_requests_total", "HTTP requests answered", ["endpoint", "status"], registry=reg)
        self.request_duration = Histogram(
            "pose_request_duration_seconds", "Time to answer a request", ["endpoint"], buckets=LATENCY_BUCKETS_S, registry=reg
        )
        self.stage_duration = Histogram(
            "pose_stage_duration_seconds", "Time of one stage of an estimate", ["stage"], buckets=STAGE_BUCKETS_S, registry=reg
        )
        self.inflight = Gauge("pose_inflight_requests", "POST /estimate requests being answered", registry=reg)
        self.estimates = Counter("pose_estimates_total", "Poses returned", ["object"], registry=reg)
        self.model_info = Gauge("pose_model_info", "The model version being served (value 1)", ["name", "version"], registry=reg)
        self.reloads = Counter("pose_model_reloads_total", "Model version swaps tried", ["result"], registry=reg)

        # Extensions.
        self.queue_depth = Gauge("pose_queue_depth", "Estimate requests waiting for a network pass", registry=reg)
        self.admitted = Gauge("pose_admitted_requests", "Estimate requests admitted (bounded by queue_size)", registry=reg)
        self.batch_size = Histogram(
            "pose_batch_size", "Frames per scene-network pass", buckets=(1, 2, 3, 4, 6, 8, 12, 16, 32), registry=reg
        )
        self.rejected = Counter("pose_rejected_requests_total", "Estimate requests refused with 503", ["reason"], registry=reg)
        self.ready = Gauge("pose_ready", "1 when a model is loaded and warmed up", registry=reg)
        self.reserved_memory = Gauge(
            "pose_reserved_memory_mebibytes", "Predicted peak memory of the running estimate requests (of memory_budget_mb)", registry=reg
        )
        self.loop_lag = Histogram(
            "pose_event_loop_lag_seconds",
            "How late the event loop ran a timer it set (a stall delays every accept, parse and refusal)",
            buckets=(0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.075, 0.1, 0.15, 0.25, 0.5, 1.0, 2.5),
            registry=reg,
        )
        self.reload_failing = Gauge(
            "pose_model_reload_failing", "1 while the latest model-store check failed (the old model keeps serving)", registry=reg
        )
        self.store_stalled_calls = Gauge(
            "pose_model_store_stalled_calls", "Model-store calls past their deadline and not yet returned", registry=reg
        )
        self.model_load_seconds = Histogram(
            "pose_model_load_seconds",
            "Resolve + verify + load + warm-up time of a model version",
            buckets=(0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 60, 120),
            registry=reg,
        )

        for stage in STAGES:
            self.stage_duration.labels(stage=stage)
        for result in ("success", "failure"):
            self.reloads.labels(result=result)
        for reason in ("not_ready", "overloaded", "request_timeout", "budget"):
            self.rejected.labels(reason=reason)

    def set_model(self, name: str, version: str, previous: tuple[str, str] | None) -> None:
        """Point pose_model_info at the served version (dropping the old label set)."""
        if previous is not None and previous != (name, version):
            try:
                self.model_info.remove(*previous)
            except KeyError:
                pass
        self.model_info.labels(name=name, version=version).set(1)
        self.ready.set(1)

    def observe_stages(self, timings_ms: dict[str, float]) -> None:
        """Record the known stages of one estimate (ms -> seconds)."""
        for stage in STAGES:
            value = timings_ms.get(stage)
            if value is not None:
                self.stage_duration.labels(stage=stage).observe(value / 1e3)

    def render(self) -> bytes:
        return generate_latest(self.registry)
