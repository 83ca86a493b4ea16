"""The pose regressor: shapes, normalisation options, output scaling, input checks."""

import pytest
import torch

from mvreg.model import NORMS, PoseRegressor, normalize_image


@pytest.mark.parametrize("norm", NORMS)
def test_output_shape_and_finite(norm):
    torch.manual_seed(0)
    model = PoseRegressor(norm=norm, hidden=32)
    out = model(torch.rand(3, 1, 64, 64))  # instance norm needs > 1 pixel after ResNet's 32× downsampling
    assert out.shape == (3, 6) and out.dtype == torch.float32 and torch.isfinite(out).all()


def test_group_norm_is_default_and_adapts_groups():
    model = PoseRegressor(norm_groups=48)  # 48 does not divide 64: the largest divisor below (32) is used
    gns = [m for m in model.modules() if isinstance(m, torch.nn.GroupNorm)]
    assert gns and all(m.num_channels % m.num_groups == 0 for m in gns)
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in model.modules())
    assert model.backbone.conv1.in_channels == 1


def test_output_scaling_maps_head_output():
    torch.manual_seed(0)
    scale = torch.tensor([0.2, 0.1, 0.25, 70.0, 50.0, 90.0])
    bias = torch.tensor([0.0, 0.0, 0.0, 10.0, 5.0, 0.0])
    a = PoseRegressor(hidden=16)
    b = PoseRegressor(hidden=16, out_scale=scale, out_bias=bias)
    b.load_state_dict({**a.state_dict(), "out_scale": scale, "out_bias": bias})
    x = torch.rand(2, 1, 32, 32)
    torch.testing.assert_close(b(x), bias + scale * a(x))


def test_group_norm_output_independent_of_batch_composition():
    torch.manual_seed(0)
    model = PoseRegressor(hidden=16).eval()
    x = torch.rand(4, 1, 32, 32)
    torch.testing.assert_close(model(x)[:1], model(x[:1]), atol=1e-5, rtol=1e-5)


def test_normalize_image():
    img = torch.linspace(3, 7, 16).reshape(1, 1, 4, 4)
    z = normalize_image(img)
    assert z.min().item() == pytest.approx((0 - 0.3080) / 0.1494, abs=1e-4)
    assert z.max().item() == pytest.approx((1 - 0.3080) / 0.1494, abs=1e-3)
    # invariant to affine intensity changes
    torch.testing.assert_close(normalize_image(5 * img + 2), z, atol=1e-4, rtol=0)


def test_bad_input():
    model = PoseRegressor(hidden=8)
    with pytest.raises(ValueError, match=r"\(B, 1, H, W\)"):
        model(torch.rand(2, 3, 32, 32))
    with pytest.raises(ValueError, match="norm"):
        PoseRegressor(norm="layer")
    with pytest.raises(ValueError, match="6 numbers"):
        PoseRegressor(out_scale=[1.0, 2.0])
