"""Batching voxelised clouds into one sparse tensor and computing their features in one pass."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from fcgf6d.sparse import SparseTensor


def _as_tensor(x: Tensor | object, dtype: torch.dtype, device: torch.device) -> Tensor:
    t = x if isinstance(x, Tensor) else torch.as_tensor(x)
    return t.to(device=device, dtype=dtype)


def make_sparse_batch(
    coords_list: Sequence[Tensor],
    feats_list: Sequence[Tensor],
    device: torch.device | str,
) -> SparseTensor:
    """Stack several voxelised clouds into one stride-1 sparse tensor.

    Args:
        coords_list: B tensors (or arrays) (M_i, 3) int32 voxel coordinates, unique per cloud.
        feats_list: B tensors (or arrays) (M_i, C) float32 input features (e.g. RGB in [0, 1]).
        device: where the tensor lives.

    Returns:
        SparseTensor with (sum M_i, 4) coordinates ``[i, x, y, z]``; cloud i's rows come in its
        input order, after those of clouds 0 .. i-1.
    """
    if len(coords_list) != len(feats_list):
        raise ValueError(f"got {len(coords_list)} coordinate sets but {len(feats_list)} feature sets")
    if not coords_list:
        raise ValueError("make_sparse_batch needs at least one cloud")
    device = torch.device(device)
    coords_parts, feats_parts = [], []
    channels: int | None = None
    for i, (c, f) in enumerate(zip(coords_list, feats_list, strict=True)):
        ci = _as_tensor(c, torch.int32, device)
        fi = _as_tensor(f, torch.float32, device)
        if ci.dim() != 2 or ci.shape[1] != 3:
            raise ValueError(f"coords_list[{i}] must have shape (M, 3), got {tuple(ci.shape)}")
        if fi.dim() != 2 or fi.shape[0] != ci.shape[0]:
            raise ValueError(f"feats_list[{i}] must have shape ({ci.shape[0]}, C), got {tuple(fi.shape)}")
        if channels is not None and fi.shape[1] != channels:
            raise ValueError(f"feats_list[{i}] has {fi.shape[1]} channels, cloud 0 has {channels}")
        channels = fi.shape[1]
        batch = torch.full((ci.shape[0], 1), i, dtype=torch.int32, device=device)
        coords_parts.append(torch.cat([batch, ci], dim=1))
        feats_parts.append(fi)
    return SparseTensor(torch.cat(coords_parts), torch.cat(feats_parts), stride=1)


def _autocast_dtype(device: torch.device) -> torch.dtype:
    if device.type == "cuda" and torch.cuda.is_bf16_supported():
        return torch.bfloat16
    return torch.float16


def compute_features(
    net: nn.Module,
    coords_list: Sequence[Tensor],
    feats_list: Sequence[Tensor],
    device: torch.device | str,
    autocast: bool = True,
) -> list[Tensor]:
    """Features of a batch of clouds in one network pass (no gradients).

    The network's train/eval mode is left as it is (use ``net.eval()`` for inference).

    Args:
        net: a network mapping a stride-1 SparseTensor to per-site features (e.g. a MinkUNet),
            already on ``device``.
        coords_list: B (M_i, 3) int32 voxel coordinates.
        feats_list: B (M_i, C) float32 input features.
        device: the device to run on.
        autocast: on CUDA run in bf16 (fp16 where bf16 is unsupported); ignored on CPU (fp32).

    Returns:
        B tensors (M_i, out_channels) float32 on ``device``, rows in each cloud's input order.
    """
    device = torch.device(device)
    x = make_sparse_batch(coords_list, feats_list, device)
    use_autocast = autocast and device.type == "cuda"
    with torch.no_grad(), torch.autocast(device.type, dtype=_autocast_dtype(device), enabled=use_autocast):
        out = net(x)
    counts = [int(c.shape[0]) for c in coords_list]
    return list(torch.split(out.feats.float(), counts))
