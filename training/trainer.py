"""The FCGF6D training loop: one process, or several under torchrun (DistributedDataParallel).

`train(cfg, run_dir)` runs until `cfg.max_steps` (or a step / time limit), writing the run folder
described in `training.checkpoint`. Everything random is a function of (seed, step, rank): the
data stream (`training.data`), the loss's negative candidates and the learning rate, so a resumed
run continues the same stream from its saved step.
"""

from __future__ import annotations

import json
import math
import os
import time
import warnings
from collections import defaultdict
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from torch.utils.data import DataLoader

from fcgf6d.features import make_sparse_batch
from fcgf6d.nets import FeaturePair
from fcgf6d.sparse import BatchNorm, SparseTensor
from training.checkpoint import latest_checkpoint, load_checkpoint, load_networks, save_checkpoint, write_run_files
from training.config import OptimConfig, TrainConfig
from training.data import DrawKey, InfiniteDrawSampler, PairDataset, PairSample
from training.loss import LossPair, compute_loss
from training.validation import MatchScore, score_pairs

__all__ = [
    "DistContext",
    "TrainResult",
    "build_optimizer",
    "convert_sync_batchnorm",
    "learning_rate",
    "run_training",
    "train",
]


@dataclass(frozen=True)
class DistContext:
    """Where this process runs: rank, world size and its device."""

    rank: int
    world_size: int
    device: torch.device

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def init_distributed(device_pref: str) -> DistContext:
    """Join the torchrun process group when WORLD_SIZE > 1 (NCCL on CUDA, gloo on CPU)."""
    cuda = device_pref == "cuda" or (device_pref == "auto" and torch.cuda.is_available())
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    device = torch.device("cuda", local) if cuda else torch.device("cpu")
    if cuda:
        torch.cuda.set_device(device)
    if world > 1 and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if cuda else "gloo", rank=rank, world_size=world)
    return DistContext(rank, world, device)


class SparseSyncBatchNorm(nn.SyncBatchNorm):
    """SyncBatchNorm over the active sites of a SparseTensor (statistics across all ranks)."""

    def forward(self, x: SparseTensor) -> SparseTensor:  # type: ignore[override]
        return x.replace_feats(super().forward(x.feats))


def convert_sync_batchnorm(module: nn.Module) -> nn.Module:
    """Replace every sparse `BatchNorm` by `SparseSyncBatchNorm` (torch's own converter would
    drop the SparseTensor wrapper), keeping weights and running statistics."""
    for name, child in module.named_children():
        if isinstance(child, BatchNorm):
            sync = SparseSyncBatchNorm(child.num_features, child.eps, child.momentum, child.affine, child.track_running_stats)
            sync.load_state_dict(child.state_dict())
            sync.train(child.training)
            setattr(module, name, sync)
        else:
            convert_sync_batchnorm(child)
    return module


def learning_rate(step: int, cfg: OptimConfig, total_steps: int) -> float:
    """Learning rate at `step`: linear warm-up, then cosine (lr -> lr_min over total_steps),
    exponential (x gamma every decay_steps) or constant."""
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    if cfg.schedule == "cosine":
        w = min(1.0, (step - cfg.warmup_steps) / max(1, total_steps - cfg.warmup_steps))
        return cfg.lr_min + 0.5 * (cfg.lr - cfg.lr_min) * (1.0 + math.cos(math.pi * w))
    if cfg.schedule == "exponential":
        return cfg.lr * cfg.gamma ** ((step - cfg.warmup_steps) / cfg.decay_steps)
    return cfg.lr


def build_optimizer(params: Iterator[nn.Parameter], cfg: OptimConfig) -> torch.optim.Optimizer:
    """SGD (momentum), Adam or AdamW with the configured lr and weight decay."""
    params = list(params)
    if cfg.optimizer == "sgd":
        return torch.optim.SGD(params, lr=cfg.lr, momentum=cfg.momentum, weight_decay=cfg.weight_decay)
    if cfg.optimizer == "adam":
        return torch.optim.Adam(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    return torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)


def _seed(*parts: int) -> int:
    return int(np.random.SeedSequence([int(p) for p in parts]).generate_state(1)[0])


def _loss_pairs(batch: list[PairSample], fo: torch.Tensor, fs: torch.Tensor, device: torch.device) -> list[LossPair]:
    fo_list = torch.split(fo, [p.obj_coords.shape[0] for p in batch])
    fs_list = torch.split(fs, [p.scene_coords.shape[0] for p in batch])
    return [
        LossPair(
            obj_feats=a,
            scene_feats=b,
            obj_points_mm=torch.from_numpy(p.obj_points_mm).to(device),
            scene_points_mm=torch.from_numpy(p.scene_points_mm).to(device),
            positives=torch.from_numpy(p.positives).to(device),
            radius_obj_mm=p.radius_obj_mm,
            radius_scene_mm=p.radius_scene_mm,
        )
        for p, a, b in zip(batch, fo_list, fs_list, strict=True)
    ]


class _Logger:
    """train_log.jsonl (every rank-0 record), TensorBoard scalars when available, console lines."""

    def __init__(self, run_dir: Path, tensorboard: bool, bar: Any) -> None:
        self.path = run_dir / "train_log.jsonl"
        self.bar = bar
        self.writer = None
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter

                self.writer = SummaryWriter(str(run_dir / "tensorboard"))
            except ImportError:  # the tensorboard package is optional; the JSONL log is always there
                self.writer = None

    def record(self, kind: str, step: int, values: dict[str, float]) -> None:
        with self.path.open("a") as f:
            f.write(json.dumps({"kind": kind, "step": step, "time": time.time(), **values}) + "\n")
        if self.writer is not None:
            for key, value in values.items():
                self.writer.add_scalar(f"{kind}/{key}", value, step)
        text = " ".join(f"{k}={v:.4g}" for k, v in values.items())
        line = f"[{kind} {step}] {text}"
        if self.bar is not None:
            self.bar.write(line)
        else:
            print(line, flush=True)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


def _validation_pairs(cfg: TrainConfig, crop: bool | None = None) -> list[PairSample]:
    """Fixed held-out pairs (no augmentation, fixed sampling), cropped as in training unless
    `crop` says otherwise (at the curriculum's final crop factor)."""
    if cfg.data.val_dir is None:
        return []
    ds = PairDataset(cfg.data.val_dir, cfg, seed=cfg.log.val_seed, augment=False, crop=crop)
    rng = np.random.default_rng(cfg.log.val_seed)
    chosen = np.sort(rng.choice(len(ds), size=min(cfg.log.val_pairs, len(ds)), replace=False))
    return [ds[DrawKey(int(i), 0, cfg.max_steps)] for i in chosen]


@dataclass
class TrainResult:
    """What a training call leaves: the run folder, this rank's model and the last step."""

    run_dir: Path
    model: FeaturePair
    step: int
    last_val: MatchScore | None


def train(
    cfg: TrainConfig,
    run_dir: str | Path,
    resume: bool = False,
    max_steps: int | None = None,
    minutes: float | None = None,
) -> Path:
    """Train (or resume) a run; returns the run folder.

    Args:
        max_steps: stop at this step (default `cfg.max_steps`); the schedule keeps `cfg.max_steps`.
        minutes: stop (with a checkpoint) after this much wall time; resume later with resume=True.
    """
    return run_training(cfg, run_dir, resume, max_steps, minutes).run_dir


def run_training(
    cfg: TrainConfig,
    run_dir: str | Path,
    resume: bool = False,
    max_steps: int | None = None,
    minutes: float | None = None,
) -> TrainResult:
    """`train`, returning this process's model too (used by tests and notebooks)."""
    ctx = init_distributed(cfg.device)
    run_dir = Path(run_dir)
    if ctx.is_main:
        run_dir.mkdir(parents=True, exist_ok=True)
    stop_step = min(cfg.max_steps if max_steps is None else max_steps, cfg.max_steps)
    torch.manual_seed(cfg.seed)  # identical initial weights on every rank
    model = FeaturePair(cfg.model.net, cfg.model.shared_weights)
    checkpoint = latest_checkpoint(run_dir) if resume else None
    if cfg.model.init_from is not None and checkpoint is None:  # warm start, same weights on every rank
        try:
            load_networks(model, cfg.model.init_from, "cpu")
        except (FileNotFoundError, ValueError) as exc:
            raise type(exc)(f"model.init_from: {exc}") from exc
    if ctx.world_size > 1 and ctx.device.type == "cuda":
        model = convert_sync_batchnorm(model)
    model.to(ctx.device)
    optimizer = build_optimizer(model.parameters(), cfg.optim)
    start_step = 0
    if checkpoint is not None:
        state = load_checkpoint(checkpoint, model, optimizer, ctx.device)
        start_step = int(state["step"])
        if state["config"]["model"] != cfg.model.model_dump(mode="json"):
            raise ValueError(f"{checkpoint}: the checkpoint's model config differs from this config")
    elif resume and ctx.is_main:
        warnings.warn(f"{run_dir}: no checkpoint to resume from, starting at step 0", stacklevel=2)
    net: nn.Module = model
    if ctx.world_size > 1:
        net = nn.parallel.DistributedDataParallel(model, device_ids=[ctx.device.index] if ctx.device.type == "cuda" else None)

    dataset = PairDataset(cfg.data.train_dir, cfg, seed=cfg.seed)
    sampler = InfiniteDrawSampler(len(dataset), cfg.batch_size, cfg.seed, ctx.rank, ctx.world_size, start_step)
    loader = DataLoader(
        dataset,
        batch_size=cfg.batch_size,
        sampler=sampler,
        collate_fn=list,
        num_workers=cfg.data.num_workers,
        worker_init_fn=_worker_init,
        persistent_workers=cfg.data.num_workers > 0,
        prefetch_factor=2 if cfg.data.num_workers else None,
    )
    val_pairs = _validation_pairs(cfg) if ctx.is_main else []
    whole_scene_val = ctx.is_main and cfg.data.crop and cfg.log.val_whole_scene
    val_scenes = _validation_pairs(cfg, crop=False) if whole_scene_val else []

    bar = None
    if ctx.is_main and cfg.log.progress_bar:
        from tqdm import tqdm

        bar = tqdm(total=stop_step, initial=start_step, desc=cfg.name, unit="step", dynamic_ncols=True)
    logger = _Logger(run_dir, cfg.log.tensorboard, bar) if ctx.is_main else None
    autocast = cfg.optim.amp and ctx.device.type == "cuda"
    deadline = time.monotonic() + 60.0 * minutes if minutes else None

    last_val: list[MatchScore] = []

    def validate(step: int) -> None:
        if not val_pairs or logger is None:
            return
        score = score_pairs(
            model, val_pairs, ctx.device, cfg.data.voxel_mm, cfg.model.normalize_features, batch_size=cfg.batch_size, autocast=autocast
        )
        values = score.as_dict()
        if val_scenes:
            whole = score_pairs(
                model, val_scenes, ctx.device, cfg.data.voxel_mm, cfg.model.normalize_features, batch_size=cfg.batch_size, autocast=autocast
            )
            values.update(whole.as_dict("val_scene_"))
        logger.record("val", step, values)
        last_val[:] = [score]

    def checkpoint_now(step: int) -> None:
        if ctx.is_main:
            write_run_files(run_dir, model, cfg, step)
            save_checkpoint(run_dir, model, optimizer, cfg, step)
        if ctx.world_size > 1:
            dist.barrier()

    if start_step == 0 and ctx.is_main:
        validate(0)  # the untrained network: the baseline every later share is compared with
    model.train()
    sums: dict[str, float] = defaultdict(float)
    window_start, window_cpu, window_steps = time.perf_counter(), time.process_time(), 0
    step = start_step
    batches = iter(loader)
    while step < stop_step:
        batch: list[PairSample] = next(batches)
        lr = learning_rate(step, cfg.optim, cfg.max_steps)
        for group in optimizer.param_groups:
            group["lr"] = lr
        obj = make_sparse_batch([p.obj_coords for p in batch], [p.obj_feats for p in batch], ctx.device)
        scene = make_sparse_batch([p.scene_coords for p in batch], [p.scene_feats for p in batch], ctx.device)
        with torch.autocast(ctx.device.type, dtype=torch.bfloat16, enabled=autocast):
            fo, fs = net(obj, scene)
        fo, fs = fo.feats.float(), fs.feats.float()
        if cfg.model.normalize_features:
            fo, fs = nn.functional.normalize(fo, dim=1), nn.functional.normalize(fs, dim=1)
        generator = torch.Generator().manual_seed(_seed(cfg.seed, step, ctx.rank))
        terms = compute_loss(_loss_pairs(batch, fo, fs, ctx.device), cfg.loss, generator)
        optimizer.zero_grad(set_to_none=True)
        terms.total.backward()
        if cfg.optim.grad_clip_norm is not None:
            sums["grad_norm"] += float(nn.utils.clip_grad_norm_(model.parameters(), cfg.optim.grad_clip_norm))
        optimizer.step()
        step += 1
        window_steps += 1
        for key, value in terms.parts.items():
            sums[key] += value
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{terms.parts['loss']:.3f}")
        if logger is not None and (step % cfg.log.log_every == 0 or step == stop_step):
            elapsed = time.perf_counter() - window_start
            values = {k: v / window_steps for k, v in sums.items()}
            values.update(
                lr=lr, steps_per_s=window_steps / max(elapsed, 1e-9), cpu_s_per_step=(time.process_time() - window_cpu) / window_steps
            )
            logger.record("train", step, values)
            sums.clear()
            window_start, window_cpu, window_steps = time.perf_counter(), time.process_time(), 0
        out_of_time = deadline is not None and time.monotonic() > deadline
        if ctx.world_size > 1 and deadline is not None:  # every rank stops at the same step
            flag = torch.tensor([float(out_of_time)], device=ctx.device)
            dist.all_reduce(flag, op=dist.ReduceOp.MAX)
            out_of_time = bool(flag.item())
        if ctx.is_main and (step % cfg.log.val_every == 0 or step == stop_step or out_of_time):
            validate(step)
        if step % cfg.log.checkpoint_every == 0 or step == stop_step or out_of_time:
            checkpoint_now(step)
        if out_of_time:
            break
    if step == start_step:  # nothing to do (already at stop_step): still leave the deliverables
        checkpoint_now(step)
    if bar is not None:
        bar.close()
    if logger is not None:
        logger.close()
    return TrainResult(run_dir, model, step, last_val[0] if last_val else None)


def _worker_init(_: int) -> None:
    torch.set_num_threads(1)  # workers share the CPU with the training process
