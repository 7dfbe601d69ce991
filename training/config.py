"""Typed training configuration: the one place for every training default.

`load_config(path)` reads a YAML file into a validated `TrainConfig`; unknown keys are errors.
Defaults follow the paper's LM-O setting (DESIGN.md, "Method parameters").
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from fcgf6d.estimator_config import merge_settings
from fcgf6d.nets import UNetConfig

__all__ = [
    "AugmentConfig",
    "DataConfig",
    "LogConfig",
    "LossConfig",
    "MiningConfig",
    "ModelConfig",
    "OptimConfig",
    "TrainConfig",
    "config_dict",
    "load_config",
]


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class DataConfig(_Section):
    """Where the pre-processed samples are and how each training pair is drawn from them."""

    train_dir: Path | list[Path] = Field(description="folder written by `python -m training.samples`, or a list of them")
    val_dir: Path | None = Field(None, description="held-out samples for the correct-match share")
    voxel_mm: float = Field(2.0, gt=0, description="Q")
    scene_points: int = Field(50_000, ge=1, description="V_S, voxels kept after voxelising (as the service samples them)")
    object_points: int = Field(4_096, ge=1, description="V_O, points sampled from the surface pool")
    use_rgb: bool = Field(True, description="RGB input features; False feeds a constant 1")
    crop: bool = Field(False, description="keep scene voxels near the object (detection prior)")
    crop_factor: float = Field(0.75, gt=0, description="crop radius = factor x object diameter")
    crop_factor_start: float | None = Field(None, gt=0, description="curriculum: crop factor at step 0, moved linearly to crop_factor")
    curriculum_steps: int = Field(0, ge=0, description="steps of the crop curriculum")
    min_visib_fract: float = Field(0.1, ge=0, le=1, description="skip instances less visible")
    min_visible_points: int = Field(100, ge=1, description="skip instances with fewer mask points")
    object_ids: list[int] | None = Field(None, description="train on these objects only")
    num_workers: int = Field(0, ge=0, description="DataLoader worker processes")

    @model_validator(mode="before")
    @classmethod
    def _drop_legacy(cls, data: Any) -> Any:
        # Early run folders saved `max_scene_voxels: null` (scene_points does that job); accept them.
        if isinstance(data, dict) and data.get("max_scene_voxels", 0) is None:
            data = {k: v for k, v in data.items() if k != "max_scene_voxels"}
        return data

    @model_validator(mode="after")
    def _check_curriculum(self) -> DataConfig:
        if self.crop_factor_start is not None and not self.crop:
            raise ValueError("crop_factor_start (the curriculum) needs crop: true")
        return self

    def crop_factor_at(self, step: int) -> float:
        """The crop factor at a training step (linear curriculum from crop_factor_start)."""
        if self.crop_factor_start is None or self.curriculum_steps == 0:
            return self.crop_factor
        w = min(1.0, max(0.0, step / self.curriculum_steps))
        return (1.0 - w) * self.crop_factor_start + w * self.crop_factor


class MiningConfig(_Section):
    """Positive mining and the safety radius of negative mining."""

    tau_p_mm: float = Field(4.0, gt=0, description="tau_P: positives closer than this")
    max_positives: int = Field(1_000, ge=1, description="at most this many positives per pair")
    safety: Literal["off", "scene", "object"] = Field(
        "object", description="tau_N: off, t_scale x each cloud's diameter, or t_scale x object's"
    )
    t_scale: float = Field(0.1, ge=0)

    @field_validator("safety", mode="before")
    @classmethod
    def _yaml_off(cls, value: Any) -> Any:
        # YAML 1.1 reads a bare `off` as False.
        return "off" if value is False else value


class LossConfig(_Section):
    """The loss: the paper's hardest contrastive loss, or a two-way cross-cloud InfoNCE."""

    kind: Literal["hardest_contrastive", "infonce"] = "hardest_contrastive"
    pos_margin: float = Field(0.1, ge=0, description="m_pos")
    neg_margin: float = Field(10.0, gt=0, description="m_neg")
    pos_weight: float = Field(1.0, ge=0)
    neg_obj_weight: float = Field(0.6, ge=0)
    neg_scene_weight: float = Field(0.4, ge=0)
    negatives: Literal["within", "cross", "both"] = Field(
        "within", description="hardest negatives in the anchor's own cloud (paper), the other, or both"
    )
    scene_candidates: int = Field(10_000, ge=1, description="random scene voxels searched for negatives")
    temperature: float = Field(0.1, gt=0, description="InfoNCE temperature")
    infonce_scene_negatives: int = Field(0, ge=0, description="InfoNCE: extra random scene voxels as object->scene negatives")
    infonce_object_negatives: int = Field(
        0,
        ge=0,
        description="InfoNCE: extra random object voxels (matched or not, e.g. the hidden side) as scene->object negatives",
    )
    chunk_elements: int = Field(1 << 22, ge=1024, description="distance-matrix elements held at once")


class AugmentConfig(_Section):
    """Augmentations, each switchable."""

    resample: bool = Field(True, description="fresh V_O / V_S sampling every draw (else fixed per pair)")
    color_jitter: bool = True
    brightness: float = Field(0.2, ge=0, description="factor in [1 - b, 1 + b]")
    contrast: float = Field(0.2, ge=0, description="factor in [1 - c, 1 + c]")
    saturation: float = Field(0.2, ge=0, description="factor in [1 - s, 1 + s]")
    hue: float = Field(0.05, ge=0, le=0.5, description="shift in [-h, h] turns of the colour wheel")
    random_erasing: bool = True
    erase_prob: float = Field(0.5, ge=0, le=1)
    erase_radius_mm: float = Field(25.0, gt=0, description="rho")
    # At run time a crop is centred on the median of the detection box's points, mostly within
    # 0.3 d of the object's centre (docs/registration.md, "Re-centred detection crops").
    crop_jitter: float = Field(
        0.0, ge=0, description="crop centre moved uniformly within a ball of this many object diameters (0: the true centre)"
    )
    # A roll about the line of sight keeps the camera at the origin, so the crop shows exactly the
    # surfaces a rolled camera would see: real in-plane orientations, never an impossible view.
    view_roll_deg: float = Field(
        0.0, ge=0, le=180, description="scene rotated about the line of sight through the crop centre by U(-a, a) degrees"
    )
    object_rotation_prob: float = Field(
        0.0, ge=0, le=1, description="chance of a uniform random rotation of the object's input points (the pose compensates)"
    )


class ModelConfig(_Section):
    """The two feature networks."""

    net: UNetConfig = Field(default_factory=UNetConfig)
    shared_weights: bool = Field(False, description="one network for objects and scenes (FCGF's Siamese)")
    normalize_features: bool = Field(False, description="L2-normalise the output features")
    init_from: str | None = Field(
        None,
        description="warm start: a folder holding scene_net.safetensors and object_net.safetensors "
        "(a run folder or a model-store version) with this same architecture; ignored on --resume",
    )


class OptimConfig(_Section):
    """Optimiser and learning-rate schedule (a pure function of the step, so resuming is exact)."""

    optimizer: Literal["sgd", "adam", "adamw"] = "adamw"
    lr: float = Field(1e-3, gt=0)
    lr_min: float = Field(1e-4, ge=0, description="cosine end value")
    weight_decay: float = Field(1e-4, ge=0)
    momentum: float = Field(0.9, ge=0, lt=1, description="SGD only")
    schedule: Literal["cosine", "exponential", "constant"] = "cosine"
    gamma: float = Field(0.99, gt=0, le=1, description="exponential: factor per decay_steps")
    decay_steps: int = Field(100, ge=1, description="exponential: steps per gamma")
    warmup_steps: int = Field(0, ge=0)
    grad_clip_norm: float | None = Field(5.0, gt=0, description="None disables clipping")
    amp: bool = Field(True, description="bf16 autocast on CUDA (ignored on CPU)")


class LogConfig(_Section):
    """Logging, validation and checkpoint cadence."""

    log_every: int = Field(20, ge=1)
    val_every: int = Field(200, ge=1)
    val_pairs: int = Field(16, ge=1, description="held-out pairs scored each validation")
    val_seed: int = Field(1234, description="fixed sampling of the validation pairs")
    val_whole_scene: bool = Field(False, description="with crop training, also score the same pairs on whole scenes")
    checkpoint_every: int = Field(500, ge=1)
    tensorboard: bool = Field(True, description="also write TensorBoard scalars when installed")
    progress_bar: bool = True


class TrainConfig(_Section):
    """Everything one training run needs; saved verbatim with every run and checkpoint."""

    name: str = "fcgf6d"
    seed: int = 0
    batch_size: int = Field(8, ge=1, description="pairs per step (per process with DDP)")
    max_steps: int = Field(10_000, ge=1, description="also the length of the cosine schedule")
    device: Literal["auto", "cpu", "cuda"] = "auto"
    data: DataConfig
    mining: MiningConfig = Field(default_factory=MiningConfig)
    loss: LossConfig = Field(default_factory=LossConfig)
    augment: AugmentConfig = Field(default_factory=AugmentConfig)
    model: ModelConfig = Field(default_factory=ModelConfig)
    optim: OptimConfig = Field(default_factory=OptimConfig)
    log: LogConfig = Field(default_factory=LogConfig)

    @model_validator(mode="before")
    @classmethod
    def _derive_in_channels(cls, data: Any) -> Any:
        """`data.use_rgb` decides the input width (3 for RGB, 1 for a constant); an explicit
        `model.net.in_channels` that contradicts it is an error."""
        if not isinstance(data, dict):
            return data
        use_rgb = bool((data.get("data") or {}).get("use_rgb", True))
        want = 3 if use_rgb else 1
        model = dict(data.get("model") or {})
        net = model.get("net") or {}
        if isinstance(net, UNetConfig):
            net = net.model_dump(exclude_unset=True)
        net = dict(net)
        if "in_channels" in net and net["in_channels"] != want:
            raise ValueError(
                f"model.net.in_channels={net['in_channels']} contradicts data.use_rgb={use_rgb} "
                f"(needs {want}); drop in_channels, it follows use_rgb"
            )
        net["in_channels"] = want
        model["net"] = net
        return {**data, "model": model}


def load_config(path: str | Path, overrides: dict[str, Any] | None = None) -> TrainConfig:
    """Read and validate a YAML training config; `overrides` are merged in (nested dicts)."""
    raw = yaml.safe_load(Path(path).read_text()) or {}
    if not isinstance(raw, dict):
        raise ValueError(f"{path}: the top level must be a mapping, got {type(raw).__name__}")
    return TrainConfig.model_validate(merge_settings(raw, overrides or {}))


def config_dict(cfg: TrainConfig) -> dict[str, Any]:
    """JSON-ready dict of a config (paths as strings), the form saved with runs and manifests."""
    return cfg.model_dump(mode="json")
