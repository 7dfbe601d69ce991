"""The model card (`docs/model_card.md`), generated from the manifests so it cannot drift.

    python -m training.model_card [--root model_store/bundled] [--history docs/model_history]
                                  [--out docs/model_card.md | --check]

Reads every version's manifest in the store (integrity-checked by `ModelStore.read_manifest`)
plus the archived copies `<history>/<name>@<n>.json` of versions pruned from it (checked the same
way, so an edited copy is refused), and writes one page: intended use and limits, production's
per-object held-out metrics, and one table row per version (date, parent, training data and
steps, run-time settings, held-out ADD(S)-0.1d / ADD-S AUC / ms per object, calibration).
`<history>/notes.json` holds one hand-written sentence or two per version (`{"lmo@3": "..."}`).
Writing the card first archives any store version the history lacks (after a publish: `make
card`, then commit both). `--check` writes nothing and exits 1 when the card is stale.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from model_store import MANIFEST_NAME, ModelStore, default_root
from model_store.manifest import parse_manifest

REPO = Path(__file__).resolve().parents[1]
DEFAULT_HISTORY = REPO / "docs" / "model_history"
DEFAULT_OUT = REPO / "docs" / "model_card.md"
_ARCHIVE_NAME = re.compile(r"^(?P<name>[a-z0-9][a-z0-9_.-]*)@(?P<version>[0-9]+)\.json$")
_STORE_VERSION_PATH = re.compile(r"(?:^|/)(?P<name>[a-z0-9][a-z0-9_.-]*)/versions/(?P<version>[0-9]+)/?$")

INTENDED_USE = """\
## Intended use and limits

- **Task**: 6D pose (R, t in mm, model -> camera) of the 8 LM-O objects (ape, can, cat, driller,
  duck, eggbox, glue, holepuncher) in 640x480 RGB-D frames, with a calibrated confidence in [0, 1].
- **Input it was trained and calibrated for**: a detection box per object (`detections`); the
  networks were trained on crops of 0.75 x the object's diameter. Without boxes (since lmo@13) each
  object is searched in crops around geometric proposals (`docs/detection_free.md`): weaker than
  with boxes, most for neutral-coloured objects (production's `none` table below).
- **Training data**: synthetic frames rendered by `training/synth` from the LM-O object models
  (licences: `NOTICE`); no real image was used for training. Real sensors add noise and missing
  depth the renders only approximate: check the confidence on your own frames before relying on it.
- **Metrics**: measured on a held-out synthetic split (`--seed 1000`, 40 frames, 233 instances
  with visib_fract >= 0.1) never used for training or calibration, with the ground-truth visible
  box as the detection prior. ADD(S)-0.1d is the share of instances whose average (symmetric:
  closest-point) model-point distance is below 0.1 x the object's diameter. ms/object is the
  publish-time evaluation on a shared 2-core CPU; `docs/benchmarks.md` has controlled timings.
- **Confidence**: a logistic model on registration evidence, fitted on the calibration split
  (`--seed 2000`) with absent-object poses as negatives (since lmo@4); since lmo@13 also on
  appearance (colour and normal agreement), fitted on true, jittered, confused and background
  boxes and box-free requests over two renderers (seeds 2000, 2001), and checked on real frames
  with no LM-O object (`data/real_ycbv`); since lmo@15 also on the outline. `threshold` is the
  operating point of the reported `confidence`. Since lmo@15 the confidence the calibration's poses
  were chosen by is kept as the section's `ranking`: it ranks candidates and drives fallback crops
  and the proposal search (with its own threshold), so recalibrating does not change the poses.
"""


def _check_archived(path: Path) -> dict[str, Any]:
    """An archived manifest, with its digest and name/version checked against the file name."""
    match = _ARCHIVE_NAME.match(path.name)
    if match is None:
        raise ValueError(f"{path}: archived manifests are named <model>@<version>.json")
    name, version = match["name"], int(match["version"])
    return parse_manifest(path.read_bytes(), f"{name}@{version}", name, version)


def collect_manifests(store: ModelStore, history: Path | None) -> dict[str, dict[int, dict[str, Any]]]:
    """name -> version -> manifest, from the archive first and the store over it.

    A version both archived and in the store must be the same manifest (the same digest): the
    store is the truth, and an archive that disagrees is stale.
    """
    found: dict[str, dict[int, dict[str, Any]]] = {}
    if history is not None and history.is_dir():
        for path in sorted(history.glob("*@*.json")):
            manifest = _check_archived(path)
            found.setdefault(manifest["name"], {})[int(manifest["version"])] = manifest
    for name in store.list_models():
        for version in store.list_versions(name):
            manifest = store.read_manifest(f"{name}@{version}")
            old = found.get(name, {}).get(version)
            if old is not None and old["manifest_sha256"] != manifest["manifest_sha256"]:
                raise ValueError(f"{name}@{version}: the archived manifest differs from the store's; re-copy it")
            found.setdefault(name, {})[version] = manifest
    return found


def _fmt(value: float | None, digits: int) -> str:
    return "" if value is None else f"{value:,.{digits}f}"


def _parent(manifest: dict[str, Any], earlier: dict[int, dict[str, Any]]) -> str:
    """Where the networks came from: byte-identical to an earlier version, republished from one,
    warm-started from one (or from a run directory), or trained from scratch."""
    files = manifest.get("files", {})
    digest = files.get("scene_net.safetensors", {}).get("sha256")
    for version in sorted(earlier):
        if earlier[version].get("files", {}).get("scene_net.safetensors", {}).get("sha256") == digest:
            return f"networks of {manifest['name']}@{version}"
    training = manifest.get("training", {})
    if training.get("republished_from"):
        return f"networks of {training['republished_from']}"
    init = (manifest.get("config", {}).get("model", {}) or {}).get("init_from")
    if not init:
        return "from scratch"
    match = _STORE_VERSION_PATH.search(str(init))
    if match:
        return f"fine-tuned from {match['name']}@{match['version']}"
    # A run directory: name the first version published from it.
    for version in sorted(earlier):
        if earlier[version].get("training", {}).get("run_dir") == init:
            return f"fine-tuned from {manifest['name']}@{version}"
    return f"fine-tuned from `{init}`"


def _settings(estimator: dict[str, Any], preprocess: dict[str, Any]) -> str:
    """The manifest's run-time settings, short: `top-8, 3000 it, compatible, fallback; full crops,
    kept depth`. Manifests older than a preprocessing key are served as they were measured
    (sampled crops, smoothed depth: `fcgf6d.bundle`)."""
    parts = []
    if "matching_top_k" in estimator:
        parts.append(f"top-{estimator['matching_top_k']}")
    if "ransac_iterations" in estimator:
        parts.append(f"{estimator['ransac_iterations']} it")
    if "hypotheses" in estimator:
        parts.append(f"{estimator['hypotheses']} verified")
    if "sampling" in estimator:
        parts.append(str(estimator["sampling"]))
    parts += [key for key in ("recentre", "fallback", "refine") if estimator.get(key)]
    known = {"matching_top_k", "ransac_iterations", "hypotheses", "sampling", "recentre", "fallback", "refine"}
    parts += [f"{key}={estimator[key]}" for key in sorted(estimator) if key not in known]
    crops = preprocess.get("crop_resolution", "sampled")
    depth = preprocess.get("measured_depth", "smoothed")
    return ", ".join(parts) + f"; {crops} crops, {depth} depth"


def _version_row(manifest: dict[str, Any], earlier: dict[int, dict[str, Any]], aliases: dict[int, list[str]]) -> str:
    version = int(manifest["version"])
    config = manifest.get("config", {})
    training = manifest.get("training", {})
    summary = manifest.get("metrics", {}).get("summary", {})
    calibration = manifest.get("confidence", {}).get("calibration", {})
    label = f"{manifest['name']}@{version}"
    if aliases.get(version):
        label = f"**{label}** ({', '.join(aliases[version])})"
    train_dir = config.get("data", {}).get("train_dir", "?")
    data = ", ".join(f"`{d}`" for d in (train_dir if isinstance(train_dir, list) else [train_dir]))
    jitter = config.get("augment", {}).get("crop_jitter")
    if jitter:
        data += f", crop jitter {jitter}"
    calib = _calibration(calibration)
    by_prior = manifest.get("metrics", {}).get("by_prior", {})
    add = _fmt(summary.get("ADD(S)-0.1d"), 3)
    if len(by_prior) > 1:  # each prior's held-out score, e.g. "0.92 (gt) / 0.85 (none)"
        add = " / ".join(f"{_fmt(m['summary'].get('ADD(S)-0.1d'), 3)} ({p})" for p, m in by_prior.items())
    cells = [
        label,
        str(manifest.get("created_at", ""))[:10],
        _parent(manifest, earlier),
        data,
        f"{training.get('steps', '')}",
        _settings(manifest.get("estimator", {}), manifest.get("preprocess", {})),
        add,
        _fmt(summary.get("ADD-S AUC"), 1),
        _fmt(summary.get("ms/object"), 0),
        calib,
    ]
    return "| " + " | ".join(cells) + " |"


def _calibration(calibration: dict[str, Any]) -> str:
    """One cell: what the confidence was fitted on and how it scored (both report formats)."""
    if "fit" in calibration:  # training.calibrate's report
        fit, held = calibration["fit"], calibration.get("held_out", {})
        text = f"{fit.get('samples', '?')} poses ({fit.get('right', '?')} right) on {len(calibration.get('splits', []))} splits"
        if held:
            text += f"; held-out AUC {_fmt(held.get('roc_auc'), 3)}, recall {_fmt(held.get('recall'), 3)}"
        real = calibration.get("real_negatives")
        if real:
            random = real.get("random_boxes")  # in reports written after lmo@15
            text += (
                f"; real negatives >= threshold: {real['decoy_boxes']['confident']}/{real['decoy_boxes']['answers']} decoy boxes, "
                + (f"{random['confident']}/{random['answers']} random boxes, " if random else "")
                + f"{real['no_boxes']['confident']}/{real['no_boxes']['answers']} without boxes"
            )
        return text
    text = f"{calibration.get('samples', '?')} poses ({calibration.get('positives', '?')} right"
    if calibration.get("absent_object_negatives"):
        text += f", {calibration['absent_object_negatives']} absent"
    return text + f"), AUC {_fmt(calibration.get('roc_auc'), 3)}"


def _per_object(metrics: dict[str, Any], prior: str | None = None) -> list[str]:
    """The per-object table of a manifest's `metrics` (or one of its `splits`), for `prior`."""
    rows = metrics.get("by_prior", {}).get(prior, {}).get("per_object", []) if prior else metrics.get("per_object", [])
    lines = [
        "| object | instances | ADD(S)-0.1d | ADD-S AUC | median rotation error (deg) | median translation error (mm) |",
        "|---|---|---|---|---|---|",
    ]
    for row in rows:
        lines.append(
            f"| {row['object']} | {int(row['instances'])} | {_fmt(row.get('ADD(S)-0.1d'), 3)} | "
            f"{_fmt(row.get('ADD-S AUC'), 1)} | {_fmt(row.get('RRE deg (median)'), 1)} | {_fmt(row.get('RTE mm (median)'), 1)} |"
        )
    return lines


def _split_tables(splits: dict[str, Any]) -> list[str]:
    """Per-object tables of the further held-out splits (`training.publish --split-metrics`)."""
    lines: list[str] = []
    for split_name, metrics in splits.items():
        for prior in metrics.get("by_prior", {}):
            lines += [
                f"Held-out split `{split_name}` (`{metrics.get('split', '?')}`), prior `{prior}`:",
                "",
                *_per_object(metrics, prior),
                "",
            ]
    return lines


def render_card(
    manifests: dict[str, dict[int, dict[str, Any]]],
    aliases: dict[str, dict[str, int]],
    notes: dict[str, str],
    intended_use: str = INTENDED_USE,
    generated: str = (
        "`python -m training.model_card` from the manifests in model_store/bundled\n"
        "     and docs/model_history; do not edit by hand (tests/test_model_card.py checks it)"
    ),
) -> str:
    """The card's Markdown. `aliases`: name -> alias -> version (the store's, e.g. production).
    `intended_use` and `generated` (where it comes from) describe the bundled LM-O card by default."""
    lines = [
        "# Model card",
        "",
        f"<!-- Generated by {generated}. -->",
        "",
        intended_use,
    ]
    for name in sorted(manifests):
        versions = manifests[name]
        by_version: dict[int, list[str]] = {}
        for alias, version in sorted(aliases.get(name, {}).items()):
            by_version.setdefault(version, []).append(alias)
        production = aliases.get(name, {}).get("production")
        lines += [f"## `{name}`", ""]
        if production is not None and production in versions:
            manifest = versions[production]
            network = manifest.get("network", {})
            preprocess = manifest.get("preprocess", {})
            calibration = manifest.get("confidence", {}).get("calibration", {})
            lines += [
                f"Production: **{name}@{production}** ({network.get('arch', '?')}, {network.get('out_channels', '?')}-d "
                f"features, {preprocess.get('voxel_mm', '?')} mm voxels, RGB {'on' if preprocess.get('use_rgb') else 'off'}; "
                f"confidence threshold {manifest.get('confidence', {}).get('threshold', '?')}, calibrated on "
                f"`{calibration.get('split') or ', '.join(calibration.get('splits', [])) or '?'}`). Held-out metrics per object"
                + (
                    ":"
                    if "by_prior" not in manifest.get("metrics", {})
                    else ", with the true visible boxes (`gt`) and without boxes (`none`):"
                ),
                "",
                *(
                    [
                        line
                        for prior in manifest["metrics"]["by_prior"]
                        for line in [f"Prior `{prior}`:", "", *_per_object(manifest["metrics"], prior), ""]
                    ]
                    if "by_prior" in manifest.get("metrics", {})
                    else [*_per_object(manifest.get("metrics", {})), ""]
                ),
                *_split_tables(manifest.get("metrics", {}).get("splits", {})),
                f"Reproduce: `{manifest.get('training', {}).get('command', '')}` then `{manifest.get('command', '')}` "
                "(`docs/training.md` explains the recipe).",
                "",
            ]
        lines += [
            "### Versions",
            "",
            "| version | date | networks | training data | steps | run-time settings | ADD(S)-0.1d | ADD-S AUC | ms/object | calibration |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        for version in sorted(versions):
            earlier = {v: m for v, m in versions.items() if v < version}
            lines.append(_version_row(versions[version], earlier, by_version))
        lines += ["", "### Notes", ""]
        for version in sorted(versions):
            note = notes.get(f"{name}@{version}")
            if note:
                lines.append(f"- **{name}@{version}**: {note}")
        lines.append("")
    return "\n".join(lines)


def archive_new_versions(store: ModelStore, history: Path) -> list[str]:
    """Copy each store version's manifest that `history` lacks into it, verbatim; return the refs.
    (The archive keeps a version's row in the card after it is pruned from the store.)"""
    history.mkdir(parents=True, exist_ok=True)
    added = []
    for name in store.list_models():
        for version in store.list_versions(name):
            target = history / f"{name}@{version}.json"
            if not target.exists():
                store.read_manifest(f"{name}@{version}")  # integrity first: never archive a damaged manifest
                target.write_bytes((store.resolve(f"{name}@{version}").path / MANIFEST_NAME).read_bytes())
                added.append(f"{name}@{version}")
    return added


def build_card(root: Path, history: Path | None, **text: str) -> str:
    """The card for the store at `root` plus the archive `history` (see the module docstring);
    `text`: `render_card`'s intended_use and generated."""
    store = ModelStore(root)
    manifests = collect_manifests(store, history)
    aliases = {name: store.aliases(name) for name in store.list_models()}
    notes_path = history / "notes.json" if history is not None else None
    notes = json.loads(notes_path.read_text()) if notes_path is not None and notes_path.is_file() else {}
    return render_card(manifests, aliases, notes, **text)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m training.model_card", description=__doc__.split("\n\n")[0])
    parser.add_argument("--root", type=Path, default=None, help="model store (default: $POSE_MODEL_STORE or the bundled one)")
    parser.add_argument("--history", type=Path, default=DEFAULT_HISTORY, help="archived manifests <name>@<n>.json")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    parser.add_argument("--check", action="store_true", help="exit 1 if --out differs from the generated card")
    args = parser.parse_args(argv)
    root = args.root if args.root is not None else default_root()
    if not args.check:
        for ref in archive_new_versions(ModelStore(root), args.history):
            print(f"archived {ref} in {args.history}")
    card = build_card(Path(root), args.history)
    if args.check:
        current = args.out.read_text() if args.out.is_file() else ""
        if current != card:
            print(f"{args.out} is stale: run `python -m training.model_card`", file=sys.stderr)
            return 1
        return 0
    args.out.write_text(card)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
