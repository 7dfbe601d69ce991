"""Kernel maps: which input site feeds which output site through which kernel offset.

Submanifold maps are built in key order: the sites of one ``(b, x, y)`` column are consecutive
among the sorted keys, so one ``torch.searchsorted`` per column of the kernel (9 for kernel 3,
25 for kernel 5) finds the first candidate and the next ``ks`` sorted keys are checked for the
``ks`` z offsets. A map is stored as a dense (N, K) table of input rows, from which the
execution plans of :mod:`fcgf6d.sparse.functional` are derived once and cached.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from fcgf6d.sparse.keys import _MARGIN, CoordinateSet, kernel_offsets, offset_deltas, pack_keys

# Pairs per chunk of the gather - matmul - segment-sum path: bounds its temporary buffers
# (pairs x channels floats, 3 MB at 96 channels) whatever the cloud size, so they stay in cache;
# 8k-16k measured best among 2k-64k for MinkUNet34 at 20k-50k voxels.
PAIRS_PER_CHUNK = 1 << 13
# Non-centre offsets batched into one bmm (their pair lists padded to the longest); in each chunk
# offsets are grouped by similar pair counts so that little padding is computed (~5 %).
OFFSETS_PER_GROUP = 4


@dataclass(frozen=True)
class ChunkPlan:
    """Execution plan of one block of output rows of a submanifold conv.

    Product buffer layout: the centre offset's products (one per row: the centre pairs are the
    rows themselves and are not gathered), then for each offset group ``g`` a
    ``(len(groups[g]), group_rows[g])`` block of pair slots, each offset's pairs first (rows
    ascending) and padding after. The gather buffer has the same layout without the centre block.

    Attributes:
        row_start, row_end: the output rows ``[row_start, row_end)``.
        groups: (len(g),) int64 offset indices of each group (offsets with pairs only).
        group_rows: per group, the padded pair count of its offsets.
        flat_in: (G,) int64 input row of each gather slot (row 0 in padding slots, whose
            products are never read).
        flat_out: (G,) int64 output row of each gather slot (``N`` in padding slots: the zero
            row of padded features, for the weight gradient).
        bag_idx: (P,) int64 product slots of the pairs, grouped by output row.
        bag_offsets: (n,) int64 start of each output row's group in ``bag_idx``.
        num_products: rows of the product buffer.
    """

    row_start: int
    row_end: int
    groups: tuple[Tensor, ...]
    group_rows: tuple[int, ...]
    flat_in: Tensor
    flat_out: Tensor
    bag_idx: Tensor
    bag_offsets: Tensor
    num_products: int


class KernelMap:
    """Map of a submanifold conv (output sites = input sites) on one coordinate set.

    Attributes:
        table: (N, K) int32, ``table[o, k]`` is the input row at ``coords[o] + stride * offset_k``
            or ``N`` where there is no site (the index of a zero row appended to the features,
            so the table gathers directly).
        kernel_size: odd kernel size.
        stride: tensor stride of the sites.
    """

    def __init__(self, table: Tensor, kernel_size: int, stride: int) -> None:
        if table.dim() != 2 or table.shape[1] != kernel_size**3:
            raise ValueError(f"table must have shape (N, {kernel_size**3}), got {tuple(table.shape)}")
        self.table = table
        self.kernel_size = kernel_size
        self.stride = stride
        self._cache: dict[str, object] = {}

    @property
    def n(self) -> int:
        return int(self.table.shape[0])

    @property
    def kernel_volume(self) -> int:
        return int(self.table.shape[1])

    @property
    def centre(self) -> int:
        return self.kernel_volume // 2

    def pairs(self, k: int) -> tuple[Tensor, Tensor]:
        """(in_idx, out_idx) int64 of offset k, output rows ascending."""
        out_idx = torch.nonzero(self.table[:, k] < self.n).squeeze(1)
        return self.table[out_idx, k].long(), out_idx

    def num_pairs(self) -> int:
        return int((self.table < self.n).sum())

    def chunks(self) -> tuple[ChunkPlan, ...]:
        """Execution plans of the gather - matmul - segment-sum path, built once."""
        if "chunks" not in self._cache:
            self._cache["chunks"] = _build_chunks(self.table, self.centre, PAIRS_PER_CHUNK)
        return self._cache["chunks"]  # type: ignore[return-value]


def _build_chunks(table: Tensor, centre: int, pairs_per_chunk: int) -> tuple[ChunkPlan, ...]:
    n, volume = table.shape
    device = table.device
    valid = table < n
    per_row = valid.sum(1)
    cum = per_row.cumsum(0)
    total = int(cum[-1]) if n else 0
    n_chunks = max(1, math.ceil(total / pairs_per_chunk))
    cuts = torch.searchsorted(cum, torch.arange(1, n_chunks, device=device) * pairs_per_chunk)
    bounds = sorted({0, n, *[int(c) + 1 for c in cuts.tolist() if int(c) + 1 < n]})
    # Per-offset pair counts of every chunk from one cumulative sum over the rows.
    csum = valid.cumsum(0)
    ends = torch.tensor(bounds[1:], device=device) - 1
    at_end = csum.index_select(0, ends)
    at_start = torch.cat([torch.zeros_like(at_end[:1]), at_end[:-1]])
    counts_all = (at_end - at_start).tolist()
    chunk_of_row = torch.repeat_interleave(torch.arange(len(bounds) - 1, device=device), torch.tensor(bounds, device=device).diff())
    # Product-buffer slot of the first pair of each (chunk, offset), and the offset groups.
    base = []
    layouts = []
    for c, (r0, r1) in enumerate(zip(bounds[:-1], bounds[1:], strict=True)):
        counts = counts_all[c]
        others = [k for k in range(volume) if k != centre and counts[k]]
        others.sort(key=lambda k: -counts[k])
        step = OFFSETS_PER_GROUP
        groups = [others[i : i + step] for i in range(0, len(others), step)]
        chunk_base = [0] * volume
        group_rows = []
        cursor = r1 - r0
        for group in groups:
            rows = counts[group[0]]  # the largest: offsets are sorted by count
            group_rows.append(rows)
            for slot, k in enumerate(group):
                chunk_base[k] = cursor + slot * rows
            cursor += len(group) * rows
        base.append(chunk_base)
        layouts.append((groups, group_rows, cursor))
    # Slot of every pair: its chunk's offset base + its rank among the chunk's rows.
    rank = csum - 1 - at_start.index_select(0, chunk_of_row)
    pos = torch.tensor(base, device=device).index_select(0, chunk_of_row) + rank
    flat = torch.nonzero(valid.view(-1)).squeeze(1)  # row-major: grouped by output row
    slots = pos.view(-1)[flat]
    in_rows = table.view(-1)[flat].long()
    out_rows = torch.div(flat, volume, rounding_mode="floor")
    pair_bounds = [0] + cum.index_select(0, ends).tolist()
    starts = cum - per_row
    chunks = []
    for c, (r0, r1) in enumerate(zip(bounds[:-1], bounds[1:], strict=True)):
        groups, group_rows, num_products = layouts[c]
        p0, p1 = pair_bounds[c], pair_bounds[c + 1]
        bag_idx = slots[p0:p1]
        # Gather rows per product slot; the centre block and padding slots are sliced off or
        # point at row 0 (inputs) / the zero row N (outputs, for the weight gradient).
        slot_in = torch.zeros(num_products, dtype=torch.long, device=device)
        slot_in[bag_idx] = in_rows[p0:p1]
        slot_out = torch.full((num_products,), n, dtype=torch.long, device=device)
        slot_out[bag_idx] = out_rows[p0:p1]
        chunks.append(
            ChunkPlan(
                row_start=r0,
                row_end=r1,
                groups=tuple(torch.tensor(g, device=device) for g in groups),
                group_rows=tuple(group_rows),
                flat_in=slot_in[r1 - r0 :],
                flat_out=slot_out[r1 - r0 :],
                bag_idx=bag_idx,
                bag_offsets=starts[r0:r1] - p0,
                num_products=num_products,
            )
        )
    return tuple(chunks)


def build_submanifold_map(cset: CoordinateSet, kernel_size: int, stride: int) -> KernelMap:
    """The submanifold conv map with an odd ``kernel_size`` on the sites of ``cset``.

    Only the kernel columns up to the centre one are looked up; the pairs of the mirrored
    columns are the same pairs swapped (offset ``-o`` has the pairs of ``o`` reversed).
    """
    if kernel_size < 1 or kernel_size % 2 == 0:
        raise ValueError(f"submanifold conv needs an odd kernel size, got {kernel_size}")
    if stride < 1 or stride & (stride - 1):
        raise ValueError(f"stride must be a power of two, got {stride}")
    radius = kernel_size // 2
    if 2 * radius * stride >= 2 * _MARGIN:
        raise ValueError(f"kernel {kernel_size} at stride {stride} reaches too far")
    n = len(cset)
    device = cset.keys.device
    volume = kernel_size**3
    rows = torch.arange(n, device=device)
    if kernel_size == 1 or n == 0:
        table = torch.full((n, volume), n, dtype=torch.int32, device=device)
        table[:, volume // 2] = rows.to(torch.int32)
        return KernelMap(table, kernel_size, stride)
    keys = cset.sorted_keys
    # Kernel columns (dx, dy) at their lowest z offset: offset index k = column * ks + kz.
    offsets = kernel_offsets(kernel_size, device).view(kernel_size**2, kernel_size, 3)
    columns = offsets[:, 0] * stride
    lowest = offset_deltas(columns)
    centre_column = kernel_size**2 // 2
    window = torch.arange(kernel_size, device=device)
    shift = stride.bit_length() - 1
    # Built in key order, where both the direct and the mirrored writes move forward through the
    # table (cache friendly); invalid candidates are written to one extra slot.
    dump = n * volume
    table = torch.full((n * volume + 1,), n, dtype=torch.int32, device=device)
    out_pos = rows.unsqueeze(1).expand(n, kernel_size)
    out_base = out_pos * volume
    out_pos32 = out_pos.to(torch.int32)
    for column in range(centre_column + 1):
        start = keys + lowest[column]
        cand = torch.searchsorted(keys, start).unsqueeze(1) + window
        valid = cand < n
        cand.clamp_(max=n - 1)
        # Keys of another (b, x, y) column differ by more than the window (see keys._MARGIN).
        dz = keys[cand] - start.unsqueeze(1)
        valid &= dz <= 2 * radius * stride
        k = (dz >> shift) + column * kernel_size
        table[torch.where(valid, out_base + k, dump)] = cand.to(torch.int32)
        if column != centre_column:
            table[torch.where(valid, cand * volume + (volume - 1 - k), dump)] = out_pos32
    table = table[:dump].view(n, volume)
    if not cset.rows_sorted:
        # Row r is sorted position inverse[r]; entries are sorted positions -> rows (n stays n).
        order = cset.order
        inverse = torch.empty_like(order)
        inverse[order] = rows
        row_of = torch.cat([order, order.new_full((1,), n)]).to(torch.int32)
        table = row_of[table.index_select(0, inverse).long()]
    return KernelMap(table, kernel_size, stride)


@dataclass(frozen=True)
class DownsampleMap:
    """Map between the sites at stride s (fine) and 2s (coarse) of a kernel-2 stride-2 conv.

    Fine site i lies in coarse cell ``parent[i]`` at offset ``k[i] = 4 * bx + 2 * by + bz``,
    ``b = (c - parent) / s`` in {0, 1}.

    Attributes:
        select: (n_fine,) int64 ``parent * 8 + k``.
        children: (n_coarse, 8) int64 fine row per offset, ``n_fine`` where there is none.
        n_fine, n_coarse: site counts.
    """

    select: Tensor
    children: Tensor
    n_fine: int
    n_coarse: int


def build_downsample_map(cset: CoordinateSet, stride: int) -> tuple[CoordinateSet, DownsampleMap]:
    """Coarsen ``cset`` (sites at ``stride``) by 2: coarse sites ``unique(floor(c / 2s) * 2s)``.

    Returns:
        The coarse coordinate set (rows in key order) and the map.
    """
    coords = cset.coords.long()
    parent = coords.clone()
    parent[:, 1:] = torch.div(coords[:, 1:], 2 * stride, rounding_mode="floor") * (2 * stride)
    coarse_keys, inverse = torch.unique(pack_keys(parent), sorted=True, return_inverse=True)
    coarse = CoordinateSet.from_sorted_keys(coarse_keys)
    bits = torch.div(coords[:, 1:] - parent[:, 1:], stride, rounding_mode="floor")
    offset = bits[:, 0] * 4 + bits[:, 1] * 2 + bits[:, 2]
    select = inverse * 8 + offset
    n_fine, n_coarse = len(cset), len(coarse)
    children = torch.full((n_coarse * 8,), n_fine, dtype=torch.long, device=coords.device)
    children[select] = torch.arange(n_fine, device=coords.device)
    return coarse, DownsampleMap(select, children.view(n_coarse, 8), n_fine, n_coarse)
