"""Property-based fuzz (Hypothesis) of POST /estimate's multipart and JSON fields and of the
object-points path, against a real server: never a 500, always the JSON error shape for a 4xx,
and the service unchanged afterwards."""

from __future__ import annotations

import json
from typing import Any
from urllib.parse import quote

import httpx
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

pytestmark = pytest.mark.server

FUZZ = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture], derandomize=True)

json_leaves = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(min_value=-(10**30), max_value=10**30),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=20),
)
json_values = st.recursive(
    json_leaves, lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=5), inner, max_size=5), max_leaves=20
)


def _dumps(value: Any) -> str:
    return json.dumps(value, allow_nan=True)


intrinsics = st.one_of(
    json_values.map(_dumps),
    st.fixed_dictionaries({k: json_leaves for k in ("fx", "fy", "cx", "cy")}).map(_dumps),
    st.fixed_dictionaries({"K": st.lists(st.lists(json_leaves, min_size=3, max_size=3), min_size=3, max_size=3)}).map(_dumps),
    st.text(max_size=50),
    st.integers(1, 60).map(lambda n: "[" * n * 100 + "]" * n * 100),
)
object_refs = st.one_of(
    st.integers(-(10**20), 10**20), st.sampled_from([1, 5, 6, 8, "ape", "can", "²", "٣", "-0", " 1 "]), st.text(max_size=30)
)
objects = st.one_of(st.lists(object_refs, max_size=30).map(_dumps), json_values.map(_dumps), st.text(max_size=40))
detections = st.one_of(
    st.lists(st.fixed_dictionaries({"object_id": object_refs, "bbox": st.lists(json_leaves, min_size=0, max_size=5)}), max_size=8).map(
        _dumps
    ),
    st.lists(
        st.fixed_dictionaries({"object_id": st.sampled_from([1, 5, 6]), "bbox": st.lists(st.floats(-1e9, 1e9), min_size=4, max_size=4)}),
        max_size=4,
    ).map(_dumps),
    json_values.map(_dumps),
)
scalars = st.one_of(
    st.text(max_size=12),
    st.integers(-(10**6), 10**6).map(str),
    st.floats(allow_nan=True).map(str),
    st.sampled_from(["true", "no", "1e999", "²"]),
)
EXTRA = {
    "intrinsics": intrinsics,
    "objects": objects,
    "detections": detections,
    "depth_scale": scalars,
    "max_instances": scalars,
    "min_confidence": scalars,
    "refine": scalars,
}


@pytest.fixture(scope="module")
def fuzzed(live_server, model_store_root):
    with live_server(model_store=model_store_root, reload_poll_s=0, warmup=False) as server:
        yield server


def _check(response: httpx.Response) -> None:
    assert response.status_code != 500 and response.status_code < 600, response.text[:300]
    if response.status_code >= 400:
        error = response.json()["error"]
        assert isinstance(error["code"], str) and isinstance(error["message"], str)


@FUZZ
@given(
    fields=st.dictionaries(st.sampled_from(sorted(EXTRA)), st.none(), max_size=4).flatmap(
        lambda keys: st.fixed_dictionaries({k: EXTRA[k] for k in keys})
    )
)
def test_fuzzed_fields_never_give_a_500(fuzzed, rendered_frames, fields):
    frame = rendered_frames[0]
    parts = {**frame.parts(objects=[1]), **{k: (None, v.encode("utf-8", "surrogatepass"), "text/plain") for k, v in fields.items()}}
    _check(httpx.post(f"{fuzzed.url}/estimate", files=parts, timeout=60))


@FUZZ
@given(body=st.binary(max_size=400), boundary=st.sampled_from(["b", "x" * 70, ""]), head=st.booleans())
def test_fuzzed_multipart_bodies_never_give_a_500(fuzzed, body, boundary, head):
    prefix = f'--{boundary}\r\nContent-Disposition: form-data; name="rgb"\r\n\r\n'.encode() if head else b""
    response = httpx.post(
        f"{fuzzed.url}/estimate",
        content=prefix + body,
        headers={"Content-Type": f"multipart/form-data; boundary={boundary}" if boundary else "multipart/form-data"},
        timeout=60,
    )
    _check(response)
    assert 400 <= response.status_code < 500


@FUZZ
@given(ref=st.text(min_size=1, max_size=60), max_points=st.one_of(st.integers(-5, 30_000).map(str), st.text(max_size=8)))
def test_fuzzed_object_paths_never_give_a_500(fuzzed, ref, max_points):
    path = f"/v1/objects/{quote(ref, safe='')}/points"
    response = httpx.get(f"{fuzzed.url}{path}", params={"max_points": max_points}, timeout=30)
    _check(response)


def test_service_unchanged_after_fuzzing(fuzzed, rendered_frames):
    """Runs after the fuzz tests of this module: the model, the admission count and a normal
    answer are as before."""
    assert httpx.get(f"{fuzzed.url}/v1/model").json()["version"] == "1"
    assert fuzzed.engine._admitted == 0 and fuzzed.engine._uploading == 0
    response = httpx.post(f"{fuzzed.url}/estimate", files=rendered_frames[0].parts(objects=[1]), timeout=60)
    assert response.status_code == 200 and response.json()["poses"], response.text[:300]
