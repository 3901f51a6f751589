"""Static int8 QDQ networks (:mod:`undeepvo.models.quantized`): the quantisation parameters, the
reference arithmetic against float layers, BatchNorm folding, calibration, and that TorchInductor
lowers the QDQ pattern to oneDNN int8 convolutions computing the same numbers.

Known values and bounds, eager and tiny; one small ``torch.compile`` (seconds). No timing asserts.
"""

from __future__ import annotations

import pytest
import torch
import torch.nn as nn
import torch.nn.functional as F

from conftest import tiny_config
from undeepvo.models import build_models
from undeepvo.models.layers import Conv2d
from undeepvo.models.quantized import (
    WEIGHT_MAX, CastLayer, QdqConv2d, QdqLinear, activation_qparams, calibrate, fake_quantize, first_convolution, fold_batch_norms,
    quantize_static, quantize_weight,
)


def test_activation_range_contains_zero_exactly():
    scale, zp = activation_qparams(-1.0, 3.0)
    assert scale == pytest.approx(4.0 / 255) and zp == 64
    # A range above 0 is widened down to 0, which then has code 0: zero padding is exact.
    scale, zp = activation_qparams(0.5, 2.0)
    assert scale == pytest.approx(2.0 / 255) and zp == 0
    assert fake_quantize(torch.zeros(3), *activation_qparams(-0.7, 5.3)).abs().max() == 0


def test_fake_quantize_rounds_to_the_grid_and_clips():
    scale, zp = activation_qparams(-1.0, 3.0)
    x = torch.tensor([-5.0, -1.0, 0.01, 1.0, 2.99, 9.0])
    y = fake_quantize(x, scale, zp)
    codes = torch.round(y / scale) + zp
    assert torch.allclose(codes, torch.round(codes), atol=1e-4)  # on the uint8 grid
    assert y[0] == pytest.approx(-zp * scale) and y[-1] == pytest.approx((255 - zp) * scale)  # clipped
    inside = (x > -1.0) & (x < 2.99)
    assert (y - x)[inside].abs().max() <= scale / 2 + 1e-6


def test_weights_are_symmetric_per_output_channel():
    w = torch.tensor([[[[1.0, -0.5]]], [[[0.01, 0.002]]]])  # two channels, very different ranges
    q, scale = quantize_weight(w)
    assert q.dtype == torch.int8 and scale.shape == (2,)
    # each channel uses its full range: 127, or 63 on a CPU without VNNI (models/quantized.weight_levels)
    assert q[0].abs().max() == WEIGHT_MAX and q[1].abs().max() == WEIGHT_MAX
    back = q.float() * scale[:, None, None, None]
    assert ((back - w).abs().reshape(2, -1).amax(1) <= scale / 2 + 1e-9).all()


@pytest.mark.parametrize("padding_mode", ["zeros", "replicate"])
def test_qdq_conv_is_the_float_conv_of_rounded_input_and_weights(padding_mode):
    torch.manual_seed(0)
    conv = Conv2d(3, 5, 3, 2, padding=1, padding_mode=padding_mode)
    x = torch.randn(2, 3, 9, 11)
    scale, zp = activation_qparams(x.min().item(), x.max().item())
    q = QdqConv2d(conv, scale, zp)
    x_rounded = fake_quantize(x, scale, zp)
    w_rounded = q.weight_int8.float() * q.weight_scale[:, None, None, None]
    if padding_mode == "replicate":
        expected = F.conv2d(F.pad(x_rounded, [1, 1, 1, 1], mode="replicate"), w_rounded, conv.bias, 2)
    else:
        expected = F.conv2d(x_rounded, w_rounded, conv.bias, 2, 1)
    out = q(x)
    assert out.shape == conv(x).shape == (2, 5, 5, 6)
    assert torch.allclose(out, expected, atol=1e-5)
    # ... and close to the float convolution: 8-bit input, 8-bit weights.
    reference = conv(x)
    assert (out - reference).abs().max() < 0.03 * reference.abs().max()


def test_qdq_linear_matches_the_float_layer_closely():
    torch.manual_seed(0)
    linear = nn.Linear(16, 4)
    x = torch.randn(3, 16)
    q = QdqLinear(linear, *activation_qparams(x.min().item(), x.max().item()))
    assert (q(x) - linear(x)).abs().max() < 0.03 * linear(x).abs().max()


def test_batch_norm_folds_into_the_convolution():
    torch.manual_seed(0)
    net = nn.Sequential(nn.Conv2d(3, 4, 3, padding=1, bias=False), nn.BatchNorm2d(4), nn.ELU())
    net[1].running_mean.uniform_(-1, 1)
    net[1].running_var.uniform_(0.5, 2)
    net[1].weight.data.uniform_(0.5, 1.5)
    net.eval()
    x = torch.randn(2, 3, 6, 7)
    expected = net(x)
    folded = fold_batch_norms(net)
    assert isinstance(folded[1], nn.Identity) and folded[0].bias is not None
    assert torch.allclose(folded(x), expected, atol=1e-5)


def test_calibration_records_each_layer_input_range():
    net = nn.Sequential(nn.Conv2d(1, 1, 1), nn.ReLU(), nn.Conv2d(1, 1, 1))
    with torch.no_grad():
        net[0].weight.fill_(2.0)
        net[0].bias.fill_(-1.0)
    ranges = calibrate(net, [(torch.tensor([[[[0.0, 1.0]]]]),), (torch.tensor([[[[3.0]]]]),)])
    assert ranges["0"] == (0.0, 3.0)
    assert ranges["2"] == (0.0, 5.0)  # relu(2 x - 1) over both batches


@pytest.fixture(scope="module")
def tiny_networks():
    torch.manual_seed(0)
    config = tiny_config()
    depth_net, pose_net = build_models(config)
    for head in (pose_net.translation_head, pose_net.rotation_head):
        nn.init.normal_(head[-1].weight, std=0.5)  # a pose that depends on the frames
    frames = torch.rand(8, 3, depth_net.size[1], depth_net.size[0])
    return depth_net.eval(), pose_net.eval(), frames


def test_quantized_networks_stay_close_to_float_and_leave_the_original_alone(tiny_networks):
    depth_net, pose_net, frames = tiny_networks
    before = {k: v.clone() for k, v in depth_net.state_dict().items()}
    q_depth = quantize_static(depth_net, [(frames[:4],), (frames[4:],)])
    q_pose = quantize_static(pose_net, [(frames[:4], frames[4:])])
    assert all(torch.equal(v, depth_net.state_dict()[k]) for k, v in before.items())
    convs = sum(isinstance(m, nn.Conv2d) for m in depth_net.modules())
    assert sum(isinstance(m, QdqConv2d) for m in q_depth.modules()) == convs
    assert not any(isinstance(m, nn.Conv2d) for m in q_depth.modules())
    assert any(isinstance(m, nn.Linear) for m in q_pose.modules())  # fully connected layers stay float
    assert not any(isinstance(m, QdqLinear) for m in q_pose.modules())
    with torch.no_grad():
        d, dq = depth_net.predict(frames), q_depth.predict(frames)
        p, pq = pose_net(frames[:4], frames[4:]), q_pose(frames[:4], frames[4:])
    assert (dq / d - 1).abs().mean() < 0.02
    assert (pq - p).pow(2).mean().sqrt() < 0.05 * p.pow(2).mean().sqrt()
    linear = quantize_static(pose_net, [(frames[:4], frames[4:])], linear=True)
    assert any(isinstance(m, QdqLinear) for m in linear.modules())


def test_a_kept_layer_stays_float_in_the_dtype_asked(tiny_networks):
    depth_net, pose_net, frames = tiny_networks
    first = first_convolution(pose_net)
    assert first == "encoder.0.0"
    convs = sum(isinstance(m, nn.Conv2d) for m in pose_net.modules())
    for dtype in (torch.float32, torch.bfloat16):
        q = quantize_static(pose_net, [(frames[:4], frames[4:])], keep_float=(first,), float_dtype=dtype)
        kept = dict(q.named_modules())[first]
        assert sum(isinstance(m, QdqConv2d) for m in q.modules()) == convs - 1
        if dtype == torch.float32:
            assert type(kept) is type(pose_net.encoder[0][0]) and kept.weight.dtype == torch.float32
        else:
            assert isinstance(kept, CastLayer) and kept.layer.weight.dtype == torch.bfloat16
        with torch.no_grad():
            out = q(frames[:4], frames[4:])
        assert out.dtype == torch.float32 and out.shape == (4, 6)


def test_a_layer_the_calibration_never_ran_is_refused():
    class Skips(nn.Module):
        def __init__(self):
            super().__init__()
            self.used, self.unused = nn.Conv2d(1, 1, 1), nn.Conv2d(1, 1, 1)

        def forward(self, x):
            return self.used(x)

    with pytest.raises(ValueError, match="'unused' did not run on the calibration data"):
        quantize_static(Skips(), [(torch.rand(1, 1, 2, 2),)])


def test_inductor_lowers_the_qdq_convolution_to_onednn_int8_with_the_same_numbers():
    torch.manual_seed(0)
    net = nn.Sequential(nn.Conv2d(8, 16, 3, padding=1), nn.ELU(), nn.Conv2d(16, 8, 3, stride=2, padding=1)).eval()
    x = torch.rand(1, 8, 16, 20)
    q = quantize_static(net, [(x,)])
    import torch._inductor.config as inductor_config
    from torch.profiler import profile

    torch._dynamo.reset()
    with torch.no_grad(), inductor_config.patch(freezing=True):
        compiled = torch.compile(q)
        out = compiled(x)
        with profile() as prof:
            compiled(x)
    names = {event.key for event in prof.key_averages()}
    assert any("qconv" in name for name in names), sorted(names)
    assert not any(name == "aten::mkldnn_convolution" or name == "aten::convolution" for name in names)
    with torch.no_grad():
        expected = q(x)
    assert torch.allclose(out, expected, atol=1e-4 * expected.abs().max().item() + 1e-5)
