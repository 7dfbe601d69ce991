"""Publish trained networks to the model store, with the object-feature cache and the manifest.

    python -m training.publish --run runs/demo --models data/lmo/models --name lmo --names data/lmo/names.json \\
        [--calib-split data/synth_lmo_calib] [--eval-split data/synth_lmo_test] [--promote production]
    python -m training.publish --from-version lmo@6 --models ... --estimator '{...}' ...

`--from-version` republishes a published version's networks (the same weights and preprocessing)
as a new version, e.g. with other run-time estimator settings and a confidence recalibrated for
them.

The object network runs here, once per object, so that the service needs only the scene network
at run time. With --calib-split the confidence is calibrated (a logistic model on registration
evidence, fitted to predict ADD(S) < 0.1 d); with --eval-split the evaluation table goes into the
manifest.

Object names: `--names FILE` (JSON `{"1": "ape"}`), else the `name` fields of the models folder's
models_info.json, else `obj_<id:06d>`; `--from-version` keeps the source version's names for its objects
(the same id and diameter).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import json
import shlex
import subprocess
import sys
from pathlib import Path
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

from fcgf6d.bundle import (
    FORMAT_VERSION,
    ObjectEntry,
    PreprocessConfig,
    bundle_files,
    load_bundle,
    manifest_preprocess,
)
from fcgf6d.estimator_config import changed_settings, parse_estimator_settings
from fcgf6d.features import compute_features
from fcgf6d.geometry import sample_indices, voxelize
from fcgf6d.nets import UNetConfig
from fcgf6d.objects import ObjectModel, sample_surface
from fcgf6d.registration import ConfidenceModel
from model_store import ModelStore

__all__ = ["build_object_cache", "code_revision", "publish_networks", "publish_run", "held_out_metrics", "publish_version", "read_names"]

POOL_POINTS = 20_000


def read_names(path: str | Path) -> dict[int, str]:
    """Object names from a JSON object `{"1": "alphabet_soup", "16": "mustard"}`.

    Raises:
        ValueError: unreadable, not an object, a key that is not a positive integer, or an empty name.
    """
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path}: cannot read the names file ({exc})") from None
    if not isinstance(data, dict):
        raise ValueError(f'{path}: must be a JSON object {{"1": "name", ...}}, got {type(data).__name__}')
    names = {}
    for key, value in data.items():
        if not str(key).isdigit() or int(key) < 1:
            raise ValueError(f"{path}: key {key!r} is not an object id (a positive integer)")
        if not isinstance(value, str) or not value.strip():
            raise ValueError(f"{path}: object {key} has no name (got {value!r})")
        names[int(key)] = value.strip()
    return names


def build_object_cache(
    object_net: torch.nn.Module,
    catalogue: list[ObjectModel],
    preprocess: PreprocessConfig,
    device: torch.device | str = "cpu",
    seed: int = 0,
) -> list[ObjectEntry]:
    """Sample each object's surface, voxelise at Q and run the object network once per object.

    The sampling is the one training uses: V_O points drawn from a dense surface pool, then one
    representative per voxel.
    """
    rng = np.random.default_rng(seed)
    entries = []
    object_net.eval()
    for obj in catalogue:
        pool_points, pool_colors, pool_normals = sample_surface(obj, POOL_POINTS, rng)
        chosen = sample_indices(len(pool_points), preprocess.object_points, rng)
        points, colors, normals = pool_points[chosen], pool_colors[chosen], pool_normals[chosen]
        vox = voxelize(points, preprocess.voxel_mm, mode="random", rng=rng)
        rep = vox.representative
        feats_in = colors[rep] if preprocess.use_rgb else np.ones((len(rep), 1), np.float32)
        with torch.inference_mode():
            (features,) = compute_features(object_net, [vox.coords], [feats_in.astype(np.float32)], device, autocast=False)
        entries.append(
            ObjectEntry(
                id=obj.id,
                name=obj.name,
                diameter_mm=float(obj.diameter_mm),
                symmetric=bool(obj.symmetric),
                points_mm=torch.from_numpy(points[rep].astype(np.float32)),
                colors=torch.from_numpy(colors[rep].astype(np.float32)),
                normals=torch.from_numpy(normals[rep].astype(np.float32)),
                features=(
                    torch.nn.functional.normalize(features.float(), dim=1) if preprocess.normalize_features else features.float()
                ).cpu(),
                symmetries_discrete=np.asarray(obj.symmetries_discrete, np.float64).reshape(-1, 4, 4),
            )
        )
    return entries


def held_out_metrics(bundle: Any, split: str | Path, priors: tuple[str, ...], max_frames: int | None = None) -> dict[str, Any]:
    """The manifest's `metrics`: the held-out evaluation for each prior; the first is the summary."""
    from training.evaluate import evaluate_bundle

    by_prior = {}
    for p in priors:
        report = evaluate_bundle(bundle, split, None, prior=p, max_frames=max_frames, progress=True)  # type: ignore[arg-type]
        by_prior[p] = {"summary": report.summary, "per_object": report.rows}
    first = next(iter(by_prior))
    return {"split": str(split), "prior": first, **by_prior[first], "by_prior": by_prior}


def _json_safe(value: Any) -> Any:
    """The manifest is strict JSON: non-finite floats (a median of nothing) become null."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    return value


def code_revision() -> str:
    """The git commit of this checkout (with '+dirty' when it has uncommitted changes)."""
    try:
        root = Path(__file__).resolve().parents[1]
        rev = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, check=True).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"], cwd=root, capture_output=True, text=True
        ).stdout.strip()
        return rev + ("+dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def publish_networks(
    store: ModelStore,
    name: str,
    scene_net: torch.nn.Module,
    object_net: torch.nn.Module,
    network: UNetConfig,
    preprocess: PreprocessConfig,
    catalogue: list[ObjectModel],
    train_config: dict[str, Any],
    seed: int = 0,
    calib_split: str | Path | None = None,
    eval_split: str | Path | None = None,
    prior: str = "none",
    max_frames: int | None = None,
    promote: str | None = None,
    command: str | None = None,
    extra: dict[str, Any] | None = None,
    estimator: dict[str, Any] | None = None,
    confidence: dict[str, Any] | None = None,
    eval_priors: tuple[str, ...] | None = None,
    probes: int = 3,
    metrics: dict[str, Any] | None = None,
    split_metrics: Mapping[str, str | Path] | None = None,
) -> int:
    """Compute the object cache, optionally calibrate and evaluate, and publish a new version.

    confidence: a ready `confidence` section (`python -m training.calibrate --json`) instead of
        calibrating on `calib_split`. eval_priors: the priors the held-out metrics are measured
        with (default: `prior`); the first one's are `metrics.summary`, all of them `metrics.by_prior`.
    probes: probe poses stored with the version (`fcgf6d.probes`; the service's warm-up must
        reproduce them); 0 for none.
    metrics: ready held-out metrics (`held_out_metrics`, measured on these networks and
        confidence) instead of evaluating on `eval_split`.
    split_metrics: more held-out splits by name (e.g. {"free": ..., "sensor": ...}: objects in
        any orientation, the sensor model of `training/configs/synth_sensor_real.json`), each
        evaluated with the same priors into `metrics.splits[name]`; `eval_split` is the
        "upright" one. Needs `eval_split`.
    """
    if split_metrics and not eval_split:
        raise ValueError("split_metrics needs eval_split (the upright held-out split its metrics sit beside)")
    objects = build_object_cache(object_net, catalogue, preprocess, seed=seed)
    files = bundle_files(scene_net, object_net, objects)
    manifest: dict[str, Any] = {
        "checkpoint_format": FORMAT_VERSION,
        "config": train_config,
        "network": network.model_dump(mode="json"),
        "preprocess": preprocess.model_dump(mode="json"),
        "seed": seed,
        "command": command or " ".join(shlex.quote(a) for a in sys.argv),
        "code_revision": code_revision(),
        "metrics": {},
        # Run-time estimator settings tuned for this checkpoint: only those that differ from
        # EstimatorConfig's defaults (validated now, applied unless the service overrides them).
        "estimator": changed_settings(estimator or {}),
        **(extra or {}),
    }
    if confidence is not None:
        # Refuse a malformed section before any work.
        for part in (confidence, confidence.get("ranking") or {"model": confidence["model"]}):
            ConfidenceModel.model_validate(part["model"])
        manifest["confidence"] = confidence
    if calib_split or eval_split or probes:
        from safetensors.torch import load as load_safetensors

        bundle = load_bundle(
            {**manifest, "name": name, "version": "candidate"},
            load_safetensors(files["scene_net.safetensors"]),
            load_safetensors(files["objects.safetensors"]),
            json.loads(files["objects.json"]),
            "cpu",
        )
        if calib_split:
            from training.calibrate import calibrate

            manifest["confidence"] = calibrate(bundle, [calib_split], seed=seed, max_frames=max_frames)
        bundle.manifest["confidence"] = manifest.get("confidence")
        if eval_split:
            manifest["metrics"] = held_out_metrics(bundle, eval_split, eval_priors or (prior,), max_frames)
            manifest["metrics"]["splits"] = {
                split_name: held_out_metrics(bundle, path, eval_priors or (prior,), max_frames)
                for split_name, path in (split_metrics or {}).items()
            }
        if probes:
            from fcgf6d.probes import probe_files
            from training.probes import PROBE_SEED, choose_probes, min_agreeing

            chosen = choose_probes(bundle, catalogue, probes)
            if chosen:
                files.update(probe_files(chosen, min_agreeing(len(chosen))))
            manifest["probes"] = {"count": len(chosen), "seed": PROBE_SEED, "min_agreeing": min_agreeing(len(chosen)) if chosen else 0}
            print(
                f"probes: {len(chosen)} ({', '.join(bundle.objects[p.object_id].name for p in chosen) or 'none posed right'})",
                file=sys.stderr,
            )
    if metrics is not None:
        manifest["metrics"] = metrics
    version = store.publish(name, files, _json_safe(manifest))
    if promote:
        store.promote(name, version, promote)
    return version


def publish_run(
    run_dir: str | Path,
    models_dir: str | Path,
    store: ModelStore,
    name: str,
    train_command: str | None = None,
    names: Mapping[int, str] | None = None,
    **kwargs: Any,
) -> int:
    """Publish the networks of a training run folder (`python -m training.train --run-dir`).
    `names` (id -> name) over the models_info.json `name` fields (else `obj_<id:06d>`)."""
    from fcgf6d.objects import load_catalogue
    from training.checkpoint import load_run

    run = Path(run_dir)
    cfg, model = load_run(run)
    scene_net, object_net = model.scene_net, model.object_net
    d = cfg.data
    preprocess = PreprocessConfig(
        voxel_mm=d.voxel_mm,
        scene_points=d.scene_points,
        object_points=d.object_points,
        use_rgb=d.use_rgb,
        normalize_features=cfg.model.normalize_features,
        crop_factor=d.crop_factor if d.crop else None,
    )
    catalogue = load_catalogue(models_dir, names=names, object_ids=d.object_ids)
    log = run / "train_log.jsonl"
    records = [json.loads(line) for line in log.read_text().splitlines() if line.strip()] if log.exists() else []
    val = [r for r in records if r.get("kind") == "val"]
    training = {
        "run_dir": str(run),
        "command": train_command,
        "steps": max((int(r.get("step", 0)) for r in records), default=None),
        "last_validation": val[-1] if val else None,
    }
    return publish_networks(
        store,
        name,
        scene_net,
        object_net,
        cfg.model.net,
        preprocess,
        catalogue,
        train_config=cfg.model_dump(mode="json"),
        seed=cfg.seed,
        extra={"training": training},
        **kwargs,
    )


def publish_version(
    source: ModelStore,
    ref: str,
    models_dir: str | Path,
    store: ModelStore,
    name: str,
    carry_metrics: bool = False,
    names: Mapping[int, str] | None = None,
    **kwargs: Any,
) -> int:
    """Republish the networks of version `ref` of `source` (verified first) as a new version of
    `name` in `store`: the same weights, training config and preprocessing (legacy manifests
    read as `load_bundle` serves them), with the manifest's `training` record carried over plus
    `republished_from`. The object cache is recomputed with the same seed; objects of the source
    version (same id and diameter) keep its names unless `names` gives others.

    carry_metrics: keep the source's held-out metrics, confidence section and estimator
        settings instead of measuring them again (e.g. to add probe poses): refused with other
        estimator settings, a confidence or a split to calibrate or evaluate on.

    Raises:
        model_store.ModelStoreError: `ref` does not resolve or fails verification.
        ValueError: the weights do not fit the manifest's network; `carry_metrics` with
            settings that would change what the metrics measured.
    """
    from fcgf6d.nets import FeaturePair
    from fcgf6d.objects import load_catalogue
    from training.checkpoint import load_networks
    from training.config import TrainConfig

    resolved = source.resolve(ref)
    manifest = source.verify(resolved)  # versions are immutable: the files checked are the files read
    cfg = TrainConfig.model_validate(manifest["config"])
    model = FeaturePair(cfg.model.net, cfg.model.shared_weights)
    load_networks(model, resolved.path, "cpu")
    model.eval()
    # The source's names go with its objects: an id of another models folder is another object
    # (told apart by its diameter), which takes its own name.
    before = {int(o["id"]): o for o in source.read_json(resolved, "objects.json", verify=False)}
    catalogue = load_catalogue(models_dir, names=names, object_ids=cfg.data.object_ids)
    kept = {
        o.id: str(before[o.id]["name"])
        for o in catalogue
        if o.id in before and abs(float(before[o.id]["diameter_mm"]) - o.diameter_mm) <= 1e-3 * o.diameter_mm and o.id not in (names or {})
    }
    catalogue = [dataclasses.replace(o, name=kept[o.id]) if o.id in kept else o for o in catalogue]
    training = {**(manifest.get("training") or {}), "republished_from": f"{manifest['name']}@{manifest['version']}"}
    if carry_metrics:
        changed = [k for k in ("calib_split", "eval_split", "split_metrics", "confidence", "metrics") if kwargs.get(k)]
        if kwargs.get("estimator") not in (None, {}, manifest.get("estimator") or {}):
            changed.append("estimator")
        if changed:
            raise ValueError(f"carry_metrics keeps {ref}'s metrics, confidence and settings; {changed} would change them")
        carried = {
            "estimator": manifest.get("estimator") or {},
            "confidence": manifest.get("confidence"),
            "metrics": manifest.get("metrics") or {},
        }
        kwargs = {**kwargs, **carried}
    return publish_networks(
        store,
        name,
        model.scene_net,
        model.object_net,
        cfg.model.net,
        manifest_preprocess(manifest),
        catalogue,
        train_config=manifest["config"],
        seed=int(manifest.get("seed", cfg.seed)),
        extra={"training": training},
        **kwargs,
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m training.publish", description=__doc__.split("\n")[0])
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--run", help="training run folder")
    source.add_argument("--from-version", metavar="NAME@REF", help="republish this version's networks (same weights) from --store")
    parser.add_argument("--models", required=True, help="BOP models folder of the catalogue")
    parser.add_argument("--name", default="lmo", help="model name in the store")
    parser.add_argument("--store", default=None, help="model store root (default: the bundled store)")
    parser.add_argument("--names", type=Path, default=None, help='object names, JSON {"1": "mustard"} (default: models_info.json names)')
    parser.add_argument("--calib-split", default=None, help="BOP split to calibrate the confidence on")
    parser.add_argument("--eval-split", default=None, help="held-out BOP split whose metrics go into the manifest")
    parser.add_argument("--prior", choices=["none", "gt"], default="none", help="detection prior of the held-out metrics")
    parser.add_argument(
        "--split-metrics",
        action="append",
        default=[],
        metavar="NAME=SPLIT",
        help="another held-out split evaluated beside --eval-split, e.g. free=runs/lmo_heldout_free (repeatable)",
    )
    parser.add_argument(
        "--eval-prior",
        choices=["none", "gt"],
        nargs="+",
        default=None,
        help="priors of the held-out metrics (default: --prior); the first is the summary",
    )
    parser.add_argument("--confidence", default=None, help="a confidence section from python -m training.calibrate --json")
    parser.add_argument("--max-frames", type=int, default=None)
    parser.add_argument("--promote", default=None, help="alias to point at the new version")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument("--train-command", default=None, help="the command that trained the run (recorded in the manifest)")
    parser.add_argument("--estimator", default="{}", help="tuned estimator settings, JSON, e.g. '{\"matching_top_k\": 8}'")
    parser.add_argument("--probes", type=int, default=3, help="probe poses the service's warm-up must reproduce (0: none)")
    parser.add_argument(
        "--carry-metrics",
        action="store_true",
        help="with --from-version: keep its metrics, confidence and estimator settings (same networks, same answers)",
    )
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    from model_store import default_root

    store = ModelStore(args.store or default_root())
    try:
        estimator = parse_estimator_settings(args.estimator)
    except ValueError as exc:  # say which setting, before any work
        parser.error(f"--estimator: {exc}")
    try:
        names = read_names(args.names) if args.names else None
    except ValueError as exc:
        parser.error(f"--names: {exc}")
    split_metrics: dict[str, str] = {}
    for item in args.split_metrics:
        split_name, sep, path = item.partition("=")
        if not (sep and split_name and path) or split_name in split_metrics:
            parser.error(f"--split-metrics: expected NAME=SPLIT with a new NAME, got {item!r}")
        split_metrics[split_name] = path
    if split_metrics and not args.eval_split:
        parser.error("--split-metrics goes with --eval-split")
    common: dict[str, Any] = dict(
        names=names,
        split_metrics=split_metrics or None,
        calib_split=args.calib_split,
        eval_split=args.eval_split,
        prior=args.prior,
        max_frames=args.max_frames,
        promote=args.promote,
        estimator=estimator,
        eval_priors=tuple(args.eval_prior) if args.eval_prior else None,
        confidence=json.loads(Path(args.confidence).read_text()) if args.confidence else None,
        probes=args.probes,
        command="python -m training.publish " + shlex.join(sys.argv[1:] if argv is None else argv),
    )
    if args.run:
        if args.carry_metrics:
            parser.error("--carry-metrics goes with --from-version")
        version = publish_run(args.run, args.models, store, args.name, train_command=args.train_command, **common)
    else:
        if args.train_command:
            parser.error("--train-command goes with --run; --from-version carries the source's record over")
        from model_store.errors import ModelStoreError

        try:  # a usage error before any work; publish_version verifies the files
            store.resolve(args.from_version)
        except ModelStoreError as exc:
            parser.error(f"--from-version: {exc}")
        try:
            version = publish_version(store, args.from_version, args.models, store, args.name, carry_metrics=args.carry_metrics, **common)
        except ValueError as exc:
            parser.error(str(exc))
    manifest = store.read_manifest(f"{args.name}@{version}")
    print(f"published {args.name}@{version} to {store.root}" + (f", promoted to {args.promote}" if args.promote else ""))
    if manifest.get("metrics"):
        print(json.dumps(manifest["metrics"].get("summary"), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
