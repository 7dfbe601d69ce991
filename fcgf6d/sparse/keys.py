"""Coordinate hashing and the sorted coordinate set of one tensor stride.

A voxel coordinate ``[b, x, y, z]`` is packed into one int64 key: 15 bits of batch index and
16 bits per spatial axis (offset by 2**15 so negative coordinates work). Because every field stays
inside its bit range, the key of a neighbour is ``key + delta(offset)``, and the sites of one
``(b, x, y)`` column are consecutive in key order; kernel maps are built from vectorised
``torch.searchsorted`` look-ups in the sorted keys (see :mod:`fcgf6d.sparse.kernel_map`).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

_AXIS_BITS = 16
_AXIS_OFFSET = 1 << (_AXIS_BITS - 1)
_MAX_BATCH = (1 << 15) - 1
# Neighbour look-ups at the coarsest stride reach at most a few hundred voxels away; the margin
# keeps `key + delta` from leaving a field.
_MARGIN = 256
COORD_MIN = -_AXIS_OFFSET + _MARGIN
COORD_MAX = _AXIS_OFFSET - 1 - _MARGIN


def pack_keys(coords: Tensor) -> Tensor:
    """Pack voxel coordinates into sortable int64 keys.

    Args:
        coords: (N, 4) integer tensor ``[b, x, y, z]``, ``0 <= b < 2**15`` and spatial coordinates
            in ``[COORD_MIN, COORD_MAX]``.

    Returns:
        (N,) int64 keys, ordered by batch, then x, y, z.
    """
    if coords.dim() != 2 or coords.shape[1] != 4:
        raise ValueError(f"coords must have shape (N, 4) [b, x, y, z], got {tuple(coords.shape)}")
    c = coords.long()
    if c.numel() > 0:
        b_min, b_max = int(c[:, 0].min()), int(c[:, 0].max())
        s_min, s_max = int(c[:, 1:].min()), int(c[:, 1:].max())
        if b_min < 0 or b_max > _MAX_BATCH:
            raise ValueError(f"batch index must be in [0, {_MAX_BATCH}], got [{b_min}, {b_max}]")
        if s_min < COORD_MIN or s_max > COORD_MAX:
            raise ValueError(f"voxel coordinates must be in [{COORD_MIN}, {COORD_MAX}], got [{s_min}, {s_max}]")
    shifted = c[:, 1:] + _AXIS_OFFSET
    return (c[:, 0] << (3 * _AXIS_BITS)) | (shifted[:, 0] << (2 * _AXIS_BITS)) | (shifted[:, 1] << _AXIS_BITS) | shifted[:, 2]


def unpack_keys(keys: Tensor) -> Tensor:
    """Inverse of :func:`pack_keys`: (N,) int64 keys -> (N, 4) int32 ``[b, x, y, z]``."""
    mask = (1 << _AXIS_BITS) - 1
    b = keys >> (3 * _AXIS_BITS)
    x = ((keys >> (2 * _AXIS_BITS)) & mask) - _AXIS_OFFSET
    y = ((keys >> _AXIS_BITS) & mask) - _AXIS_OFFSET
    z = (keys & mask) - _AXIS_OFFSET
    return torch.stack([b, x, y, z], dim=1).to(torch.int32)


def kernel_offsets(kernel_size: int, device: torch.device | str = "cpu") -> Tensor:
    """Offsets of a cubic kernel, in voxels of the current stride.

    Offset ``k = (kx * ks + ky) * ks + kz`` is ``(kx, ky, kz) - ks // 2`` for an odd kernel and
    ``(kx, ky, kz)`` (each 0 or 1) for kernel 2.

    Returns:
        (ks**3, 3) int64.
    """
    if kernel_size < 1:
        raise ValueError(f"kernel_size must be >= 1, got {kernel_size}")
    r = torch.arange(kernel_size, device=device)
    grid = torch.stack(torch.meshgrid(r, r, r, indexing="ij"), dim=-1).reshape(-1, 3)
    if kernel_size % 2 == 1:
        grid = grid - kernel_size // 2
    return grid


def offset_deltas(offsets: Tensor) -> Tensor:
    """Key difference of each (K, 3) int64 spatial offset -> (K,) int64."""
    return (offsets[:, 0] << (2 * _AXIS_BITS)) + (offsets[:, 1] << _AXIS_BITS) + offsets[:, 2]


@dataclass(frozen=True)
class CoordinateSet:
    """The active sites at one tensor stride.

    Attributes:
        coords: (N, 4) int32 ``[b, x, y, z]``, spatial coordinates multiples of the stride.
        keys: (N,) int64 packed keys in row order.
        sorted_keys: (N,) int64 ascending.
        order: (N,) int64 rows such that ``keys[order] == sorted_keys``.
        rows_sorted: True when the rows already are in key order (``order`` is the identity).
    """

    coords: Tensor
    keys: Tensor
    sorted_keys: Tensor
    order: Tensor
    rows_sorted: bool = False

    @staticmethod
    def from_coords(coords: Tensor) -> CoordinateSet:
        keys = pack_keys(coords)
        sorted_keys, order = torch.sort(keys)
        if sorted_keys.numel() > 1 and bool((sorted_keys[1:] == sorted_keys[:-1]).any()):
            raise ValueError("coordinates contain duplicate [b, x, y, z] rows; voxelise first")
        rows_sorted = bool(torch.equal(order, torch.arange(order.shape[0], device=order.device)))
        return CoordinateSet(coords.to(torch.int32), keys, sorted_keys, order, rows_sorted)

    @staticmethod
    def from_sorted_keys(sorted_keys: Tensor) -> CoordinateSet:
        """A set whose rows are the given ascending, unique (N,) int64 keys."""
        order = torch.arange(sorted_keys.shape[0], device=sorted_keys.device)
        return CoordinateSet(unpack_keys(sorted_keys), sorted_keys, sorted_keys, order, True)

    def __len__(self) -> int:
        return int(self.keys.shape[0])

    def lookup(self, query: Tensor) -> tuple[Tensor, Tensor]:
        """Find packed keys among this set's sites.

        Args:
            query: (...,) int64 keys.

        Returns:
            ``found`` (...,) bool and ``rows`` (...,) int64 (valid where found).
        """
        n = self.sorted_keys.shape[0]
        if n == 0:
            return torch.zeros_like(query, dtype=torch.bool), torch.zeros_like(query)
        pos = torch.searchsorted(self.sorted_keys, query).clamp_(max=n - 1)
        found = self.sorted_keys[pos] == query
        return found, self.order[pos]
