"""The ResNet family for pose regression, written here (torchvision does not import beside the CPU torch).

Same layout, layer counts and widths as He et al. (2016) and torchvision's ``resnet18/34/50``: a 7x7
stride-2 stem with max-pooling, four stages of basic blocks (18, 34) or bottlenecks (50) at widths
64-128-256-512 (x4 for bottlenecks), global average pooling and one fully connected layer. Here the input
may have any number of channels and the classifier is replaced by a regression head (6 outputs: x, y and
a 4-vector for the orientation, see :mod:`learn.labels`).

Names: ``resnet18``, ``resnet34``, ``resnet50``, each optionally with a width multiplier suffix ``-wF``
(``resnet18-w0.25``: a quarter of the channels at every stage, stem included) for CPU-sized runs, and
``resnet50-c4``: ResNet-50 cut after conv4_x (stem and the first three stages, 1024 features into the
head), 8.54 M parameters at 3 input channels with the 6-output head, the paper's "around 8.5 million
parameters" (the full ``resnet50`` has 23.5 M with this head). ``-c4`` also takes a width suffix.

The head (global average pooling and the fully connected layer) always runs in float32, autocast off: under
bf16 autocast a bf16 output resolves only 2^-8 of the AOI side (1.6 m at 400 m), coarser than the metrics.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import torch
from torch import nn

from citygeo.errors import CityGeoError

LAYERS = {"resnet18": ("basic", (2, 2, 2, 2)), "resnet34": ("basic", (3, 4, 6, 3)),
          "resnet50": ("bottleneck", (3, 4, 6, 3))}
WIDTHS = (64, 128, 256, 512)
NAME_RE = re.compile(r"^(resnet(?:18|34|50))(-c4)?(?:-w(\d+(?:\.\d+)?|\.\d+))?$")


@dataclass(frozen=True)
class ArchSpec:
    """A parsed architecture name."""

    name: str
    depth: str
    width: float
    stages: int = 4  # 3: cut after conv4_x (``-c4``)

    @property
    def block(self) -> str:
        return LAYERS[self.depth][0]

    @property
    def layers(self) -> tuple[int, ...]:
        return LAYERS[self.depth][1]


def parse_arch(name: str) -> ArchSpec:
    """``resnet50`` or ``resnet18-w0.25`` → :class:`ArchSpec`; a clear error for anything else."""
    m = NAME_RE.match(name.strip().lower())
    if not m:
        raise CityGeoError(f"unknown architecture {name!r}; use resnet18, resnet34, resnet50 or resnet50-c4 "
                           "(ResNet-50 through conv4_x), optionally with a width multiplier such as resnet18-w0.25")
    width = float(m.group(3)) if m.group(3) else 1.0
    if not 0 < width <= 4:
        raise CityGeoError(f"{name}: the width multiplier must be in (0, 4]")
    if m.group(2) and m.group(1) != "resnet50":
        raise CityGeoError(f"unknown architecture {name!r}: the conv4_x cut (-c4) is defined for resnet50 only")
    return ArchSpec(name.strip().lower(), m.group(1), width, 3 if m.group(2) else 4)


def _conv3(cin: int, cout: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False)


def _conv1(cin: int, cout: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(cin, cout, 1, stride=stride, bias=False)



def _shortcut(cin: int, cout: int, stride: int) -> nn.Module | None:
    """A block's projection shortcut (1x1 convolution and batch norm) where its shape changes, else None."""
    return nn.Sequential(_conv1(cin, cout, stride), nn.BatchNorm2d(cout)) if stride != 1 or cin != cout else None

class BasicBlock(nn.Module):
    """Two 3x3 convolutions with an identity (or 1x1 projection) shortcut."""

    expansion = 1

    def __init__(self, cin: int, width: int, stride: int = 1) -> None:
        super().__init__()
        cout = width * self.expansion
        self.conv1, self.bn1 = _conv3(cin, width, stride), nn.BatchNorm2d(width)
        self.conv2, self.bn2 = _conv3(width, cout), nn.BatchNorm2d(cout)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = _shortcut(cin, cout, stride)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)

    def last_bn(self) -> nn.BatchNorm2d:
        return self.bn2


class Bottleneck(nn.Module):
    """1x1 reduce, 3x3 (stride here, as torchvision's "ResNet v1.5"), 1x1 expand by 4."""

    expansion = 4

    def __init__(self, cin: int, width: int, stride: int = 1) -> None:
        super().__init__()
        cout = width * self.expansion
        self.conv1, self.bn1 = _conv1(cin, width), nn.BatchNorm2d(width)
        self.conv2, self.bn2 = _conv3(width, width, stride), nn.BatchNorm2d(width)
        self.conv3, self.bn3 = _conv1(width, cout), nn.BatchNorm2d(cout)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = _shortcut(cin, cout, stride)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        return self.relu(out + identity)

    def last_bn(self) -> nn.BatchNorm2d:
        return self.bn3


class ResNet(nn.Module):
    """A ResNet with ``in_channels`` inputs and ``outputs`` regression outputs."""

    def __init__(self, block: str, layers: tuple[int, ...], in_channels: int = 1, outputs: int = 6,
                 width: float = 1.0, zero_init_residual: bool = True, stages: int = 4) -> None:
        super().__init__()
        if stages not in (3, 4):
            raise CityGeoError(f"stages {stages}: use 4 (the full network) or 3 (cut after conv4_x)")
        if in_channels < 1:
            raise CityGeoError("a model needs at least one input channel")
        cls = BasicBlock if block == "basic" else Bottleneck
        widths = [max(1, round(w * width)) for w in WIDTHS]
        stem = max(1, round(64 * width))
        self.conv1 = nn.Conv2d(in_channels, stem, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(stem)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        cin = stem
        blocks_of = []
        for i, (w, n) in enumerate(zip(widths[:stages], layers[:stages], strict=True)):
            blocks = []
            for j in range(n):
                blocks.append(cls(cin, w, stride=2 if (i > 0 and j == 0) else 1))
                cin = w * cls.expansion
            blocks_of.append(nn.Sequential(*blocks))
        self.layer1, self.layer2, self.layer3 = blocks_of[:3]
        self.layer4 = blocks_of[3] if stages == 4 else nn.Identity()
        self.avgpool = nn.AdaptiveAvgPool2d(1)
        self.fc = nn.Linear(cin, outputs)
        self.features = cin
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
        if zero_init_residual:  # each block starts as the identity: faster, steadier training from scratch
            for m in self.modules():
                if isinstance(m, BasicBlock | Bottleneck):
                    nn.init.zeros_(m.last_bn().weight)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        x = self.layer4(self.layer3(self.layer2(self.layer1(x))))
        with torch.autocast(x.device.type, enabled=False):  # the head in float32 (see the module doc)
            return self.fc(torch.flatten(self.avgpool(x.float()), 1))


def build_model(name: str, in_channels: int, outputs: int = 6) -> ResNet:
    """The named architecture (see module doc) with ``in_channels`` inputs and ``outputs`` outputs."""
    spec = parse_arch(name)
    return ResNet(spec.block, spec.layers, in_channels=in_channels, outputs=outputs, width=spec.width,
                  stages=spec.stages)


def training_gflop_per_image(name: str, in_channels: int, hw: tuple[int, int]) -> float:
    """GFLOP of one training image (forward and backward) of the named network at ``hw`` = (height, width):
    torch's ``FlopCounterMode`` (matmuls and convolutions, 2 per multiply-add) on a batch of 8."""
    from torch.utils.flop_counter import FlopCounterMode

    model = build_model(name, in_channels)
    x = torch.rand(8, in_channels, *hw)
    with FlopCounterMode(display=False) as counter:
        model(x).sum().backward()
    return counter.get_total_flops() / 8 / 1e9


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
