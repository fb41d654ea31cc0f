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


def test_resnet50_c4_has_the_papers_size():
    """The paper's "around 8.5 million parameters": ResNet-50 through conv4_x with the 6-output head."""
    m = build_model("resnet50-c4", 3)
    assert abs(count_parameters(m) - 8.5e6) <= 0.1e6
    assert m.fc.in_features == 1024 and isinstance(m.layer4, torch.nn.Identity)
    assert [len(getattr(m, f"layer{i}")) for i in range(1, 4)] == [3, 4, 6]
    full = build_model("resnet50", 3)
    assert count_parameters(full) > 23e6 and full.fc.in_features == 2048  # the full network stays available
    with torch.no_grad():
        assert m.eval()(torch.rand(2, 3, 60, 80)).shape == (2, 6)
    assert parse_arch("resnet50-c4-w0.5").stages == 3
    with pytest.raises(CityGeoError, match="resnet50 only"):
        parse_arch("resnet18-c4")


@pytest.mark.parametrize("name", ["resnet18-w0.25", "resnet50-c4-w0.25"])
def test_head_runs_in_float32_under_autocast(name):
    """bf16 autocast for the trunk, float32 for the head: the position output keeps its resolution."""
    m = build_model(name, 2).eval()
    x = torch.rand(3, 2, 60, 80)
    seen = {}
    m.fc.register_forward_hook(lambda mod, inp, out: seen.update(inp=inp[0].dtype, out=out.dtype))
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        out = m(x)
        trunk = m.layer3(torch.rand(1, m.layer3[0].conv1.in_channels, 8, 10))
    assert trunk.dtype == torch.bfloat16  # autocast is on for the convolutions
    assert seen == {"inp": torch.float32, "out": torch.float32} and out.dtype == torch.float32
    # an output of 0.3 + a small offset keeps the offset: bf16 would round it to a 2^-9 step
    with torch.no_grad():
        m.fc.weight.zero_()
        m.fc.bias.fill_(0.3 + 1e-4)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            y = m(x)
    assert torch.allclose(y, torch.full_like(y, 0.3 + 1e-4), atol=1e-7)
