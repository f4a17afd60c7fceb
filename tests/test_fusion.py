"""Fusion blocks and sets: shapes, gradients, CBAM order, parameter counts, passthrough init."""
import pytest
import torch

from detector.config import FusionConfig
from detector.errors import ModelError
from detector.fusion import BLOCKS, CBAMBlock, FusionSet, build_block

torch.set_num_threads(1)


def _pair(b=2, c=32, h=8, w=8, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(b, c, h, w, generator=g), torch.randn(b, c, h, w, generator=g)


@pytest.mark.parametrize("name", sorted(BLOCKS))
def test_block_shape_gradients_and_attention(name):
    torch.manual_seed(0)
    block = build_block(32, FusionConfig(block=name))
    with torch.no_grad():  # SA-Net starts with zero affine weights, which zero the GroupNorm's grads
        for p in block.parameters():
            p.add_(0.1 * torch.randn_like(p))
    rgb, x = _pair()
    rgb.requires_grad_(True)
    out = block(rgb, x)
    assert out.shape == (2, 32, 8, 8)
    out.square().mean().backward()
    for pname, p in block.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, f"{name}.{pname} got no gradient"
    assert rgb.grad.abs().sum() > 0
    att = block.last_channel_attention
    assert att.shape == (2, 64) and (att > 0).all() and (att < 1).all()
    assert not att.requires_grad


def test_cbam_order_is_channel_spatial_conv():
    torch.manual_seed(0)
    block = CBAMBlock(16, FusionConfig())
    rgb, x = _pair(c=16)
    f = torch.cat([rgb, x], 1)
    mc = torch.sigmoid(block.mlp(f.mean((2, 3))) + block.mlp(f.amax((2, 3))))[:, :, None, None]
    f1 = f * mc
    ms = torch.sigmoid(block.spatial(torch.cat([f1.mean(1, keepdim=True), f1.amax(1, keepdim=True)], 1)))
    expected = block.conv(f1 * ms)
    assert torch.allclose(block(rgb, x), expected, atol=1e-6)
    # the public code's order (1x1 conv between the attentions) is a different function: we would notice
    other = block.conv(f1)
    ms2 = torch.sigmoid(block.spatial(torch.cat([other.mean(1, keepdim=True), other.amax(1, keepdim=True)], 1)))
    assert not torch.allclose(block(rgb, x), other * ms2, atol=1e-3)
    # channel attention seen by the plot is Mc of this forward, RGB channels first
    assert torch.allclose(block.last_channel_attention, mc[:, :, 0, 0])


def test_cbam_set_at_paper_width_is_about_021M_params(capsys):
    counts = {name: FusionSet(128, 5, FusionConfig(block=name)).num_parameters() for name in sorted(BLOCKS)}
    with capsys.disabled():
        print(f"\nfusion-set parameters at width 128, 5 levels: {counts}")
    assert 0.20e6 <= counts["cbam"] <= 0.22e6  # paper Table 2: 0.21 M
    assert counts["cbam"] == 5 * (256 * 16 + 16 + 16 * 256 + 256 + 2 * 49 + 1 + 256 * 128 + 128)


@pytest.mark.parametrize("name", sorted(BLOCKS))
def test_x_passthrough_init_returns_x(name):
    fs = FusionSet(32, 5, FusionConfig(block=name, conv_init="x-passthrough"))
    rgb = [torch.randn(2, 32, s, s) for s in (8, 4, 2, 1, 1)]
    x = [torch.randn(2, 32, s, s) for s in (8, 4, 2, 1, 1)]
    for out, xx in zip(fs(rgb, x), x):
        assert torch.allclose(out, xx, atol=1e-5)


def test_zero_rgb_set_ignores_rgb():
    torch.manual_seed(0)
    fs = FusionSet(32, 2, FusionConfig(), zero_rgb=True)
    rgb1, x = _pair()
    rgb2, _ = _pair(seed=1)
    a, b = fs([rgb1, rgb1[:, :, :4, :4]], [x, x[:, :, :4, :4]]), fs([rgb2, rgb2[:, :, :4, :4]], [x, x[:, :, :4, :4]])
    assert all(torch.equal(u, v) for u, v in zip(a, b))
    plain = FusionSet(32, 2, FusionConfig())
    plain.load_state_dict(fs.state_dict())
    assert not torch.allclose(plain([rgb1, rgb1[:, :, :4, :4]], [x, x[:, :, :4, :4]])[0], a[0])


def test_bad_configs_are_model_errors():
    with pytest.raises(ModelError, match="unknown fusion block"):
        build_block(32, FusionConfig(block="nope"))
    with pytest.raises(ModelError, match="divisible"):
        build_block(12, FusionConfig(block="shuffle", groups=8))
    with pytest.raises(ModelError, match="levels"):
        FusionSet(32, 5, FusionConfig())([torch.zeros(1, 32, 2, 2)], [torch.zeros(1, 32, 2, 2)])
