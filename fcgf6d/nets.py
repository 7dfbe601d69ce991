"""MinkUNet feature networks (MinkowskiEngine's examples/minkunet.py, the FCGF6D backbone).

Layout: a first submanifold conv (kernel ``first_kernel``), four encoder stages (kernel-2
stride-2 conv + residual blocks, strides 2, 4, 8, 16), four decoder stages (kernel-2 transposed
conv + concatenation with the encoder's skip + blocks), and a final 1x1 conv with bias to
``out_channels`` features, not normalised. Module names follow MinkowskiEngine's.
"""

from __future__ import annotations

from typing import Any, Literal

import torch
from pydantic import BaseModel, ConfigDict, Field, model_validator
from torch import nn

from fcgf6d.sparse import (
    BatchNorm,
    ReLU,
    SparseTensor,
    StridedConv3d,
    SubMConv3d,
    TransposedConv3d,
    cat,
)

BlockName = Literal["basic", "bottleneck"]
ArchName = Literal["MinkUNet14", "MinkUNet18", "MinkUNet34", "MinkUNet50", "MinkUNet14-small", "custom"]

_MINK_PLANES = (32, 64, 128, 256, 256, 128, 96, 96)
# name -> (block, layers, planes, init_dim)
ARCH_PRESETS: dict[str, tuple[BlockName, tuple[int, ...], tuple[int, ...], int]] = {
    "MinkUNet14": ("basic", (1, 1, 1, 1, 1, 1, 1, 1), _MINK_PLANES, 32),
    "MinkUNet18": ("basic", (2, 2, 2, 2, 2, 2, 2, 2), _MINK_PLANES, 32),
    "MinkUNet34": ("basic", (2, 3, 4, 6, 2, 2, 2, 2), _MINK_PLANES, 32),
    "MinkUNet50": ("bottleneck", (2, 3, 4, 6, 2, 2, 2, 2), _MINK_PLANES, 32),
    # The small CPU model: MinkUNet14 with narrower layers (4.2 M parameters, RGB input).
    "MinkUNet14-small": ("basic", (1, 1, 1, 1, 1, 1, 1, 1), (32, 64, 128, 128, 128, 64, 48, 48), 16),
}
_ARCH_FIELDS = ("block", "layers", "planes", "init_dim")


class UNetConfig(BaseModel):
    """Configuration of one MinkUNet.

    ``arch`` names a preset; its ``block``, ``layers``, ``planes`` and ``init_dim`` are filled in
    (and must match when given). ``arch="custom"`` takes all four explicitly.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    arch: ArchName = "MinkUNet34"
    block: BlockName | None = None
    layers: tuple[int, int, int, int, int, int, int, int] | None = None
    planes: tuple[int, int, int, int, int, int, int, int] | None = None
    init_dim: int | None = Field(default=None, ge=1)
    in_channels: int = Field(default=3, ge=1, description="3 for RGB in [0, 1], 1 for a constant")
    out_channels: int = Field(default=32, ge=1)
    first_kernel: int = Field(default=5, ge=1)
    bn_momentum: float = Field(default=0.1, gt=0.0, le=1.0)

    @model_validator(mode="before")
    @classmethod
    def _fill_preset(cls, data: Any) -> Any:
        if not isinstance(data, dict):
            return data
        arch = data.get("arch", "MinkUNet34")
        if arch not in ARCH_PRESETS:
            return data
        preset = dict(zip(_ARCH_FIELDS, ARCH_PRESETS[arch], strict=True))
        filled = dict(data)
        for name in _ARCH_FIELDS:
            given = filled.get(name)
            if given is None:
                filled[name] = preset[name]
            elif (tuple(given) if isinstance(given, (list, tuple)) else given) != preset[name]:
                raise ValueError(f"{name}={given!r} contradicts arch {arch!r} ({preset[name]!r}); use arch='custom' to change it")
        return filled

    @model_validator(mode="after")
    def _check(self) -> UNetConfig:
        for name in _ARCH_FIELDS:
            if getattr(self, name) is None:
                raise ValueError(f"arch='custom' needs {name}")
        if any(n < 1 for n in self.layers or ()) or any(p < 1 for p in self.planes or ()):
            raise ValueError(f"layers and planes must be >= 1, got {self.layers}, {self.planes}")
        if self.first_kernel % 2 == 0:
            raise ValueError(f"first_kernel must be odd, got {self.first_kernel}")
        return self


class BasicBlock(nn.Module):
    """Two 3x3x3 submanifold convs with batch norm and a residual connection."""

    expansion = 1

    def __init__(self, inplanes: int, planes: int, downsample: nn.Module | None, bn_momentum: float) -> None:
        super().__init__()
        self.conv1 = SubMConv3d(inplanes, planes, 3)
        self.norm1 = BatchNorm(planes, momentum=bn_momentum)
        self.conv2 = SubMConv3d(planes, planes, 3)
        self.norm2 = BatchNorm(planes, momentum=bn_momentum)
        self.downsample = downsample
        self.relu = ReLU(inplace=True)

    def forward(self, x: SparseTensor) -> SparseTensor:
        out = self.relu(self.norm1(self.conv1(x)))
        out = self.norm2(self.conv2(out))
        residual = x if self.downsample is None else self.downsample(x)
        return self.relu(out.replace_feats(out.feats + residual.feats))


class Bottleneck(nn.Module):
    """1x1 -> 3x3x3 -> 1x1 (x4 channels) submanifold convs with a residual connection."""

    expansion = 4

    def __init__(self, inplanes: int, planes: int, downsample: nn.Module | None, bn_momentum: float) -> None:
        super().__init__()
        self.conv1 = SubMConv3d(inplanes, planes, 1)
        self.norm1 = BatchNorm(planes, momentum=bn_momentum)
        self.conv2 = SubMConv3d(planes, planes, 3)
        self.norm2 = BatchNorm(planes, momentum=bn_momentum)
        self.conv3 = SubMConv3d(planes, planes * self.expansion, 1)
        self.norm3 = BatchNorm(planes * self.expansion, momentum=bn_momentum)
        self.downsample = downsample
        self.relu = ReLU(inplace=True)

    def forward(self, x: SparseTensor) -> SparseTensor:
        out = self.relu(self.norm1(self.conv1(x)))
        out = self.relu(self.norm2(self.conv2(out)))
        out = self.norm3(self.conv3(out))
        residual = x if self.downsample is None else self.downsample(x)
        return self.relu(out.replace_feats(out.feats + residual.feats))


_BLOCKS: dict[str, type[BasicBlock] | type[Bottleneck]] = {
    "basic": BasicBlock,
    "bottleneck": Bottleneck,
}


class MinkUNet(nn.Module):
    """A MinkUNet; ``forward(SparseTensor) -> SparseTensor`` of (N, out_channels) features at
    the input sites (total stride 16)."""

    total_stride = 16

    def __init__(self, cfg: UNetConfig) -> None:
        super().__init__()
        assert cfg.block and cfg.layers and cfg.planes and cfg.init_dim  # filled by the validator
        self.cfg = cfg
        block = _BLOCKS[cfg.block]
        planes, layers, m = cfg.planes, cfg.layers, cfg.bn_momentum
        exp = block.expansion
        self._inplanes = cfg.init_dim

        self.conv0p1s1 = SubMConv3d(cfg.in_channels, cfg.init_dim, cfg.first_kernel)
        self.bn0 = BatchNorm(cfg.init_dim, momentum=m)

        self.conv1p1s2 = StridedConv3d(self._inplanes, self._inplanes)
        self.bn1 = BatchNorm(self._inplanes, momentum=m)
        self.block1 = self._make_layer(block, planes[0], layers[0])
        self.conv2p2s2 = StridedConv3d(self._inplanes, self._inplanes)
        self.bn2 = BatchNorm(self._inplanes, momentum=m)
        self.block2 = self._make_layer(block, planes[1], layers[1])
        self.conv3p4s2 = StridedConv3d(self._inplanes, self._inplanes)
        self.bn3 = BatchNorm(self._inplanes, momentum=m)
        self.block3 = self._make_layer(block, planes[2], layers[2])
        self.conv4p8s2 = StridedConv3d(self._inplanes, self._inplanes)
        self.bn4 = BatchNorm(self._inplanes, momentum=m)
        self.block4 = self._make_layer(block, planes[3], layers[3])

        self.convtr4p16s2 = TransposedConv3d(self._inplanes, planes[4])
        self.bntr4 = BatchNorm(planes[4], momentum=m)
        self._inplanes = planes[4] + planes[2] * exp
        self.block5 = self._make_layer(block, planes[4], layers[4])
        self.convtr5p8s2 = TransposedConv3d(self._inplanes, planes[5])
        self.bntr5 = BatchNorm(planes[5], momentum=m)
        self._inplanes = planes[5] + planes[1] * exp
        self.block6 = self._make_layer(block, planes[5], layers[5])
        self.convtr6p4s2 = TransposedConv3d(self._inplanes, planes[6])
        self.bntr6 = BatchNorm(planes[6], momentum=m)
        self._inplanes = planes[6] + planes[0] * exp
        self.block7 = self._make_layer(block, planes[6], layers[6])
        self.convtr7p2s2 = TransposedConv3d(self._inplanes, planes[7])
        self.bntr7 = BatchNorm(planes[7], momentum=m)
        self._inplanes = planes[7] + cfg.init_dim
        self.block8 = self._make_layer(block, planes[7], layers[7])

        self.final = SubMConv3d(planes[7] * exp, cfg.out_channels, 1, bias=True)
        self.relu = ReLU(inplace=True)

    def _make_layer(self, block: type[BasicBlock] | type[Bottleneck], planes: int, blocks: int) -> nn.Sequential:
        m = self.cfg.bn_momentum
        downsample = None
        if self._inplanes != planes * block.expansion:
            downsample = nn.Sequential(
                SubMConv3d(self._inplanes, planes * block.expansion, 1),
                BatchNorm(planes * block.expansion, momentum=m),
            )
        stage = [block(self._inplanes, planes, downsample, m)]
        self._inplanes = planes * block.expansion
        stage += [block(self._inplanes, planes, None, m) for _ in range(1, blocks)]
        return nn.Sequential(*stage)

    def forward(self, x: SparseTensor) -> SparseTensor:
        """(N, in_channels) features at stride 1 -> (N, out_channels) on the same rows.

        Runs on the sites permuted into key order (faster maps and gathers) and returns the
        rows in the input's order, with the input's coordinate manager.
        """
        if x.stride != 1:
            raise ValueError(f"MinkUNet expects a stride-1 input, got stride {x.stride}")
        ordered, order = x.key_ordered()
        return x.restore_order(self._forward_ordered(ordered), order)

    def _forward_ordered(self, x: SparseTensor) -> SparseTensor:
        out_p1 = self.relu(self.bn0(self.conv0p1s1(x)))
        out = self.relu(self.bn1(self.conv1p1s2(out_p1)))
        out_b1p2 = self.block1(out)
        out = self.relu(self.bn2(self.conv2p2s2(out_b1p2)))
        out_b2p4 = self.block2(out)
        out = self.relu(self.bn3(self.conv3p4s2(out_b2p4)))
        out_b3p8 = self.block3(out)
        out = self.relu(self.bn4(self.conv4p8s2(out_b3p8)))
        out = self.block4(out)

        out = self.relu(self.bntr4(self.convtr4p16s2(out)))
        out = self.block5(cat(out, out_b3p8))
        out = self.relu(self.bntr5(self.convtr5p8s2(out)))
        out = self.block6(cat(out, out_b2p4))
        out = self.relu(self.bntr6(self.convtr6p4s2(out)))
        out = self.block7(cat(out, out_b1p2))
        out = self.relu(self.bntr7(self.convtr7p2s2(out)))
        out = self.block8(cat(out, out_p1))
        return self.final(out)


def build_unet(cfg: UNetConfig, generator: torch.Generator | None = None) -> MinkUNet:
    """Build the MinkUNet described by ``cfg``, freshly initialised.

    Args:
        cfg: the network configuration.
        generator: CPU generator for the conv weights (deterministic builds); the global torch
            RNG when None. Batch norms start at weight 1, bias 0.
    """
    net = MinkUNet(cfg)
    if generator is not None:
        for module in net.modules():
            if isinstance(module, (SubMConv3d, StridedConv3d, TransposedConv3d)):
                module.reset_parameters(generator)
    return net


class FeaturePair(nn.Module):
    """The object and scene feature networks of FCGF6D.

    With ``shared=True`` ``object_net`` and ``scene_net`` are the same module object (one set of
    weights); otherwise two independently initialised networks of the same config.
    """

    def __init__(self, cfg: UNetConfig, shared: bool, generator: torch.Generator | None = None) -> None:
        super().__init__()
        self.cfg = cfg
        self.shared = shared
        self.object_net = build_unet(cfg, generator)
        self.scene_net = self.object_net if shared else build_unet(cfg, generator)

    def forward(self, objects: SparseTensor, scenes: SparseTensor) -> tuple[SparseTensor, SparseTensor]:
        """Features of a batch of object clouds and a batch of scene clouds."""
        return self.object_net(objects), self.scene_net(scenes)
