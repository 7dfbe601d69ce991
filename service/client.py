"""Typed httpx clients of the pose service, and its CLI.

    with PoseClient("http://127.0.0.1:8000") as client:
        result = client.estimate("rgb.png", "depth.png", {"fx": 572.4, "fy": 573.6, "cx": 325.3, "cy": 242.0})
        for pose in result.poses:
            print(pose.object_name, pose.confidence, pose.matrix())

    python -m service.client estimate --url http://127.0.0.1:8000 --rgb rgb.png --depth depth.png \\
        --intrinsics camera.json [--objects 1,5,can] [--overlay out.png]

Images are given as numpy arrays (rgb (H, W, 3) uint8 RGB, depth (H, W) uint16), file paths or
encoded bytes; intrinsics as a (3, 3) array, a dict ({"fx",..} or {"K": ..}) or a JSON file path
(BOP camera.json works, its depth_scale is used when none is given).
"""

from __future__ import annotations

import asyncio
import json
import os
import random
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np

from service.schemas import EstimateResponse, ModelInfo, ObjectPoints, ObjectsResponse, ReloadResponse

__all__ = ["AsyncPoseClient", "PoseClient", "PoseServiceError", "encode_request", "load_intrinsics"]

ImageInput = np.ndarray | bytes | str | os.PathLike[str]
IntrinsicsInput = np.ndarray | dict[str, Any] | str | os.PathLike[str]


class PoseServiceError(Exception):
    """A non-2xx answer: status, the API's error code and message, the request id, Retry-After."""

    def __init__(self, status: int, code: str, message: str, request_id: str | None, retry_after: float | None) -> None:
        super().__init__(f"{status} {code}: {message}")
        self.status, self.code, self.message = status, code, message
        self.request_id, self.retry_after = request_id, retry_after


def _image_bytes(image: ImageInput, kind: str) -> bytes:
    if isinstance(image, bytes):
        return image
    if isinstance(image, (str, os.PathLike)):
        return Path(image).read_bytes()
    array = np.asarray(image)
    if kind == "rgb":
        if array.ndim != 3 or array.shape[2] != 3 or array.dtype != np.uint8:
            raise ValueError(f"rgb must be (H, W, 3) uint8, got {array.shape} {array.dtype}")
        array = cv2.cvtColor(array, cv2.COLOR_RGB2BGR)
    elif array.ndim != 2 or array.dtype != np.uint16:
        raise ValueError(f"depth must be (H, W) uint16, got {array.shape} {array.dtype}")
    ok, encoded = cv2.imencode(".png", array)
    if not ok:
        raise ValueError(f"could not PNG-encode {kind}")
    return encoded.tobytes()


def load_intrinsics(intrinsics: IntrinsicsInput) -> tuple[np.ndarray, float | None]:
    """(3, 3) float64 K and the depth_scale the source names (BOP camera.json), if any."""
    if isinstance(intrinsics, (str, os.PathLike)):
        intrinsics = json.loads(Path(intrinsics).read_text())
    if isinstance(intrinsics, dict):
        scale = intrinsics.get("depth_scale")
        if "K" in intrinsics:
            K = np.asarray(intrinsics["K"], np.float64)
        elif "cam_K" in intrinsics:  # BOP scene_camera.json entry
            K = np.asarray(intrinsics["cam_K"], np.float64).reshape(3, 3)
        else:
            K = np.array([[intrinsics["fx"], 0, intrinsics["cx"]], [0, intrinsics["fy"], intrinsics["cy"]], [0, 0, 1]], np.float64)
        return K, float(scale) if scale is not None else None
    K = np.asarray(intrinsics, np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K must have shape (3, 3), got {K.shape}")
    return K, None


def encode_request(
    rgb: ImageInput,
    depth: ImageInput,
    K: IntrinsicsInput,
    depth_scale: float | None = None,
    objects: Sequence[int | str] | None = None,
    detections: Sequence[dict[str, Any]] | None = None,
    max_instances: int | None = None,
    min_confidence: float | None = None,
    refine: bool | None = None,
) -> dict[str, tuple[str | None, bytes, str]]:
    """The multipart `files=` mapping of one POST /estimate (only the parts that are given)."""
    matrix, file_scale = load_intrinsics(K)
    parts: dict[str, tuple[str | None, bytes, str]] = {
        "rgb": ("rgb.png", _image_bytes(rgb, "rgb"), "application/octet-stream"),
        "depth": ("depth.png", _image_bytes(depth, "depth"), "image/png"),
        "intrinsics": (None, json.dumps({"K": matrix.tolist()}).encode(), "application/json"),
    }
    scale = depth_scale if depth_scale is not None else file_scale
    text = {
        "depth_scale": scale,
        "objects": json.dumps(list(objects)) if objects is not None else None,
        "detections": json.dumps(list(detections)) if detections is not None else None,
        "max_instances": max_instances,
        "min_confidence": min_confidence,
        "refine": ("true" if refine else "false") if refine is not None else None,
    }
    for name, value in text.items():
        if value is not None:
            parts[name] = (None, str(value).encode(), "text/plain")
    return parts


def _raise_for_error(response: httpx.Response) -> None:
    if response.is_success:
        return
    try:
        error = response.json()["error"]
        code, message = str(error["code"]), str(error["message"])
    except (ValueError, KeyError, TypeError):
        code, message = "http_error", response.text[:200]
    retry = response.headers.get("retry-after")
    raise PoseServiceError(
        response.status_code,
        code,
        message,
        response.headers.get("x-request-id"),
        float(retry) if retry and retry.replace(".", "", 1).isdigit() else None,
    )


def retry_delay(status: int, retry_after: float | None, attempt: int, max_wait_s: float) -> float | None:
    """Seconds to wait before re-sending an answer with `status` (None: do not retry; only 503s
    are retried): its Retry-After (else 0.5 s x 2^attempt) stretched by a random 0-50 %, capped
    at `max_wait_s`. The jitter keeps clients refused together from all coming back on the same
    beat (a thundering herd)."""
    if status != 503:
        return None
    base = retry_after if retry_after is not None else 0.5 * 2**attempt
    return min(max_wait_s, base * random.uniform(1.0, 1.5))


class PoseClient:
    """Blocking client. `retries` re-sends a 503 answer after its Retry-After (capped)."""

    def __init__(
        self,
        url: str = "http://127.0.0.1:8000",
        timeout_s: float = 60.0,
        retries: int = 0,
        max_retry_wait_s: float = 5.0,
        http: httpx.Client | None = None,
    ) -> None:
        self._http = http or httpx.Client(base_url=url, timeout=timeout_s)
        self.retries, self.max_retry_wait_s = retries, max_retry_wait_s

    def __enter__(self) -> PoseClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    def _get(self, path: str, **params: Any) -> Any:
        response = self._http.get(path, params=params or None)
        _raise_for_error(response)
        return response.json()

    def estimate(
        self, rgb: ImageInput, depth: ImageInput, K: IntrinsicsInput, *, request_id: str | None = None, **options: Any
    ) -> EstimateResponse:
        """POST /estimate; options: depth_scale, objects, detections, max_instances, min_confidence, refine."""
        files = encode_request(rgb, depth, K, **options)
        headers = {"X-Request-ID": request_id} if request_id else None
        for attempt in range(self.retries + 1):
            response = self._http.post("/estimate", files=files, headers=headers)
            try:
                _raise_for_error(response)
                return EstimateResponse.model_validate(response.json())
            except PoseServiceError as exc:
                delay = retry_delay(exc.status, exc.retry_after, attempt, self.max_retry_wait_s)
                if delay is None or attempt == self.retries:
                    raise
                time.sleep(delay)
        raise AssertionError("unreachable")

    def objects(self) -> ObjectsResponse:
        return ObjectsResponse.model_validate(self._get("/v1/objects"))

    def object_points(self, ref: int | str, max_points: int = 512) -> ObjectPoints:
        return ObjectPoints.model_validate(self._get(f"/v1/objects/{ref}/points", max_points=max_points))

    def model(self) -> ModelInfo:
        return ModelInfo.model_validate(self._get("/v1/model"))

    def ready(self) -> bool:
        return self._http.get("/readyz").status_code == 200

    def wait_ready(self, timeout_s: float = 60.0, poll_s: float = 0.2) -> None:
        """Block until /readyz answers 200 (TimeoutError after `timeout_s`)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                if self.ready():
                    return
            except httpx.TransportError:
                pass
            time.sleep(poll_s)
        raise TimeoutError(f"the service was not ready within {timeout_s} s")

    def reload(self, admin_token: str | None = None) -> ReloadResponse:
        """POST /v1/reload; `admin_token` is the server's POSE_ADMIN_TOKEN (sent as a Bearer token)."""
        response = self._http.post("/v1/reload", headers=_admin_headers(admin_token))
        _raise_for_error(response)
        return ReloadResponse.model_validate(response.json())


def _admin_headers(admin_token: str | None) -> dict[str, str]:
    return {"Authorization": f"Bearer {admin_token}"} if admin_token else {}


class AsyncPoseClient:
    """The asyncio twin of `PoseClient`."""

    def __init__(
        self,
        url: str = "http://127.0.0.1:8000",
        timeout_s: float = 60.0,
        retries: int = 0,
        max_retry_wait_s: float = 5.0,
        http: httpx.AsyncClient | None = None,
    ) -> None:
        self._http = http or httpx.AsyncClient(base_url=url, timeout=timeout_s)
        self.retries, self.max_retry_wait_s = retries, max_retry_wait_s

    async def __aenter__(self) -> AsyncPoseClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        await self._http.aclose()

    async def _get(self, path: str, **params: Any) -> Any:
        response = await self._http.get(path, params=params or None)
        _raise_for_error(response)
        return response.json()

    async def estimate(
        self, rgb: ImageInput, depth: ImageInput, K: IntrinsicsInput, *, request_id: str | None = None, **options: Any
    ) -> EstimateResponse:
        files = await asyncio.to_thread(encode_request, rgb, depth, K, **options)
        headers = {"X-Request-ID": request_id} if request_id else None
        for attempt in range(self.retries + 1):
            response = await self._http.post("/estimate", files=files, headers=headers)
            try:
                _raise_for_error(response)
                return EstimateResponse.model_validate(response.json())
            except PoseServiceError as exc:
                delay = retry_delay(exc.status, exc.retry_after, attempt, self.max_retry_wait_s)
                if delay is None or attempt == self.retries:
                    raise
                await asyncio.sleep(delay)
        raise AssertionError("unreachable")

    async def objects(self) -> ObjectsResponse:
        return ObjectsResponse.model_validate(await self._get("/v1/objects"))

    async def object_points(self, ref: int | str, max_points: int = 512) -> ObjectPoints:
        return ObjectPoints.model_validate(await self._get(f"/v1/objects/{ref}/points", max_points=max_points))

    async def model(self) -> ModelInfo:
        return ModelInfo.model_validate(await self._get("/v1/model"))

    async def ready(self) -> bool:
        return (await self._http.get("/readyz")).status_code == 200

    async def reload(self, admin_token: str | None = None) -> ReloadResponse:
        """POST /v1/reload; `admin_token` is the server's POSE_ADMIN_TOKEN (sent as a Bearer token)."""
        response = await self._http.post("/v1/reload", headers=_admin_headers(admin_token))
        _raise_for_error(response)
        return ReloadResponse.model_validate(response.json())


if __name__ == "__main__":
    import sys

    from service.client_cli import main

    sys.exit(main())
