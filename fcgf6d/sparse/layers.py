"""Sparse voxel layers: submanifold, strided and transposed convolutions, batch norm, ReLU.

Every layer takes and returns a :class:`~fcgf6d.sparse.tensor.SparseTensor`. Convolution weights
are ``(K, C_in, C_out)`` (see :mod:`fcgf6d.sparse.functional` for the offset order) and have no
bias unless asked, as in MinkowskiEngine.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from fcgf6d.sparse.functional import linear, strided_conv, submanifold_conv, transposed_conv
from fcgf6d.sparse.tensor import SparseTensor


class _ConvBase(nn.Module):
    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, bias: bool) -> None:
        super().__init__()
        if in_channels < 1 or out_channels < 1:
            raise ValueError(f"channels must be >= 1, got {in_channels} -> {out_channels}")
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.kernel_size = kernel_size
        volume = kernel_size**3
        self.weight = nn.Parameter(torch.empty(volume, in_channels, out_channels))
        self.bias = nn.Parameter(torch.zeros(out_channels)) if bias else None
        self.reset_parameters()

    def reset_parameters(self, generator: torch.Generator | None = None) -> None:
        """Kaiming normal (fan_out = K * C_out), as MinkowskiEngine's example networks; zero bias."""
        std = math.sqrt(2.0 / (self.weight.shape[0] * self.out_channels))
        with torch.no_grad():
            self.weight.normal_(0.0, std, generator=generator)
            if self.bias is not None:
                self.bias.zero_()

    def _check(self, x: SparseTensor) -> None:
        if x.num_channels != self.in_channels:
            raise ValueError(f"{type(self).__name__} expects {self.in_channels} channels, got {x.num_channels}")

    def _add_bias(self, out: Tensor) -> Tensor:
        return out if self.bias is None else out + self.bias.to(out.dtype)

    def extra_repr(self) -> str:
        return f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, bias={self.bias is not None}"


class SubMConv3d(_ConvBase):
    """Submanifold conv: output sites = input sites; odd kernel size (1, 3, 5, ...)."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3, bias: bool = False) -> None:
        if kernel_size < 1 or kernel_size % 2 == 0:
            raise ValueError(f"SubMConv3d needs an odd kernel size, got {kernel_size}")
        super().__init__(in_channels, out_channels, kernel_size, bias)

    def forward(self, x: SparseTensor) -> SparseTensor:
        self._check(x)
        if self.kernel_size == 1:
            return x.replace_feats(linear(x.feats, self.weight, self.bias))
        kmap = x.manager.submanifold_map(x.stride, self.kernel_size)
        return x.replace_feats(self._add_bias(submanifold_conv(x.feats, self.weight, kmap)))


class StridedConv3d(_ConvBase):
    """Kernel-2 stride-2 conv: output sites ``unique(floor(c / 2s) * 2s)``, stride doubles."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int = 2,
        stride: int = 2,
        bias: bool = False,
    ) -> None:
        if kernel_size != 2 or stride != 2:
            raise ValueError(f"only kernel 2, stride 2 is supported, got {kernel_size}, {stride}")
        super().__init__(in_channels, out_channels, kernel_size, bias)

    def forward(self, x: SparseTensor) -> SparseTensor:
        self._check(x)
        dmap = x.manager.downsample_map(x.stride)
        out_stride = 2 * x.stride
        feats = self._add_bias(strided_conv(x.feats, self.weight, dmap))
        return SparseTensor(x.manager.coords(out_stride), feats, out_stride, x.manager)


class TransposedConv3d(_ConvBase):
    """Kernel-2 stride-2 transposed conv back to the finer sites the input was coarsened from.

    The output sites are the coordinate set at half the input stride held by the input's
    manager (the skip connection's sites), so only a tensor produced by :class:`StridedConv3d`
    (or sharing its manager) can be upsampled.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int = 2,
        stride: int = 2,
        bias: bool = False,
    ) -> None:
        if kernel_size != 2 or stride != 2:
            raise ValueError(f"only kernel 2, stride 2 is supported, got {kernel_size}, {stride}")
        super().__init__(in_channels, out_channels, kernel_size, bias)

    def forward(self, x: SparseTensor) -> SparseTensor:
        self._check(x)
        out_stride = x.stride // 2
        if x.stride < 2 or not x.manager.has_stride(out_stride):
            raise ValueError(f"no finer coordinate set at stride {out_stride} to upsample to")
        dmap = x.manager.downsample_map(out_stride)
        feats = self._add_bias(transposed_conv(x.feats, self.weight, dmap))
        return SparseTensor(x.manager.coords(out_stride), feats, out_stride, x.manager)


class BatchNorm(nn.BatchNorm1d):
    """Batch norm over the active sites (``torch.nn.BatchNorm1d`` on the (N, C) features)."""

    def forward(self, x: SparseTensor) -> SparseTensor:  # type: ignore[override]
        return x.replace_feats(super().forward(x.feats))


class ReLU(nn.Module):
    """ReLU on the features; ``inplace`` only when no autograd graph needs the input."""

    def __init__(self, inplace: bool = False) -> None:
        super().__init__()
        self.inplace = inplace

    def forward(self, x: SparseTensor) -> SparseTensor:
        return x.replace_feats(torch.relu_(x.feats) if self.inplace else torch.relu(x.feats))
