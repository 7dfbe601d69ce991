"""Your own objects in one command: a BOP models folder in, a calibrated model in the store out.

    python -m training.onboard --models DIR --name NAME [--names FILE] [--store ROOT]
        [--budget quick|standard|full] [--init REF] [--device auto|cpu|cuda] [--promote ALIAS]
        [--work DIR] [--resume]

Everything is checked first (the meshes, their units and colour, the names, the store, the
networks to start from); a problem is an error naming the file and what to do, and nothing is
written. Then the stages (`training.onboard_stages.STAGES`) run in order: render, samples, train,
candidate, calibrate, evaluate, publish. Each records what it made and how long it took in
`<work>/stages.json`; a failed stage says which, and `--resume` starts there.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import time
import traceback
from pathlib import Path
from typing import Any

from training.onboard_check import CheckedModels, ModelsError, check_models, write_models
from training.onboard_stages import BUDGETS, STAGES, Budget, Job

__all__ = ["OnboardError", "main", "plan", "run"]

REPO = Path(__file__).resolve().parents[1]
RECORDS = "stages.json"
BUNDLED = REPO / "model_store" / "bundled"


class OnboardError(ValueError):
    """A usage problem found before any work (or a work folder that does not fit --resume)."""


def _log(message: str) -> None:
    print(f"[onboard] {message}", file=sys.stderr, flush=True)


def _device(setting: str) -> str:
    import torch

    if setting == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if setting == "cuda" and not torch.cuda.is_available():
        raise OnboardError("--device cuda: CUDA is not available here (use --device auto or cpu)")
    return setting


def _words(name: str) -> set[str]:
    return {w for w in "".join(c if c.isalpha() else " " for c in name.lower()).split() if len(w) >= 4}


def _real_negatives(path: Path | None, checked: CheckedModels) -> tuple[Path | None, str]:
    """The real frames to report false positives on, after checking that none of the user's
    objects is in them: `objects.json` beside them names the objects they show; an object of
    the user's sharing a word with one of those (mustard / 006_mustard_bottle) may be in them,
    and the report is skipped, saying so."""
    if path is None or not path.is_dir():
        return None, f"no real negatives ({path} not found): the calibration report has none"
    listing = path.parent / "objects.json"
    if not listing.is_file():
        return None, f"real negatives skipped: {listing} (the objects those frames show) is missing, so yours may be among them"
    shown = [str(n) for n in json.loads(listing.read_text()).get("objects", {}).values()]
    clash = sorted({f"{o.name} ~ {s}" for o in checked.objects for s in shown if _words(o.name) & _words(s)})
    if clash:
        return None, f"real negatives skipped: {listing} shows objects named like yours ({', '.join(clash)})"
    return path, f"real negatives: {path} (none of your objects is among the {len(shown)} it shows)"


def plan(args: argparse.Namespace, budget: Budget | None = None) -> tuple[Job, CheckedModels, list[str]]:
    """Check everything the run needs, before any work; returns the job, the checked models and
    notes to show. Raises ModelsError / OnboardError with what to do."""
    from model_store import ModelStore, ModelStoreError, default_root
    from model_store.names import check_alias, check_model_name
    from training.publish import read_names

    try:
        check_model_name(args.name)
        if args.promote:
            check_alias(args.promote)
    except ValueError as exc:
        raise OnboardError(f"--name / --promote: {exc}") from None
    try:
        names = read_names(args.names) if args.names else None
    except ValueError as exc:
        raise ModelsError(f"--names {exc}") from None
    checked = check_models(args.models, names)
    store: str | Path = args.store or default_root()
    # --init from --store when it holds it, else from the bundled store (a new store holds nothing yet).
    places: list[str | Path] = [args.init_store] if args.init_store else [store, BUNDLED]
    problems = []
    for init_store in places:
        try:
            ModelStore(init_store).resolve(args.init)
            break
        except (ModelStoreError, ValueError) as exc:
            problems.append(str(exc))
    else:
        raise OnboardError(f"--init {args.init}: {'; '.join(problems)} (give --init NAME@REF of a version there, e.g. lmo@production)")
    if not str(store).startswith("s3://") and Path(store).exists() and not (Path(store).is_dir() and os.access(store, os.W_OK)):
        raise OnboardError(f"--store {store}: not a writable folder")
    work = Path(args.work) if args.work else Path("runs") / f"onboard_{args.name}"  # beside the command, as training's run folders
    default_negatives = next((p for p in (Path("data/real_ycbv/test"), REPO / "data" / "real_ycbv" / "test") if p.is_dir()), None)
    negatives, note = _real_negatives(Path(args.real_negatives) if args.real_negatives else default_negatives, checked)
    job = Job(
        models=work / "models",
        name=args.name,
        store=store,
        budget=budget or BUDGETS[args.budget],
        init=args.init,
        init_store=init_store,
        device=_device(args.device),
        work=work,
        promote=args.promote,
        real_negatives=negatives,
        command="python -m training.onboard " + shlex.join(args.argv),
    )
    return job, checked, [*checked.notes, note]


def _inputs(job: Job, checked: CheckedModels) -> dict[str, Any]:
    """What a resumed run must share with the one it resumes."""
    return {
        "models": str(checked.source.resolve()),
        "objects": {str(o.id): o.name for o in checked.objects},
        "name": job.name,
        "budget": job.budget.model_dump(mode="json"),
        "init": job.init,
    }


def _read_records(work: Path) -> dict[str, Any]:
    path = work / RECORDS
    return json.loads(path.read_text()) if path.is_file() else {}


def _write_records(work: Path, records: dict[str, Any]) -> None:
    tmp = work / (RECORDS + ".tmp")
    tmp.write_text(json.dumps(records, indent=1, default=str))
    os.replace(tmp, work / RECORDS)


def run(job: Job, checked: CheckedModels, resume: bool = False) -> dict[str, Any]:
    """Run (or resume) the stages; returns the records. A stage that raises is recorded as
    failed and re-raised; `resume=True` then starts from it."""
    records = _read_records(job.work)
    if records and not resume:
        raise OnboardError(f"--work {job.work} holds an earlier run ({RECORDS}); add --resume to continue it, or choose another --work")
    inputs = _inputs(job, checked)
    if records and records.get("inputs") != inputs:
        raise OnboardError(f"--work {job.work} holds a run with other inputs (models, names, budget or init): choose another --work")
    job.work.mkdir(parents=True, exist_ok=True)
    write_models(checked, job.models)
    records.setdefault("inputs", inputs)
    stages = records.setdefault("stages", {})
    names = list(STAGES)
    for index, stage in enumerate(names, 1):
        done = stages.get(stage, {})
        if done.get("status") == "done":
            _log(f"stage {index}/{len(names)} {stage}: done earlier ({done['seconds']:.0f} s), skipped")
            continue
        function, needs_records = STAGES[stage]
        _log(f"stage {index}/{len(names)} {stage}: {' '.join((function.__doc__ or '').split()).split('. ')[0]}")
        start = time.perf_counter()
        try:
            output = function(job, {k: v.get("output", {}) for k, v in stages.items()}) if needs_records else function(job)
        except BaseException as exc:
            seconds = time.perf_counter() - start
            stages[stage] = {"status": "failed", "seconds": seconds, "error": f"{type(exc).__name__}: {exc}"}
            _write_records(job.work, records)
            _log(f"stage {stage} FAILED after {seconds:.0f} s: {exc}; fix it, then rerun with --resume to start at {stage}")
            raise
        seconds = time.perf_counter() - start
        stages[stage] = {"status": "done", "seconds": round(seconds, 1), "output": output}
        _write_records(job.work, records)
        _log(f"stage {index}/{len(names)} {stage}: done in {seconds:.0f} s")
    total = sum(float(s["seconds"]) for s in stages.values())
    _log("times: " + ", ".join(f"{k} {float(v['seconds']):.0f} s" for k, v in stages.items()) + f"; total {total:.0f} s")
    return records


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m training.onboard", description=__doc__.split("\n")[0])
    p.add_argument("--models", required=True, type=Path, help="BOP models folder: obj_XXXXXX.ply in mm, coloured")
    p.add_argument("--name", required=True, help="model name in the store (e.g. hope)")
    p.add_argument("--names", type=Path, default=None, help='object names, JSON {"1": "alphabet_soup", "16": "mustard"}')
    p.add_argument("--store", default=None, help="model store root (default: $POSE_MODEL_STORE or the bundled store)")
    p.add_argument("--budget", choices=list(BUDGETS), default="quick", help="how much to render and train (docs/own_objects.md)")
    p.add_argument("--init", default="lmo@production", help="networks to fine-tune, NAME@REF (default lmo@production)")
    p.add_argument("--init-store", default=None, help="store holding --init (default: --store if it has it, else the bundled store)")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto", help="auto: CUDA for training, calibration, evaluation")
    p.add_argument("--promote", default=None, help="alias to point at the new version (e.g. production)")
    p.add_argument("--work", default=None, help="work folder of the stages (default ./runs/onboard_NAME)")
    p.add_argument("--resume", action="store_true", help="continue the run in --work from its first unfinished stage")
    p.add_argument("--real-negatives", default=None, help="real frames without your objects (default data/real_ycbv/test)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: all cores)")
    return p


def main(argv: list[str] | None = None, budget: Budget | None = None) -> int:
    """The CLI; `budget` replaces --budget's (tests run a smaller one)."""
    argv = sys.argv[1:] if argv is None else argv
    args = _parser().parse_args(argv)
    args.argv = argv
    try:
        job, checked, notes = plan(args, budget)
    except (ModelsError, OnboardError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for note in notes:
        _log(note)
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    _log(
        f"{len(checked.objects)} objects ({', '.join(f'{o.id} {o.name}' for o in checked.objects)}); budget {args.budget}, device {job.device}"
    )
    try:
        records = run(job, checked, resume=args.resume)
    except OnboardError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except Exception:  # recorded and said above; the traceback says where
        traceback.print_exc()
        return 1
    published = records["stages"]["publish"]["output"]
    print(f"published {published['published']} to {job.store}" + (f", promoted to {job.promote}" if job.promote else ""))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
