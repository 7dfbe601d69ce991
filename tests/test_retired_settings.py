"""Retired estimator settings and crop resolutions: a manifest that gives the value meaning "off"
still loads, one that asks for the retired behaviour is refused by name (docs/estimator_settings.md)."""

from __future__ import annotations

import json
from typing import Any

import pytest

from fcgf6d.bundle import manifest_preprocess
from fcgf6d.estimator_config import RETIRED_SETTINGS, EstimatorConfig, changed_settings, parse_estimator_settings

pytestmark = pytest.mark.unit


def _production_manifest() -> dict[str, Any]:
    """The bundled store's production LM-O manifest, whatever version it is."""
    from model_store import ModelStore, default_root

    return json.loads((ModelStore(default_root()).resolve("lmo@production").path / "manifest.json").read_text())


@pytest.mark.parametrize("name", sorted(RETIRED_SETTINGS))
def test_a_retired_setting_at_its_off_value_loads_and_is_dropped(name: str) -> None:
    cfg = EstimatorConfig.model_validate({name: RETIRED_SETTINGS[name], "hypotheses": 4})
    assert cfg.hypotheses == 4 and name not in cfg.model_dump()
    assert changed_settings({name: RETIRED_SETTINGS[name]}) == {}


@pytest.mark.parametrize(("name", "value"), [("recentre", True), ("recentre_min_shift", 0.1), ("proposal_recentre", True)])
def test_a_retired_setting_asked_for_is_refused_by_name(name: str, value: object) -> None:
    with pytest.raises(ValueError, match=f"retired estimator settings.*{name}"):
        EstimatorConfig.model_validate({name: value})
    with pytest.raises(ValueError, match=name):
        parse_estimator_settings(json.dumps({name: value}))


def test_an_unknown_setting_is_still_refused() -> None:
    with pytest.raises(ValueError, match="recentered"):
        EstimatorConfig.model_validate({"recentered": False})


def test_sampled_crop_manifests_are_refused_and_full_ones_load() -> None:
    """The bundled manifest loads; the same preprocessing without `crop_resolution` (as manifests
    before it were written, measured on sampled crops) is refused, naming the retired crops;
    whole-scene checkpoints (no crop_factor) never cut crops and load."""
    manifest = _production_manifest()
    assert manifest_preprocess(manifest).crop_resolution == "full"
    older = {**manifest, "preprocess": {k: v for k, v in manifest["preprocess"].items() if k != "crop_resolution"}}
    with pytest.raises(ValueError, match="'sampled' detection crops, retired"):
        manifest_preprocess(older)
    with pytest.raises(ValueError, match="sampled"):
        manifest_preprocess({**manifest, "preprocess": {**manifest["preprocess"], "crop_resolution": "sampled"}})
    whole = {**older, "preprocess": {**older["preprocess"], "crop_factor": None}}
    assert manifest_preprocess(whole).crop_factor is None
