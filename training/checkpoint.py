"""Run folders and resumable checkpoints, without pickle.

A run folder holds the deliverables, rewritten at every checkpoint so a stopped run is usable:
`scene_net.safetensors`, `object_net.safetensors` (MinkUNet state_dicts), `config.json` and
`config.yaml` (the full TrainConfig), `train_log.jsonl`. Checkpoints live in
`checkpoints/step_<n>/` (`model.safetensors`: the FeaturePair state_dict; `optimizer.safetensors`:
the optimiser's tensors; `state.json`: step, the optimiser's param groups and scalar state,
config) and `checkpoints/latest.json` names the newest complete one.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

import torch
import yaml
from safetensors.torch import load_file, save_file

from fcgf6d.nets import FeaturePair
from training.config import TrainConfig, config_dict

__all__ = [
    "latest_checkpoint",
    "load_checkpoint",
    "load_networks",
    "load_run",
    "optimizer_state_to_tensors",
    "save_checkpoint",
    "save_state_dict",
    "tensors_to_optimizer_state",
    "write_run_files",
]


def _plain(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Detached contiguous CPU copies: safetensors refuses tensors that share memory (the two
    networks are one module with shared weights)."""
    return {k: v.detach().to("cpu").contiguous().clone() for k, v in state.items()}


def save_state_dict(path: Path, state: dict[str, torch.Tensor], metadata: dict[str, str] | None = None) -> None:
    """Atomically write a state_dict to a safetensors file."""
    tmp = path.with_name(path.name + ".tmp")
    save_file(_plain(state), str(tmp), metadata=metadata)
    os.replace(tmp, path)


def optimizer_state_to_tensors(optimizer: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Split `optimizer.state_dict()` into safetensors-ready tensors ("<param>.<name>") and the
    JSON rest (param groups and scalar per-parameter state)."""
    sd = optimizer.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, dict[str, Any]] = {}
    for pid, entry in sd["state"].items():
        for name, value in entry.items():
            if isinstance(value, torch.Tensor):
                tensors[f"{pid}.{name}"] = value
            elif value is not None:
                scalars.setdefault(str(pid), {})[name] = value
    return tensors, {"param_groups": sd["param_groups"], "scalars": scalars}


def tensors_to_optimizer_state(tensors: dict[str, torch.Tensor], rest: dict[str, Any]) -> dict[str, Any]:
    """Inverse of `optimizer_state_to_tensors`: a dict for `optimizer.load_state_dict`."""
    state: dict[int, dict[str, Any]] = {}
    for key, value in tensors.items():
        pid, name = key.split(".", 1)
        state.setdefault(int(pid), {})[name] = value
    for pid, entry in rest.get("scalars", {}).items():
        state.setdefault(int(pid), {}).update(entry)
    return {"state": state, "param_groups": rest["param_groups"]}


def write_run_files(run_dir: Path, model: FeaturePair, cfg: TrainConfig, step: int) -> None:
    """The run's deliverables: both networks' weights and the config."""
    meta = {"step": str(step), "name": cfg.name}
    save_state_dict(run_dir / "scene_net.safetensors", model.scene_net.state_dict(), meta)
    save_state_dict(run_dir / "object_net.safetensors", model.object_net.state_dict(), meta)
    data = config_dict(cfg)
    (run_dir / "config.json").write_text(json.dumps(data, indent=1))
    (run_dir / "config.yaml").write_text(yaml.safe_dump(data, sort_keys=False))


def save_checkpoint(
    run_dir: Path,
    model: FeaturePair,
    optimizer: torch.optim.Optimizer,
    cfg: TrainConfig,
    step: int,
    extra: dict[str, Any] | None = None,
    keep: int = 2,
) -> Path:
    """Write `checkpoints/step_<step>/`, point `latest.json` at it, keep the newest `keep`."""
    root = run_dir / "checkpoints"
    folder = root / f"step_{step:08d}"
    tmp = root / f".tmp_step_{step:08d}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    save_state_dict(tmp / "model.safetensors", model.state_dict())
    opt_tensors, opt_rest = optimizer_state_to_tensors(optimizer)
    save_state_dict(tmp / "optimizer.safetensors", opt_tensors)
    state = {"step": step, "optimizer": opt_rest, "config": config_dict(cfg), **(extra or {})}
    (tmp / "state.json").write_text(json.dumps(state, indent=1))
    shutil.rmtree(folder, ignore_errors=True)
    os.replace(tmp, folder)
    pointer = root / "latest.json.tmp"
    pointer.write_text(json.dumps({"step": step, "folder": folder.name}))
    os.replace(pointer, root / "latest.json")
    old = sorted(p for p in root.iterdir() if p.is_dir() and p.name.startswith("step_"))
    for p in old[:-keep]:
        shutil.rmtree(p, ignore_errors=True)
    return folder


def latest_checkpoint(run_dir: Path) -> Path | None:
    """The newest complete checkpoint folder of a run, or None."""
    pointer = run_dir / "checkpoints" / "latest.json"
    if not pointer.is_file():
        return None
    folder = run_dir / "checkpoints" / json.loads(pointer.read_text())["folder"]
    return folder if (folder / "state.json").is_file() else None


def load_checkpoint(folder: Path, model: FeaturePair, optimizer: torch.optim.Optimizer | None, device: torch.device) -> dict[str, Any]:
    """Restore model (and optimiser) state in place; returns `state.json`."""
    state = json.loads((folder / "state.json").read_text())
    model.load_state_dict(load_file(str(folder / "model.safetensors"), device=str(device)))
    if optimizer is not None:
        tensors = load_file(str(folder / "optimizer.safetensors"), device=str(device))
        optimizer.load_state_dict(tensors_to_optimizer_state(tensors, state["optimizer"]))
    return state


def load_networks(model: FeaturePair, folder: str | Path, device: str | torch.device) -> None:
    """Load `object_net.safetensors` (and `scene_net.safetensors` unless the weights are shared)
    from `folder` (a run folder or a store version) into `model`, strictly.

    Raises FileNotFoundError for a missing file and ValueError, naming the file and the keys,
    when the weights do not fit the model's architecture.
    """
    folder = Path(folder)
    names = ["object_net"] if model.shared else ["object_net", "scene_net"]
    for name in names:
        path = folder / f"{name}.safetensors"
        if not path.is_file():
            raise FileNotFoundError(f"{path} does not exist")
        try:
            getattr(model, name).load_state_dict(load_file(str(path), device=str(device)))
        except RuntimeError as exc:  # missing / unexpected keys or shape mismatches
            raise ValueError(f"{path} does not fit model.net: {exc}") from exc


def load_run(run_dir: str | Path, device: str | torch.device = "cpu") -> tuple[TrainConfig, FeaturePair]:
    """A finished (or stopped) run's config and networks, in eval mode."""
    run_dir = Path(run_dir)
    cfg = TrainConfig.model_validate(json.loads((run_dir / "config.json").read_text()))
    model = FeaturePair(cfg.model.net, cfg.model.shared_weights)
    load_networks(model, run_dir, device)
    return cfg, model.to(device).eval()
