"""The sparse voxel tensor: active sites, their features, the tensor stride and the cache."""

from __future__ import annotations

import torch
from torch import Tensor

from fcgf6d.sparse.manager import CoordinateManager


class SparseTensor:
    """Features on the active voxels of one or several clouds.

    Attributes:
        coords: (N, 4) int32 ``[b, x, y, z]``; spatial coordinates are voxel indices at stride 1
            and multiples of ``stride`` at coarser strides (MinkowskiEngine's convention).
        feats: (N, C) features, row i belongs to ``coords[i]``.
        stride: the tensor stride (a power of two).
        manager: the coordinate manager shared by every tensor derived from the same input; it
            caches coordinate sets and kernel maps.
    """

    __slots__ = ("coords", "feats", "stride", "manager")

    def __init__(
        self,
        coords: Tensor,
        feats: Tensor,
        stride: int = 1,
        manager: CoordinateManager | None = None,
    ) -> None:
        """Wrap coordinates and features; builds a new manager when ``manager`` is None.

        Args:
            coords: (N, 4) integer ``[b, x, y, z]``, unique rows.
            feats: (N, C) float features on the same device.
            stride: tensor stride of ``coords``.
            manager: an existing manager whose coordinate set at ``stride`` is ``coords``
                (used by the layers; pass None for new coordinates).
        """
        if coords.dim() != 2 or coords.shape[1] != 4:
            raise ValueError(f"coords must have shape (N, 4) [b, x, y, z], got {tuple(coords.shape)}")
        if feats.dim() != 2 or feats.shape[0] != coords.shape[0]:
            raise ValueError(f"feats must have shape ({coords.shape[0]}, C), got {tuple(feats.shape)}")
        if coords.device != feats.device:
            raise ValueError(f"coords on {coords.device} but feats on {feats.device}")
        if coords.dtype.is_floating_point:
            raise ValueError(f"coords must be an integer tensor, got {coords.dtype}")
        coords = coords.to(torch.int32)
        if manager is None:
            manager = CoordinateManager(coords, stride)
        self.coords = coords
        self.feats = feats
        self.stride = int(stride)
        self.manager = manager

    def replace_feats(self, feats: Tensor) -> SparseTensor:
        """The same sites (and cache) with new (N, C') features."""
        if feats.dim() != 2 or feats.shape[0] != self.feats.shape[0]:
            raise ValueError(f"feats must have shape ({self.feats.shape[0]}, C), got {tuple(feats.shape)}")
        return SparseTensor(self.coords, feats, self.stride, self.manager)

    def key_ordered(self) -> tuple[SparseTensor, Tensor | None]:
        """This tensor with rows in key order (a new manager), and the (N,) int64 row order used:
        ``ordered.feats == self.feats[order]``. ``order`` is None (and the tensor itself is
        returned) when the rows already are in key order."""
        cset = self.manager.coordinate_set(self.stride)
        if cset.rows_sorted:
            return self, None
        if self.stride != self.manager.base_stride:
            raise ValueError("key_ordered needs a tensor at its manager's base stride")
        manager = self.manager.key_ordered()
        coords = manager.coords(self.stride)
        ordered = SparseTensor(coords, self.feats[cset.order], self.stride, manager)
        return ordered, cset.order

    def restore_order(self, ordered: SparseTensor, order: Tensor | None) -> SparseTensor:
        """Features of ``ordered`` (on this tensor's sites permuted by ``order``) on this tensor's
        rows and manager."""
        if order is None:
            return ordered
        inverse = torch.empty_like(order)
        inverse[order] = torch.arange(order.shape[0], device=order.device)
        return SparseTensor(self.coords, ordered.feats[inverse], self.stride, self.manager)

    @property
    def num_sites(self) -> int:
        return int(self.coords.shape[0])

    @property
    def num_channels(self) -> int:
        return int(self.feats.shape[1])

    @property
    def device(self) -> torch.device:
        return self.feats.device

    def __repr__(self) -> str:
        return (
            f"SparseTensor(sites={self.num_sites}, channels={self.num_channels}, "
            f"stride={self.stride}, dtype={self.feats.dtype}, device={self.device})"
        )


def cat(*tensors: SparseTensor) -> SparseTensor:
    """Concatenate the features of tensors on identical sites (same manager and stride)."""
    if not tensors:
        raise ValueError("cat needs at least one tensor")
    first = tensors[0]
    for t in tensors[1:]:
        if t.manager is not first.manager or t.stride != first.stride:
            raise ValueError(
                f"cat needs tensors on the same coordinates (same manager and stride), got strides {first.stride} and {t.stride}"
            )
    dtype = first.feats.dtype
    for t in tensors[1:]:
        dtype = torch.promote_types(dtype, t.feats.dtype)
    return first.replace_feats(torch.cat([t.feats.to(dtype) for t in tensors], dim=1))
