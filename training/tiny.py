"""A seconds-sized training setup for tests and smoke runs: one rendered scene and a tiny UNet.

render_tiny_samples(out_dir, models_dir) -> samples folder (4 frames, 320 x 240, 3 objects)
tiny_config(samples_dir, **{"optim__lr": 1e-2}) -> TrainConfig ("a__b" sets field a.b)
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

from training.config import TrainConfig
from training.samples import convert_split

__all__ = ["TINY_NET", "render_tiny_samples", "tiny_config"]

TINY_NET: dict[str, Any] = {
    "arch": "custom",
    "block": "basic",
    "layers": [1, 1, 1, 1, 1, 1, 1, 1],
    "planes": [16, 16, 32, 32, 32, 16, 16, 16],
    "init_dim": 8,
    "first_kernel": 3,
}

_BASE: dict[str, Any] = {
    "name": "tiny",
    "seed": 0,
    "batch_size": 2,
    "max_steps": 40,
    "data": {"voxel_mm": 6.0, "scene_points": 4000, "object_points": 1024, "crop": True, "crop_factor": 0.75, "min_visible_points": 50},
    "mining": {"tau_p_mm": 7.0},
    "loss": {"kind": "infonce", "temperature": 0.1},
    "augment": {"random_erasing": False},
    "model": {"net": TINY_NET, "normalize_features": True},
    "optim": {"lr": 1e-2, "schedule": "constant"},
    "log": {"log_every": 5, "val_every": 1000, "val_pairs": 8, "checkpoint_every": 1000, "progress_bar": False, "tensorboard": False},
}


def render_tiny_samples(
    out_dir: str | Path,
    models_dir: str | Path,
    object_ids: tuple[int, ...] = (1, 5, 6),
    frames: int = 4,
    seed: int = 3,
) -> Path:
    """Render one small scene (320 x 240) and convert it into a samples folder `out_dir/samples`."""
    from training.synth.config import SynthConfig
    from training.synth.writer import render_split

    out = Path(out_dir)
    cfg = SynthConfig.model_validate({"frames_per_scene": frames})
    cfg = SynthConfig.model_validate({**cfg.model_dump(), "camera": cfg.camera.scaled(320, 240).model_dump()})
    render_split(models_dir, out / "split", scenes=1, seed=seed, cfg=cfg, object_ids=list(object_ids), workers=1, progress=False)
    return convert_split(out / "split", out / "samples", models_dir, pool_points=5000)


def tiny_config(samples_dir: str | Path, **overrides: Any) -> TrainConfig:
    """The tiny training config on `samples_dir` (train and validation); `a__b=v` sets a.b."""
    base = copy.deepcopy(_BASE)
    base["data"].update(train_dir=str(samples_dir), val_dir=str(samples_dir))
    for path, value in overrides.items():
        node = base
        keys = path.split("__")
        for key in keys[:-1]:
            node = node.setdefault(key, {})
        node[keys[-1]] = value
    return TrainConfig.model_validate(base)
