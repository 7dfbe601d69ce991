"""Train FCGF6D feature networks.

    python -m training.train --config training/configs/demo.yaml --run-dir runs/demo \\
        [--resume] [--max-steps N] [--minutes M] [--set optim.lr=2e-3 ...]

Several processes (GPUs or machines): `torchrun --nproc-per-node 4 -m training.train ...`.
The run folder gets scene_net.safetensors, object_net.safetensors, config.json/.yaml,
train_log.jsonl and checkpoints/ (see `training.checkpoint`).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import torch.distributed as dist
import yaml

from training.config import load_config
from training.trainer import train

__all__ = ["main", "parse_overrides"]


def parse_overrides(items: list[str]) -> dict[str, Any]:
    """`["optim.lr=2e-3", "data.crop=true"]` -> nested dict (values parsed as YAML scalars)."""
    out: dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise ValueError(f"--set expects key.path=value, got {item!r}")
        path, raw = item.split("=", 1)
        node = out
        keys = path.split(".")
        for key in keys[:-1]:
            node = node.setdefault(key, {})
        node[keys[-1]] = yaml.safe_load(raw)
    return out


def main(argv: list[str] | None = None) -> Path:
    parser = argparse.ArgumentParser(prog="python -m training.train", description=__doc__.splitlines()[0])
    parser.add_argument("--config", required=True, type=Path, help="YAML training config")
    parser.add_argument("--run-dir", required=True, type=Path, help="output folder of the run")
    parser.add_argument("--resume", action="store_true", help="continue from the run's latest checkpoint")
    parser.add_argument("--max-steps", type=int, default=None, help="stop at this step (schedule unchanged)")
    parser.add_argument("--minutes", type=float, default=None, help="stop after this much wall time")
    parser.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="override a config field, e.g. --set loss.kind=infonce (repeatable)"
    )
    args = parser.parse_args(argv)
    cfg = load_config(args.config, parse_overrides(args.set))
    try:
        return train(cfg, args.run_dir, resume=args.resume, max_steps=args.max_steps, minutes=args.minutes)
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()


if __name__ == "__main__":
    main()
