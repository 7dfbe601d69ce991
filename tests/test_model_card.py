"""The model card is generated from the manifests (store + archive) and the committed one is current."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from model_store import Corrupt, ModelStore, default_root
from training.model_card import DEFAULT_HISTORY, DEFAULT_OUT, build_card, collect_manifests, main

pytestmark = pytest.mark.unit


def test_committed_card_is_the_generated_one() -> None:
    """docs/model_card.md cannot drift: after a publish, promote or prune, regenerate it with
    `python -m training.model_card`."""
    assert DEFAULT_OUT.read_text() == build_card(default_root(), DEFAULT_HISTORY)
    assert main(["--check"]) == 0


def test_every_store_version_is_archived_with_the_same_manifest() -> None:
    """Each bundled version has a verbatim copy in docs/model_history, so pruning it from the
    store keeps its row in the card (collect_manifests refuses a copy that differs)."""
    store = ModelStore(default_root())
    archived = {p.name for p in DEFAULT_HISTORY.glob("*@*.json")}
    for name in store.list_models():
        for version in store.list_versions(name):
            assert f"{name}@{version}.json" in archived
    collect_manifests(store, DEFAULT_HISTORY)


def test_pruned_versions_keep_their_rows_and_production_is_marked(tmp_path: Path) -> None:
    """A store holding only production still yields every archived version's row, with
    production's row and per-object table marked."""
    production = ModelStore(default_root()).aliases("lmo")["production"]
    store_root = tmp_path / "store"
    shutil.copytree(default_root() / "lmo" / "versions" / str(production), store_root / "lmo" / "versions" / str(production))
    (store_root / "lmo" / "aliases.json").write_text(json.dumps({"aliases": {"production": production}, "counter": 1}))
    card = build_card(store_root, DEFAULT_HISTORY)
    archived = sorted(int(p.stem.split("@")[1]) for p in DEFAULT_HISTORY.glob("lmo@*.json"))
    for version in archived:
        assert f"lmo@{version} |" in card or f"**lmo@{version}** (production)" in card
    assert f"Production: **lmo@{production}**" in card
    assert card.count("(production)") == 1
    # Without the archive only the store's version is listed.
    alone = build_card(store_root, None)
    assert "| lmo@1 |" not in alone and f"**lmo@{production}** (production)" in alone


def test_an_edited_archive_copy_is_refused(tmp_path: Path) -> None:
    history = tmp_path / "history"
    history.mkdir()
    manifest = json.loads((DEFAULT_HISTORY / "lmo@1.json").read_text())
    manifest["metrics"]["summary"]["ADD(S)-0.1d"] = 0.99
    (history / "lmo@1.json").write_text(json.dumps(manifest))
    with pytest.raises(Corrupt):
        collect_manifests(ModelStore(tmp_path / "empty"), history)
    (history / "lmo@1.json").unlink()
    (history / "lmo-1.json").write_text("{}")
    (history / "x@1.json").write_text((DEFAULT_HISTORY / "lmo@1.json").read_text())  # name disagrees
    with pytest.raises(Corrupt):
        collect_manifests(ModelStore(tmp_path / "empty"), history)


def test_check_reports_a_stale_card_and_writing_archives_new_versions(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """`--check` changes nothing; writing the card first archives the store's versions the
    history lacks (a new publish), verbatim."""
    history = tmp_path / "history"
    shutil.copytree(DEFAULT_HISTORY, history)
    newest = max(ModelStore(default_root()).list_versions("lmo"))
    (history / f"lmo@{newest}.json").unlink()
    out = tmp_path / "card.md"
    out.write_text("# old\n")
    assert main(["--out", str(out), "--history", str(history), "--check"]) == 1
    assert "stale" in capsys.readouterr().err
    assert not (history / f"lmo@{newest}.json").exists()
    assert main(["--out", str(out), "--history", str(history)]) == 0
    assert f"archived lmo@{newest}" in capsys.readouterr().out
    assert (history / f"lmo@{newest}.json").read_bytes() == (DEFAULT_HISTORY / f"lmo@{newest}.json").read_bytes()
    assert main(["--out", str(out), "--history", str(history), "--check"]) == 0
    assert out.read_text() == DEFAULT_OUT.read_text()
