"""The ResNet family: standard sizes, width variants, any input channels, the regression head."""

from __future__ import annotations

import pytest
import torch

from citygeo.errors import CityGeoError
from learn.models import build_model, count_parameters, parse_arch


@pytest.mark.parametrize(("name", "params"), [("resnet18", 11_689_512), ("resnet34", 21_797_672),
                                              ("resnet50", 25_557_032)])
def test_standard_parameter_counts(name, params):
    """3-channel input with a 1000-class head: torchvision's (and the paper's) 11.7 M / 21.8 M / 25.6 M."""
    assert count_parameters(build_model(name, 3, outputs=1000)) == params


def test_resnet50_layout():
    m = build_model("resnet50", 3, outputs=1000)
    assert [len(getattr(m, f"layer{i}")) for i in range(1, 5)] == [3, 4, 6, 3]
    assert m.fc.in_features == 2048
    assert m.layer1[0].conv3.out_channels == 256


def test_width_multiplier():
    m = build_model("resnet18-w0.25", 2)
    assert m.conv1.out_channels == 16 and m.conv1.in_channels == 2
    assert [getattr(m, f"layer{i}")[0].conv1.out_channels for i in range(1, 5)] == [16, 32, 64, 128]
    assert m.fc.out_features == 6
    assert count_parameters(m) < count_parameters(build_model("resnet18", 2)) / 10
    assert parse_arch("ResNet50-w.5").width == 0.5


@pytest.mark.parametrize("name", ["resnet18-w0.25", "resnet34-w0.25", "resnet50-w0.25"])
@pytest.mark.parametrize(("channels", "hw"), [(1, (120, 160)), (3, (60, 80))])
def test_forward_shapes(name, channels, hw):
    m = build_model(name, channels).eval()
    with torch.no_grad():
        out = m(torch.rand(2, channels, *hw))
    assert out.shape == (2, 6)


def test_residual_blocks_start_as_identity():
    m = build_model("resnet18-w0.25", 1)
    assert float(m.layer1[0].bn2.weight.detach().abs().sum()) == 0.0


@pytest.mark.parametrize("bad", ["resnet101", "vgg16", "resnet18-w0", "resnet18-wx", "resnet18-w9"])
def test_bad_names(bad):
    with pytest.raises(CityGeoError, match="architecture|width"):
        parse_arch(bad)
