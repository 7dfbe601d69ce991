"""Sparse convolutions over kernel maps, with hand-written backward passes.

Weights are ``(K, C_in, C_out)`` with offset ``k = (kx * ks + ky) * ks + kz`` (see
:func:`fcgf6d.sparse.keys.kernel_offsets`). This is spconv's KRSC weight layout
``(C_out, kx, ky, kz, C_in)`` transposed per offset: ``W[k] == W_spconv.reshape(C_out, K, C_in)
[:, k, :].T``, so an spconv backend can load the same checkpoints after a permute.

Two execution paths for a submanifold conv, chosen per call:

- gather - matmul - segment sum (the default): per block of output rows, one gather of the
  input rows of all pairs, a few ``bmm`` (each over 4 offsets of similar pair counts, padded to
  the longest) into a product buffer (the centre offset is the identity map: a plain ``mm`` on
  the rows), and ``embedding_bag(mode="sum")`` adding each output row's products. The segment
  sum replaces ``index_add_``, which is serial and slow on CPU.
- dense neighbour table (few input channels, as in the first conv, or few sites): gather a
  (rows, K * C_in) block with a zero row for missing neighbours and do one ``mm``.

Strided convs gather the 8 children of each coarse site (zero row where absent) and do one
``mm``; transposed convs do one ``mm`` on the coarse sites for all 8 offsets and select each fine
site's row. The backward passes reuse the same maps: the input gradient of a submanifold conv
is a submanifold conv with the offsets flipped and the weights transposed; strided and
transposed convs are each other's input gradient.

The autograd functions keep only the input features and the weight for the backward pass and
recompute gathers there, so training memory stays near that of the forward pass. Double
backward is not supported.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from fcgf6d.sparse.kernel_map import DownsampleMap, KernelMap

# Dense-table path when K * C_in is at most this (the first conv: 125 offsets x 3 channels). Not
# by site count: even at the deepest MinkUNet level (~100 sites) the dense path's wasted products
# (absent neighbours, ~40 % of a surface's kernel) cost more than the per-offset calls of the other.
DENSE_MAX_COLUMNS = 512
# Elements of one gathered block of the dense path (32 MB of float32).
DENSE_BLOCK_ELEMENTS = 1 << 23


def _use_dense(kmap: KernelMap, in_channels: int) -> bool:
    return kmap.kernel_volume * in_channels <= DENSE_MAX_COLUMNS


def _pad_row(x: Tensor) -> Tensor:
    return torch.cat([x, x.new_zeros((1, x.shape[1]))])


def _dense_blocks(kmap: KernelMap, in_channels: int) -> list[tuple[int, int]]:
    rows = max(1, DENSE_BLOCK_ELEMENTS // (kmap.kernel_volume * in_channels))
    return [(r, min(r + rows, kmap.n)) for r in range(0, kmap.n, rows)]


def _subm_forward(x: Tensor, w: Tensor, kmap: KernelMap) -> Tensor:
    """out[o] = sum_k x[table[o, k]] @ w[k] -> (N, C_out)."""
    out, _ = _subm_pass(x, w, kmap, flipped=False)
    assert out is not None
    return out


def _subm_pass(
    x: Tensor,
    w: Tensor,
    kmap: KernelMap,
    flipped: bool,
    compute_out: bool = True,
    feats_for_grad: Tensor | None = None,
) -> tuple[Tensor | None, Tensor | None]:
    """One pass over the map: ``out[o] = sum_k x[table[o, k]] @ v_k``.

    ``v_k = w[k]`` (forward) or ``w[K - 1 - k]^T`` (``flipped``: the input gradient, with ``x`` the
    output gradient). In the flipped pass, ``feats_for_grad`` (the forward's input features)
    also yields the weight gradient from the same gathers:
    ``grad_w[K - 1 - k] = sum_o feats[o]^T x[table[o, k]]``.

    Returns:
        ``out`` (N, C) or None when not ``compute_out``, and the weight gradient or None.
    """
    n, c_x = x.shape
    volume = kmap.kernel_volume
    c_out = w.shape[1] if flipped else w.shape[2]
    if n == 0:
        grad_w = None if feats_for_grad is None else x.new_zeros(w.shape)
        return (x.new_zeros((0, c_out)) if compute_out else None), grad_w

    if _use_dense(kmap, c_x):
        xp, table = _pad_row(x), kmap.table
        w_flat = None
        if compute_out:
            w_pass = w.flip(0).transpose(1, 2) if flipped else w
            w_flat = w_pass.reshape(-1, c_out)
        out = x.new_empty((n, c_out)) if compute_out else None
        grad_flat = None
        if feats_for_grad is not None:
            grad_flat = x.new_zeros((feats_for_grad.shape[1], volume * c_x))
        for r0, r1 in _dense_blocks(kmap, c_x):
            gathered = xp.index_select(0, table[r0:r1].reshape(-1)).view(r1 - r0, -1)
            if out is not None and w_flat is not None:
                torch.mm(gathered, w_flat, out=out[r0:r1])
            if grad_flat is not None and feats_for_grad is not None:
                grad_flat.addmm_(feats_for_grad[r0:r1].t(), gathered)
        grad_w = None
        if grad_flat is not None:
            # grad_flat[:, k] belongs to offset K - 1 - k.
            grad_w = grad_flat.view(-1, volume, c_x).permute(1, 0, 2).flip(0).contiguous()
        return out, grad_w

    centre = kmap.centre
    # Per-offset weights of this pass, (K, C_x, C_out): w[k], or w[K - 1 - k]^T when flipped.
    w_pass = w.flip(0).transpose(1, 2) if flipped else w
    feats_pad = None if feats_for_grad is None else _pad_row(feats_for_grad)
    # Weight gradient in this pass's offset order: grad_pass[k] belongs to offset K - 1 - k.
    grad_pass = None if feats_pad is None else x.new_zeros((volume, feats_pad.shape[1], c_x))
    outs = []
    for chunk in kmap.chunks():
        r0, r1 = chunk.row_start, chunk.row_end
        gathered = x.index_select(0, chunk.flat_in)
        gathered_feats = None
        if feats_pad is not None and grad_pass is not None:
            gathered_feats = feats_pad.index_select(0, chunk.flat_out)
            grad_pass[centre].addmm_(feats_pad[r0:r1].t(), x[r0:r1])
        products = x.new_empty((chunk.num_products, c_out)) if compute_out else None
        if products is not None:
            torch.mm(x[r0:r1], w_pass[centre], out=products[: r1 - r0])
        src, dst = 0, r1 - r0
        for offsets, rows in zip(chunk.groups, chunk.group_rows, strict=True):
            size = offsets.shape[0] * rows
            block = gathered[src : src + size].view(-1, rows, c_x)
            if products is not None:
                out_block = products[dst : dst + size].view(-1, rows, c_out)
                torch.bmm(block, w_pass.index_select(0, offsets), out=out_block)
            if gathered_feats is not None and grad_pass is not None:
                feats_block = gathered_feats[src : src + size].view(-1, rows, feats_pad.shape[1])
                grad_pass.index_add_(0, offsets, torch.bmm(feats_block.transpose(1, 2), block))
            src, dst = src + size, dst + size
        if products is not None:
            outs.append(F.embedding_bag(chunk.bag_idx, products, chunk.bag_offsets, mode="sum"))
    grad_w = None if grad_pass is None else grad_pass.flip(0)
    if not compute_out:
        return None, grad_w
    return (outs[0] if len(outs) == 1 else torch.cat(outs)), grad_w


def _subm_dense_weight_grad(x: Tensor, grad_out: Tensor, kmap: KernelMap) -> Tensor:
    """grad_w = x[table]^T grad_out -> (K, C_in, C_out), e.g. for the first conv (3 channels)."""
    c_in, c_out = x.shape[1], grad_out.shape[1]
    grad_flat = x.new_zeros((kmap.kernel_volume * c_in, c_out))
    xp = _pad_row(x)
    for r0, r1 in _dense_blocks(kmap, c_in):
        gathered = xp.index_select(0, kmap.table[r0:r1].reshape(-1)).view(r1 - r0, -1)
        grad_flat.addmm_(gathered.t(), grad_out[r0:r1])
    return grad_flat.view(kmap.kernel_volume, c_in, c_out)


def _subm_backward(
    x: Tensor, w: Tensor, grad_out: Tensor, kmap: KernelMap, need_x: bool, need_w: bool
) -> tuple[Tensor | None, Tensor | None]:
    # The map is symmetric (the pairs of offset -o are those of o swapped), so the input gradient
    # is a pass over the same map with flipped, transposed weights; its gathers of the output
    # gradient also give the weight gradient.
    if not need_x and need_w and _use_dense(kmap, x.shape[1]):
        return None, _subm_dense_weight_grad(x, grad_out, kmap)
    return _subm_pass(grad_out, w, kmap, flipped=True, compute_out=need_x, feats_for_grad=x if need_w else None)


def _strided_forward(x: Tensor, w: Tensor, dmap: DownsampleMap) -> Tensor:
    """Coarse out[p] = sum_k x[children[p, k]] @ w[k] -> (n_coarse, C_out)."""
    gathered = _pad_row(x).index_select(0, dmap.children.view(-1)).view(dmap.n_coarse, -1)
    return torch.mm(gathered, w.reshape(-1, w.shape[2]))


def _transposed_forward(x: Tensor, w: Tensor, dmap: DownsampleMap) -> Tensor:
    """Fine out[i] = x[parent[i]] @ w[k[i]] -> (n_fine, C_out)."""
    c_in, c_out = w.shape[1], w.shape[2]
    products = torch.mm(x, w.permute(1, 0, 2).reshape(c_in, 8 * c_out))
    return products.view(-1, c_out).index_select(0, dmap.select)


def _strided_backward(
    x: Tensor, w: Tensor, grad_out: Tensor, dmap: DownsampleMap, need_x: bool, need_w: bool
) -> tuple[Tensor | None, Tensor | None]:
    grad_x = _transposed_forward(grad_out, w.transpose(1, 2), dmap) if need_x else None
    grad_w = None
    if need_w:
        gathered = _pad_row(x).index_select(0, dmap.children.view(-1)).view(dmap.n_coarse, -1)
        grad_w = torch.mm(gathered.t(), grad_out).view(w.shape)
    return grad_x, grad_w


def _transposed_backward(
    x: Tensor, w: Tensor, grad_out: Tensor, dmap: DownsampleMap, need_x: bool, need_w: bool
) -> tuple[Tensor | None, Tensor | None]:
    grad_x = _strided_forward(grad_out, w.transpose(1, 2), dmap) if need_x else None
    grad_w = None
    if need_w:
        c_in, c_out = w.shape[1], w.shape[2]
        children = dmap.children.view(-1)
        gathered = _pad_row(grad_out).index_select(0, children).view(dmap.n_coarse, -1)
        grad_w = torch.mm(x.t(), gathered).view(c_in, 8, c_out).permute(1, 0, 2).contiguous()
    return grad_x, grad_w


def _compute_dtype(feats: Tensor, weight: Tensor) -> torch.dtype:
    """The dtype the products run in: the autocast dtype when autocast is on for the device."""
    device_type = feats.device.type
    if torch.is_autocast_enabled(device_type):
        return torch.get_autocast_dtype(device_type)
    return torch.promote_types(feats.dtype, weight.dtype)


class _MapConv(torch.autograd.Function):
    @staticmethod
    def forward(
        ctx: Any,
        feats: Tensor,
        weight: Tensor,
        kmap: object,
        forward_fn: Callable[..., Tensor],
        backward_fn: Callable[..., tuple[Tensor | None, Tensor | None]],
    ) -> Tensor:
        dtype = _compute_dtype(feats, weight)
        ctx.in_dtypes = (feats.dtype, weight.dtype)
        x, w = feats.to(dtype).contiguous(), weight.to(dtype)
        with torch.autocast(feats.device.type, enabled=False):
            out = forward_fn(x, w, kmap)
        ctx.save_for_backward(x, w)
        ctx.kmap, ctx.backward_fn = kmap, backward_fn
        return out

    @staticmethod
    def backward(ctx: Any, grad_out: Tensor) -> tuple[Tensor | None, ...]:
        x, w = ctx.saved_tensors
        grad_x, grad_w = ctx.backward_fn(
            x,
            w,
            grad_out.to(x.dtype).contiguous(),
            ctx.kmap,
            ctx.needs_input_grad[0],
            ctx.needs_input_grad[1],
        )
        feats_dtype, weight_dtype = ctx.in_dtypes
        grad_x = None if grad_x is None else grad_x.to(feats_dtype)
        grad_w = None if grad_w is None else grad_w.to(weight_dtype)
        return grad_x, grad_w, None, None, None


def _check_weight(feats: Tensor, weight: Tensor, volume: int, n_in: int) -> None:
    if feats.dim() != 2 or feats.shape[0] != n_in:
        raise ValueError(f"feats must have shape ({n_in}, C_in), got {tuple(feats.shape)}")
    if weight.dim() != 3 or weight.shape[0] != volume or weight.shape[1] != feats.shape[1]:
        raise ValueError(f"weight must have shape ({volume}, {feats.shape[1]}, C_out), got {tuple(weight.shape)}")


def submanifold_conv(feats: Tensor, weight: Tensor, kmap: KernelMap) -> Tensor:
    """Submanifold sparse conv.

    Args:
        feats: (N, C_in) features of the sites of ``kmap``.
        weight: (K, C_in, C_out), K = ``kmap.kernel_volume``.
        kmap: the submanifold kernel map.

    Returns:
        (N, C_out) features on the same sites, in the autocast dtype when autocast is on.
    """
    _check_weight(feats, weight, kmap.kernel_volume, kmap.n)
    return _MapConv.apply(feats, weight, kmap, _subm_forward, _subm_backward)


def strided_conv(feats: Tensor, weight: Tensor, dmap: DownsampleMap) -> Tensor:
    """Kernel-2 stride-2 conv: (n_fine, C_in) features, (8, C_in, C_out) -> (n_coarse, C_out)."""
    _check_weight(feats, weight, 8, dmap.n_fine)
    return _MapConv.apply(feats, weight, dmap, _strided_forward, _strided_backward)


def transposed_conv(feats: Tensor, weight: Tensor, dmap: DownsampleMap) -> Tensor:
    """Kernel-2 stride-2 transposed conv: (n_coarse, C_in), (8, C_in, C_out) -> (n_fine, C_out)."""
    _check_weight(feats, weight, 8, dmap.n_coarse)
    return _MapConv.apply(feats, weight, dmap, _transposed_forward, _transposed_backward)


def linear(feats: Tensor, weight: Tensor, bias: Tensor | None = None) -> Tensor:
    """A 1x1x1 conv: (N, C_in) @ weight[0] (C_in, C_out) (+ bias (C_out,)) -> (N, C_out)."""
    if weight.dim() != 3 or weight.shape[0] != 1 or weight.shape[1] != feats.shape[-1]:
        raise ValueError(f"weight must have shape (1, {feats.shape[-1]}, C_out), got {tuple(weight.shape)}")
    if bias is None:
        return torch.mm(feats, weight[0])
    return torch.addmm(bias, feats, weight[0])
