"""Short training runs that compare recipe variants, and their summary table.

    python -m training.ablation run --variants A_infonce,B_hc_paper --steps 300 --parallel 2
    python -m training.ablation table runs/abl            # markdown table from the run logs

Every variant is `training/configs/demo.yaml` plus the overrides in VARIANTS, trained on
`--train` and scored on `--val` (correct-match share of mutual nearest neighbours within 2 voxels,
on fixed held-out pairs, every 100 steps). Runs are single-threaded (OMP_NUM_THREADS=1).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

__all__ = ["VARIANTS", "summarize", "table"]

HC_PAPER = ["loss.kind=hardest_contrastive", "model.normalize_features=false", "optim.lr=1e-3"]

# name -> (description, --set overrides on top of demo.yaml)
VARIANTS: dict[str, tuple[str, list[str]]] = {
    "A_infonce_matched": ("InfoNCE over the matched voxels only (no extra scene negatives)", ["loss.infonce_scene_negatives=0"]),
    "B_hc_paper": ("paper loss: hardest contrastive, raw features, margins 0.1 / 10, lr 1e-3", HC_PAPER),
    "C_hc_norm_both": (
        "hardest contrastive, normalised, margins 0.1 / 1.4, within+cross negatives",
        ["loss.kind=hardest_contrastive", "loss.neg_margin=1.4", "loss.negatives=both"],
    ),
    "E_demo": ("demo.yaml: crops, InfoNCE (T 0.1) + 1,024 scene negatives, normalised, batch 4", []),
    "D_geometry_only": ("E without RGB (constant input)", ["data.use_rgb=false"]),
    "F_batch8": ("E with batch 8", ["batch_size=8"]),
    "G_batch1": ("E with batch 1", ["batch_size=1"]),
    "H_no_norm": ("E without feature normalisation", ["model.normalize_features=false"]),
    "I_q4": ("E with Q = 4 mm (tau_P 5 mm)", ["data.voxel_mm=4.0", "mining.tau_p_mm=5.0"]),
    "J_q7": ("E with Q = 7 mm (tau_P 8 mm)", ["data.voxel_mm=7.0", "mining.tau_p_mm=8.0"]),
    "K_whole_scene": ("E on whole scenes (no crop)", ["data.crop=false"]),
    "L_shared": ("E with one shared network", ["model.shared_weights=true"]),
    "M_temp05": ("E with temperature 0.05", ["loss.temperature=0.05"]),
    "N_lr5e3": ("E with lr 5e-3", ["optim.lr=5e-3"]),
    "O_no_aug": ("E without colour jitter and random erasing", ["augment.color_jitter=false", "augment.random_erasing=false"]),
    "P_tau4": ("E with tau_P 4 mm (the paper's, at Q 5 mm)", ["mining.tau_p_mm=4.0"]),
    "Q_scene_neg4096": ("E with 4,096 scene negatives", ["loss.infonce_scene_negatives=4096"]),
    "R_hc_both_raw": ("paper loss with within+cross negatives", HC_PAPER + ["loss.negatives=both"]),
    "S_safety_off": ("E without the safety radius (only identical voxels masked)", ["mining.safety=off"]),
}

COMMON = [
    "optim.schedule=constant",
    "log.val_every=100",
    "log.val_pairs=32",
    "log.progress_bar=false",
    "log.checkpoint_every=100000",
    "log.tensorboard=false",
]


def _launch(name: str, args: argparse.Namespace) -> subprocess.Popen[bytes]:
    _, overrides = VARIANTS[name]
    sets = COMMON + [f"data.train_dir={args.train}", f"data.val_dir={args.val}"] + overrides
    cmd = [
        sys.executable,
        "-m",
        "training.train",
        "--config",
        str(args.config),
        "--run-dir",
        str(args.out / name),
        "--max-steps",
        str(args.steps),
    ]
    for item in sets:
        cmd += ["--set", item]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    args.out.mkdir(parents=True, exist_ok=True)
    log = (args.out / f"{name}.out").open("wb")
    return subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)


def run(args: argparse.Namespace) -> None:
    queue = [v.strip() for v in args.variants.split(",") if v.strip()]
    unknown = [v for v in queue if v not in VARIANTS]
    if unknown:
        raise SystemExit(f"unknown variants {unknown}; known: {sorted(VARIANTS)}")
    running: list[subprocess.Popen[bytes]] = []
    while queue or running:
        while queue and len(running) < args.parallel:
            running.append(_launch(queue.pop(0), args))
        time.sleep(5)
        running = [p for p in running if p.poll() is None]
    print(table(args.out))


def summarize(run_dir: Path) -> dict[str, Any]:
    """Per run: validation shares by step, chance, last training loss, CPU seconds per step."""
    records = [json.loads(line) for line in (run_dir / "train_log.jsonl").read_text().splitlines()]
    val = {r["step"]: r for r in records if r["kind"] == "val"}
    train = [r for r in records if r["kind"] == "train"]
    cpu = [r["cpu_s_per_step"] for r in train if "cpu_s_per_step" in r]
    return {
        "name": run_dir.name,
        "shares": {s: r["val_share"] for s, r in sorted(val.items())},
        "chance": next(iter(val.values()))["val_chance"] if val else float("nan"),
        "first_loss": train[0]["loss"] if train else float("nan"),
        "last_loss": train[-1]["loss"] if train else float("nan"),
        "cpu_s_per_step": sum(cpu) / len(cpu) if cpu else None,
    }


def table(root: Path) -> str:
    """Markdown table of every run folder under `root` (shares in %)."""
    rows = [summarize(p) for p in sorted(root.iterdir()) if (p / "train_log.jsonl").is_file()]
    steps = sorted({s for r in rows for s in r["shares"]})
    head = "| run | chance | " + " | ".join(f"share @ {s}" for s in steps) + " | loss first -> last | CPU s/step |"
    lines = [head, "|" + "---|" * (len(steps) + 4)]
    for r in rows:
        cells = [f"{100 * r['shares'][s]:.2f} %" if s in r["shares"] else "" for s in steps]
        cpu = "n/a" if r["cpu_s_per_step"] is None else f"{r['cpu_s_per_step']:.2f}"
        lines.append(
            f"| {r['name']} | {100 * r['chance']:.2f} % | "
            + " | ".join(cells)
            + f" | {r['first_loss']:.3g} -> {r['last_loss']:.3g} | {cpu} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m training.ablation", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("run", help="train variants (a few at a time) and print the table")
    p.add_argument("--variants", required=True, help="comma-separated names: " + ",".join(VARIANTS))
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--parallel", type=int, default=2)
    p.add_argument("--config", type=Path, default=Path("training/configs/demo.yaml"))
    p.add_argument("--train", type=Path, default=Path("data/samples_train"))
    p.add_argument("--val", type=Path, default=Path("data/samples_test"))
    p.add_argument("--out", type=Path, default=Path("runs/abl"))
    t = sub.add_parser("table", help="print the markdown table of finished runs")
    t.add_argument("root", type=Path)
    args = parser.parse_args(argv)
    if args.cmd == "run":
        run(args)
    else:
        print(table(args.root))


if __name__ == "__main__":
    main()
