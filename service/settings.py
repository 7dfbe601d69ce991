"""Service settings: one typed class, read from `POSE_*` environment variables and CLI flags.

Precedence (highest first): keyword arguments (tests), CLI flags (`python -m service --port 9000`),
environment (`POSE_PORT=9000`, nested estimator fields as `POSE_ESTIMATOR__RANSAC_ITERATIONS=2000`),
then the defaults below. Everything is validated once, at start.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from fcgf6d.estimator import EstimatorConfig
from service.cost import CostModel

__all__ = ["MIB", "Settings", "admin_token", "parse_cli"]

MIB = 1 << 20


class Settings(BaseSettings):
    """Every knob of the pose service (see docs/service.md for the table)."""

    model_config = SettingsConfigDict(
        env_prefix="POSE_",
        env_nested_delimiter="__",
        extra="forbid",
        cli_kebab_case=True,
        cli_implicit_flags=True,
        cli_avoid_json=True,
        cli_prog_name="python -m service",
    )

    # Where to listen.
    host: str = Field("127.0.0.1", description="address to bind")
    port: int = Field(8000, ge=0, le=65535, description="TCP port (0 = any free port)")

    # Which model to serve.
    model_store: Path | None = Field(
        None, description="model store root; default: model_store.default_root() (POSE_MODEL_STORE or the bundled store)"
    )
    model: str = Field("lmo@production", description="model reference NAME@REF (alias, version number or latest)")
    model_fallback_latest: bool = Field(True, description="when the alias in --model does not exist (yet), serve NAME@latest until it does")
    device: str = Field("auto", description="auto (cuda when available), cpu, cuda or cuda:N")
    warmup: bool = Field(True, description="run one synthetic frame through a model before serving it")
    # An uncalibrated confidence is a score, not a probability: serving it must be a choice.
    allow_uncalibrated: bool = Field(
        False, description='serve a version without a calibrated confidence; its answers then carry "calibrated": false'
    )

    # Admission, batching and timeouts.
    max_body_bytes: int = Field(32 * MIB, ge=1024, description="largest accepted request body in bytes (413 above)")
    max_image_pixels: int = Field(
        1920 * 1200, ge=1, description="largest accepted image, width x height (1920x1200: the largest documented sensor)"
    )
    max_detections: int = Field(64, ge=1, description="detections accepted in one request (400 above)")
    max_request_cost: int = Field(
        1920 * 1200 * 32,
        ge=1,
        description="work budget of one request: pixels x searches (detections + objects) x max_instances; 422 over_budget above",
    )
    admission_model: bool = Field(
        True, description="refuse requests the cost model predicts past request_timeout_s or their memory share (422 over_budget)"
    )
    memory_budget_mb: float = Field(
        1700.0,
        gt=0,
        description="peak memory the running requests may add in all, predicted by the cost model (MiB); 422 above it, 503 while it is taken",
    )
    admission_time_share: float = Field(
        0.75,
        gt=0,
        le=1,
        description="a request predicted (alone, idle) past this share of request_timeout_s is refused: the rest is for queueing",
    )
    cost: CostModel = Field(default_factory=CostModel, description="time and memory per unit of work (service.cost)")
    queue_size: int = Field(
        8, ge=1, description="estimate requests admitted at once after their body arrived (decoding, queued or solving); 503 above"
    )
    max_uploads: int = Field(64, ge=1, description="estimate bodies being received at once, before admission; 503 above")
    body_chunk_timeout_s: float = Field(10.0, gt=0, description="longest wait for the next chunk of a request body; 408 past it")
    upload_timeout_s: float = Field(60.0, gt=0, description="longest time to receive a whole request body; 408 past it")
    max_batch: int = Field(4, ge=1, description="requests whose waiting passes go through the scene network as one batch")
    batch_wait_ms: float = Field(2.0, ge=0, description="how long the device thread waits for other requests' passes after a lone one")
    request_timeout_s: float = Field(30.0, gt=0, description="per-request deadline; 503 request_timeout past it")
    max_instances: int = Field(10, ge=1, description="upper bound of the max_instances request part")
    retry_after_s: int = Field(2, ge=0, description="smallest Retry-After (seconds) of 503 overloaded answers; more when the queue is long")
    max_retry_after_s: int = Field(60, ge=0, description="largest Retry-After (seconds) of 503 overloaded answers")
    solve_workers: int = Field(2, ge=1, description="threads that decode, preprocess and solve requests")
    # Torch runs in the device thread and in every solve thread, each with its own OpenMP team: a
    # box-free request took 8-9 s through HTTP on 2 cores with torch's default, 4-5 s with 1 (docs/service.md).
    cpu_threads: int | None = Field(1, ge=1, description="torch intra-op threads, process-wide (unset: torch's choice)")
    # Full garbage collections pause every thread, the event loop too (docs/service.md).
    gc_freeze: bool = Field(
        True, description="freeze the objects alive once a model is served, so that garbage collections skip them (gc.freeze)"
    )
    # The event loop that accepts, parses and refuses requests shares the cores with the compute
    # threads; a higher nice value for those (Linux: per thread) lets it run first (docs/service.md).
    compute_nice: int = Field(
        10, ge=0, le=19, description="nice value added to the decode / solve / network threads (0: as the event loop)"
    )

    # Connections (uvicorn).
    max_connections: int = Field(256, ge=1, description="open connections + in-flight requests (uvicorn limit_concurrency); 503 above")
    keep_alive_s: float = Field(5.0, gt=0, description="idle keep-alive connections are closed after this long")
    header_timeout_s: float = Field(
        10.0,
        gt=0,
        description="connections that have not sent complete request headers this long after connecting or their last answer are closed",
    )
    max_header_bytes: int = Field(16384, ge=1024, description="largest request line + headers (h11); 431 / closed above")

    # Admin endpoints (POST /v1/reload).
    admin_token: SecretStr | None = Field(
        None, description="Bearer token of the admin endpoints; unset (and no admin_token_file): they answer 403"
    )
    admin_token_file: Path | None = Field(None, description="file holding the admin token (a mounted secret)")

    # Hot reload.
    reload_poll_s: float = Field(5.0, ge=0, description="seconds between model store checks (0 = never)")
    store_timeout_s: float = Field(
        20.0, gt=0, description="longest wait for one model store read of a check (watch token, alias); a failed check past it"
    )
    load_timeout_s: float = Field(
        300.0, gt=0, description="longest time to download, verify, load and warm up a new version; refused past it"
    )

    # Process.
    log_level: Literal["debug", "info", "warning", "error"] = Field("info", description="log level")
    log_format: Literal["json", "text"] = Field("json", description="json: one JSON object per line")
    shutdown_grace_s: int = Field(15, ge=0, description="how long shutdown waits for in-flight requests")

    estimator: EstimatorConfig = Field(default_factory=EstimatorConfig, description="estimator run-time knobs")

    @field_validator("device")
    @classmethod
    def _check_device(cls, value: str) -> str:
        value = value.strip().lower()
        if value in ("auto", "cpu", "cuda") or (value.startswith("cuda:") and value[5:].isdigit()):
            return value
        raise ValueError(f"device must be auto, cpu, cuda or cuda:N, got {value!r}")

    @field_validator("model")
    @classmethod
    def _check_model(cls, value: str) -> str:
        from model_store.names import parse_ref

        parse_ref(value)  # raises InvalidRef (a ValueError) naming the expected forms
        return value


def admin_token(settings: Settings) -> bytes | None:
    """The admin token (from a non-empty `admin_token`, else `admin_token_file`), or None when
    admin is off.

    Raises:
        ValueError: the token file cannot be read or is empty (refuse to start rather than run
            with admin silently off).
    """
    if settings.admin_token is not None and settings.admin_token.get_secret_value().strip():
        return settings.admin_token.get_secret_value().strip().encode()
    # An empty POSE_ADMIN_TOKEN (compose passes `${POSE_ADMIN_TOKEN:-}`) means "off", like unset.
    if settings.admin_token_file is None:
        return None
    try:
        token = settings.admin_token_file.read_text().strip()
    except OSError as exc:
        raise ValueError(f"cannot read admin_token_file {settings.admin_token_file}: {exc}") from None
    if not token:
        raise ValueError(f"admin_token_file {settings.admin_token_file} is empty")
    return token.encode()


def parse_cli(argv: list[str] | None) -> Settings:
    """Settings from CLI flags (over `POSE_*` environment variables and defaults)."""
    return Settings(_cli_parse_args=argv if argv is not None else True)
