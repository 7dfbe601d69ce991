"""The stages of `python -m training.onboard` and the budgets that size them.

Each stage is a function `(Job) -> dict` that reads what earlier stages left under `job.work`
and returns what it made (recorded in the stage record, so `--resume` skips it). They reuse the
project's pieces: the renderer (`training.synth`), `training.samples`, the trainer,
`training.calibrate`, `training.evaluate` (through `training.publish.held_out_metrics`) and
`training.publish`.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from pydantic import BaseModel, ConfigDict, Field

if TYPE_CHECKING:
    from fcgf6d.bundle import ModelBundle
    from training.config import TrainConfig

__all__ = ["BUDGETS", "STAGES", "Budget", "Job"]

BudgetName = Literal["quick", "standard", "full"]


class Budget(BaseModel):
    """How much of each stage a run does: the one place for onboarding's sizes."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    train_scenes: int = Field(ge=1, description="rendered training scenes")
    train_frames_per_scene: int = Field(10, ge=1)
    calib_scenes: int = Field(ge=1, description="rendered calibration scenes (never trained on)")
    calib_frames_per_scene: int = Field(5, ge=1)
    heldout_scenes: int = Field(ge=2, description="held-out scenes; the first half with uniformly random orientations")
    heldout_frames_per_scene: int = Field(5, ge=1)
    image_size: tuple[int, int] | None = Field(None, description="render at (width, height), same field of view; None: the camera's")
    steps: int = Field(ge=1, description="fine-tuning steps (also the cosine schedule's length)")
    minutes: float | None = Field(None, gt=0, description="stop training after this much wall time (with a checkpoint)")
    batch_size: int = Field(4, ge=1)
    lr: float = Field(1e-4, gt=0, description="fine-tuning learning rate (cosine to lr / 10)")
    calib_frames: int | None = Field(None, ge=1, description="frames of the calibration split used (None: all)")
    report_frames: int | None = Field(None, ge=1, description="held-out frames the calibration report scores (None: all)")
    eval_frames: int | None = Field(None, ge=1, description="held-out frames evaluated with and without boxes (None: all)")
    estimator: dict[str, Any] = Field(default_factory=dict, description="estimator settings over the --init version's tuned ones")
    render_workers: int = Field(2, ge=1, description="processes rendering scenes")
    train_free_rotation_prob: float = Field(
        0.5, ge=0, le=1, description="share of training objects turned uniformly at random (users meet objects lying and upside down)"
    )


# Sizes measured on the 2-core development CPU (docs/own_objects.md has each stage's time).
BUDGETS: dict[str, Budget] = {
    # A smoke test end to end: the networks barely move and the confidence is fitted on few poses.
    "quick": Budget(
        train_scenes=6,
        train_frames_per_scene=5,
        calib_scenes=3,
        calib_frames_per_scene=4,
        heldout_scenes=2,
        heldout_frames_per_scene=4,
        steps=100,
        minutes=5,
        report_frames=2,
    ),
    # The LM-O recipe's sizes, for a CPU afternoon.
    "standard": Budget(
        train_scenes=200,
        calib_scenes=8,
        heldout_scenes=8,
        steps=3000,
        minutes=150,
        calib_frames=30,
        report_frames=10,
        eval_frames=40,
    ),
    # Paper-scale: for a GPU.
    "full": Budget(train_scenes=1000, calib_scenes=16, heldout_scenes=16, steps=20000, batch_size=8, lr=2e-4),
}

SEEDS = {"train": 1, "calib": 2000, "heldout": 1000, "heldout_free": 1001}


@dataclass(frozen=True)
class Job:
    """One onboarding run: what the user asked for, resolved and checked."""

    models: Path  # the completed models folder (training.onboard_check.write_models)
    name: str
    store: str | Path  # a folder or s3://bucket/prefix
    budget: Budget
    init: str  # NAME@REF of the networks to fine-tune, in `init_store`
    init_store: str | Path
    device: str  # cpu or cuda (resolved from auto)
    work: Path
    promote: str | None
    real_negatives: Path | None
    command: str

    def path(self, *parts: str) -> Path:
        return self.work.joinpath(*parts)


def _synth_config(job: Job, free_rotation_prob: float | None = None) -> dict[str, Any]:
    from training.synth.config import SynthConfig

    cfg = SynthConfig()
    data = cfg.model_dump()
    if job.budget.image_size is not None:
        data["camera"] = cfg.camera.scaled(*job.budget.image_size).model_dump()
    if free_rotation_prob is not None:
        data["layout"]["free_rotation_prob"] = free_rotation_prob
    return data


def _render(job: Job, out: Path, scenes: int, frames: int, seed: int, free_rotation_prob: float | None = None) -> dict[str, Any]:
    """Render one split; ``free_rotation_prob`` None keeps the renderer's default (the upright held-out split)."""
    from training.synth.config import SynthConfig
    from training.synth.writer import render_split

    cfg = SynthConfig.model_validate({**_synth_config(job, free_rotation_prob), "frames_per_scene": frames})
    return render_split(job.models, out, scenes, seed, cfg, workers=job.budget.render_workers, progress=True, desc=f"render {out.name}")


def _merge_scenes(parts: list[Path], out: Path) -> None:
    """One BOP split from several: scene folders renumbered in order, camera.json of the first."""
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    scene = 0
    for part in parts:
        for folder in sorted(p for p in part.iterdir() if p.is_dir() and p.name.isdigit()):
            shutil.move(str(folder), out / f"{scene:06d}")
            scene += 1
    shutil.copy2(parts[0] / "camera.json", out / "camera.json")
    (out / "parts.json").write_text(json.dumps([json.loads((p / "manifest.json").read_text()) for p in parts], indent=1))
    for part in parts:
        shutil.rmtree(part)


def stage_render(job: Job) -> dict[str, Any]:
    """Training, calibration and held-out frames; half the held-out scenes turn every object
    uniformly at random (the rest stand mostly upright, with the renderer's default share turned)."""
    b = job.budget
    turned = b.train_free_rotation_prob
    _render(job, job.path("splits", "train"), b.train_scenes, b.train_frames_per_scene, SEEDS["train"], turned)
    _render(job, job.path("splits", "calib"), b.calib_scenes, b.calib_frames_per_scene, SEEDS["calib"], turned)
    free, upright = job.path("splits", "heldout_free"), job.path("splits", "heldout_upright")
    half = b.heldout_scenes // 2
    _render(job, free, half, b.heldout_frames_per_scene, SEEDS["heldout_free"], free_rotation_prob=1.0)
    _render(job, upright, b.heldout_scenes - half, b.heldout_frames_per_scene, SEEDS["heldout"])
    _merge_scenes([free, upright], job.path("splits", "heldout"))
    return {"splits": {k: str(job.path("splits", k)) for k in ("train", "calib", "heldout")}}


def stage_samples(job: Job) -> dict[str, Any]:
    """The training format of the training and calibration frames (validation while training)."""
    from training.samples import convert_split

    for split in ("train", "calib"):
        convert_split(job.path("splits", split), job.path("samples", split), job.models, seed=SEEDS[split], progress=True)
    return {"samples": {k: str(job.path("samples", k)) for k in ("train", "calib")}}


def _init_manifest(job: Job) -> tuple[dict[str, Any], Path]:
    from model_store import ModelStore

    store = ModelStore(job.init_store)
    resolved = store.resolve(job.init)
    return store.verify(resolved), resolved.path


def train_config(job: Job) -> TrainConfig:
    """The --init version's training config, fine-tuning its networks on the user's samples."""
    from fcgf6d.estimator_config import merge_settings
    from training.config import TrainConfig

    manifest, path = _init_manifest(job)
    b = job.budget
    every = max(1, min(200, b.steps // 4))
    overrides = {
        "name": f"onboard-{job.name}",
        "seed": 7,
        "batch_size": b.batch_size,
        "max_steps": b.steps,
        "device": job.device,
        "data": {"train_dir": str(job.path("samples", "train")), "val_dir": str(job.path("samples", "calib")), "object_ids": None},
        "model": {"init_from": str(path)},
        "optim": {"lr": b.lr, "lr_min": b.lr / 10, "warmup_steps": min(20, b.steps // 5)},
        "augment": {"crop_jitter": 0.3},
        "log": {"val_every": every, "checkpoint_every": every, "tensorboard": False, "progress_bar": True},
    }
    return TrainConfig.model_validate(merge_settings(manifest["config"], overrides))


def stage_train(job: Job) -> dict[str, Any]:
    """Fine-tune the --init networks (resumes from the run's last checkpoint)."""
    from training.checkpoint import latest_checkpoint
    from training.trainer import train

    run = job.path("run")
    cfg = train_config(job)
    train(cfg, run, resume=latest_checkpoint(run) is not None, minutes=job.budget.minutes)
    log = [json.loads(line) for line in (run / "train_log.jsonl").read_text().splitlines() if line.strip()]
    val = [r for r in log if r.get("kind") == "val"]
    return {"run": str(run), "steps": max((int(r.get("step", 0)) for r in log), default=0), "last_validation": val[-1] if val else None}


def estimator_settings(job: Job) -> dict[str, Any]:
    """The --init version's tuned search settings with the budget's over them."""
    from fcgf6d.estimator_config import merge_settings

    manifest, _ = _init_manifest(job)
    return merge_settings(manifest.get("estimator") or {}, job.budget.estimator)


def stage_candidate(job: Job) -> dict[str, Any]:
    """The trained networks with their object caches, in a store of the work folder."""
    from model_store import ModelStore
    from training.publish import publish_run

    version = publish_run(job.path("run"), job.models, ModelStore(job.path("candidates")), job.name, estimator=estimator_settings(job))
    return {"candidate": f"{job.name}@{version}"}


def _candidate(job: Job, records: dict[str, Any]) -> ModelBundle:
    from fcgf6d.bundle import load_bundle_from_store
    from model_store import ModelStore

    return load_bundle_from_store(ModelStore(job.path("candidates")), records["candidate"]["candidate"], job.device)


def stage_calibrate(job: Job, records: dict[str, Any]) -> dict[str, Any]:
    """Fit the confidence on the calibration frames; report it held out and on real negatives."""
    from training.calibrate import calibrate

    b = job.budget
    candidate = _candidate(job, records)
    calib: list[str | Path] = [job.path("splits", "calib")]
    cache = job.path("calib_cache")
    # Two rounds. The candidate's search ranks by geometry alone, which cannot tell two objects
    # of one shape apart (ketchup and bbq sauce bottles); the first fit learns the objects'
    # colours, and the second is fitted on the poses that the first one ranked, so that the
    # service's search ranks by colour too and is the one the reported confidence was fitted
    # under (HOPE calibration split, true boxes: 0.853 ranked by geometry, 0.888 by the first fit).
    first = calibrate(candidate, calib, seed=0, max_frames=b.calib_frames, cache=cache)
    section = calibrate(
        candidate.with_confidence({"model": first["model"], "threshold": first["threshold"]}),
        calib,
        seed=0,
        eval_split=job.path("splits", "heldout"),
        real_negatives=job.real_negatives,
        max_frames=b.calib_frames,
        eval_max_frames=b.report_frames,
        cache=cache,
    )
    section["calibration"]["ranking_fit"] = first["calibration"]["fit"]
    job.path("confidence.json").write_text(json.dumps(section, indent=1))
    report = section["calibration"]
    return {"confidence": str(job.path("confidence.json")), "fit": report["fit"], "held_out": report.get("held_out", {}).get("roc_auc")}


def stage_evaluate(job: Job, records: dict[str, Any]) -> dict[str, Any]:
    """Held-out ADD(S)-0.1d with the true boxes and without boxes, under the new confidence."""
    from training.publish import held_out_metrics

    bundle = _candidate(job, records).with_confidence(json.loads(job.path("confidence.json").read_text()))
    metrics = held_out_metrics(bundle, job.path("splits", "heldout"), ("gt", "none"), job.budget.eval_frames)
    job.path("metrics.json").write_text(json.dumps(metrics, indent=1, default=float))
    return {"ADD(S)-0.1d": {p: m["summary"].get("ADD(S)-0.1d") for p, m in metrics["by_prior"].items()}}


def stage_publish(job: Job, records: dict[str, Any]) -> dict[str, Any]:
    """NAME@k in the store with its confidence and held-out metrics (then --promote), and a
    model card of the store's versions under the work folder."""
    from model_store import ModelStore
    from training.model_card import build_card
    from training.publish import publish_run

    store = ModelStore(job.store)
    version = publish_run(
        job.path("run"),
        job.models,
        store,
        job.name,
        train_command=job.command,
        estimator=estimator_settings(job),
        confidence=json.loads(job.path("confidence.json").read_text()),
        metrics=json.loads(job.path("metrics.json").read_text()),
        promote=job.promote,
        command=job.command,
    )
    card = job.path("model_card.md")
    names = ", ".join(f"{o['id']} {o['name']}" for o in store.read_json(f"{job.name}@{version}", "objects.json"))
    intended = f"""## Intended use and limits

- **Task**: 6D pose (R, t in mm, model -> camera) of the objects {names} in RGB-D frames, with a
  calibrated confidence in [0, 1].
- **Made by** `python -m training.onboard` (the command is in each version's row): `{job.init}`'s
  networks fine-tuned on synthetic renders of your meshes; no real image was used. Real sensors add
  noise and missing depth the renders only approximate: check the confidence on your own frames
  before relying on it (docs/own_objects.md).
- **Metrics**: on held-out renders never trained or calibrated on (half of their scenes with
  uniformly random orientations), with the true visible boxes (`gt`) and without boxes (`none`).
"""
    try:
        if str(job.store).startswith("s3://"):
            raise ValueError("the model card reads a folder store")
        card.write_text(
            build_card(Path(job.store), None, intended_use=intended, generated=f"`python -m training.onboard` from {job.store}")
        )
    except (OSError, ValueError, KeyError) as exc:  # the card is a report; the version is published
        card.write_text(f"model card not written: {exc}\n")
    return {"published": f"{job.name}@{version}", "promoted": job.promote, "model_card": str(card)}


Stage = Callable[..., dict[str, Any]]
# In order; the later ones also read the records of the earlier ones.
STAGES: dict[str, tuple[Stage, bool]] = {
    "render": (stage_render, False),
    "samples": (stage_samples, False),
    "train": (stage_train, False),
    "candidate": (stage_candidate, False),
    "calibrate": (stage_calibrate, True),
    "evaluate": (stage_evaluate, True),
    "publish": (stage_publish, True),
}
