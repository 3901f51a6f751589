"""The networks: the paper's layer layout, any input size and batch, bounded depth, padding."""

from __future__ import annotations

import pytest
import torch
import torch.nn as nn
import torch.nn.functional as F

from undeepvo.config import complete_config, resolve_config
from undeepvo.models import build_models
from undeepvo.models.depth_net import DepthNet
from undeepvo.models.pose_net import PoseNet


def convs(module):
    return [m for m in module.modules() if isinstance(m, nn.Conv2d)]


def test_pose_net_follows_the_paper_layout():
    net = PoseNet((416, 128), width=1.0)
    layers = convs(net)
    assert [c.out_channels for c in layers] == [16, 32, 64, 128, 256, 256, 512]
    assert [c.kernel_size[0] for c in layers] == [7, 5, 3, 3, 3, 3, 3]
    assert all(c.stride == (2, 2) for c in layers)
    assert layers[0].in_channels == 6
    # Two separate 512-512-3 branches, the first layer sized from the input resolution (416x128
    # after 7 stride-2 convolutions: 4 x 1 cells of 512 channels).
    linears = [m for m in net.modules() if isinstance(m, nn.Linear)]
    assert [(l.in_features, l.out_features) for l in linears] == [(2048, 512), (512, 512), (512, 3)] * 2


def test_depth_net_encoder_follows_the_paper_layout():
    net = DepthNet((416, 128), width=1.0)
    encoder = convs(net.encoder)
    assert [c.out_channels for c in encoder] == [c for ch in (32, 64, 128, 256, 512, 512, 512) for c in (ch, ch)]
    assert [c.kernel_size[0] for c in encoder] == [k for k in (7, 5, 3, 3, 3, 3, 3) for _ in range(2)]


@pytest.mark.parametrize("size", [(256, 80), (96, 64)])
def test_any_size_and_batch_gives_bounded_depth_pyramid_and_pose(size):
    torch.manual_seed(0)
    W, H = size
    depth_net, pose_net = DepthNet(size, width=0.25), PoseNet(size, width=0.25)
    for batch in (1, 3):
        image = torch.rand(batch, 3, H, W)
        pyramid = depth_net(image)
        assert [tuple(d.shape) for d in pyramid] == [(batch, 1, -(-H // 2**s), -(-W // 2**s)) for s in range(4)]
        assert all(((d > 0.5) & (d < 100.0)).all() for d in pyramid)
        assert pose_net(image, torch.rand(batch, 3, H, W)).shape == (batch, 6)


def test_wrong_input_size_is_a_clear_error():
    net = DepthNet((256, 80), width=0.25)
    with pytest.raises(ValueError, match="256x80"):
        net(torch.rand(1, 3, 64, 64))


@pytest.mark.parametrize("norm", ["none", "batch"])
def test_replicate_padding_has_no_fake_border(norm):
    """A uniform image has no edges. With replicate padding every layer's output stays uniform,
    so the depth is the same in every pixel; zero padding invents a border the network responds to."""
    torch.manual_seed(0)
    image = torch.full((1, 3, 80, 256), 0.7)
    spreads = {}
    for padding in ("zeros", "replicate"):
        torch.manual_seed(0)
        net = DepthNet((256, 80), width=0.25, norm=norm, padding=padding).eval()
        with torch.no_grad():
            depth = net(image)[0]
        spreads[padding] = float(depth.max() - depth.min())
    assert spreads["replicate"] < 1e-4 * 100.0
    assert spreads["zeros"] > 100 * max(spreads["replicate"], 1e-6)


def test_padding_comes_from_the_config_and_old_configs_default_to_zeros():
    config = resolve_config("cpu", overrides=["model.padding=replicate"])
    depth_net, pose_net = build_models(config)
    assert {c.padding_mode for c in convs(depth_net)} == {"replicate"}
    assert {c.padding_mode for c in convs(pose_net)} == {"replicate"}
    del config["model"]["padding"]  # a checkpoint written before the option existed
    del config["model"]["pose_mirror_equivariant"]
    depth_net, pose_net = build_models(complete_config(config))  # how every stored config is read
    assert {c.padding_mode for c in convs(depth_net)} == {"zeros"}
    assert not pose_net.mirror_equivariant  # the legacy value, not today's default
    with pytest.raises(ValueError, match="padding"):
        DepthNet((64, 32), padding="reflect")


def test_pose_head_activation_comes_from_the_config_and_old_configs_keep_relu():
    def head_activations(net):
        return {type(m).__name__ for head in (net.translation_head, net.rotation_head) for m in head if not isinstance(m, nn.Linear)}

    config = resolve_config("cpu", overrides=["model.pose_head_activation=elu"])
    _, elu_net = build_models(config)
    assert head_activations(elu_net) == {"ELU"}
    assert {type(m).__name__ for m in elu_net.encoder.modules() if not isinstance(m, (nn.Sequential, nn.Conv2d))} >= {"ReLU"}
    del config["model"]["pose_head_activation"]  # a checkpoint written before the option existed
    _, old_net = build_models(complete_config(config))
    assert head_activations(old_net) == {"ReLU"}
    # Activations have no parameters: the state-dict keys do not depend on the choice.
    assert list(elu_net.state_dict()) == list(old_net.state_dict())
    with pytest.raises(ValueError, match="head_activation"):
        PoseNet((64, 32), head_activation="tanh")


def test_replicate_pad_is_torch_replicate_padding_in_both_layouts():
    from undeepvo.models.layers import replicate_pad

    x = torch.arange(2 * 3 * 4 * 5, dtype=torch.float64).reshape(2, 3, 4, 5)
    for layout in (torch.contiguous_format, torch.channels_last):
        got = replicate_pad(x.contiguous(memory_format=layout), 2)
        assert torch.equal(got, F.pad(x, [2, 2, 2, 2], mode="replicate"))
    assert replicate_pad(x, 1)[0, 0, 0, 0] == x[0, 0, 0, 0] and replicate_pad(x, 1)[0, 0, -1, -1] == x[0, 0, -1, -1]


def test_row_batch_norm_is_batch_norm_values_gradients_and_running_statistics():
    """batch_norm_rows against F.batch_norm in float64 on a channels_last (B, C, H, W) tensor: the
    output, the gradients of input, weight and bias (and gradcheck), and the running statistics it
    updates in place. A non-channels_last input is refused with the strides named."""
    from undeepvo.models.layers import batch_norm_rows

    torch.manual_seed(0)
    x = (3 * torch.randn(2, 4, 5, 6, dtype=torch.float64) + 1).contiguous(memory_format=torch.channels_last)
    weight, bias = torch.randn(4, dtype=torch.float64), torch.randn(4, dtype=torch.float64)
    stats_ref = [torch.randn(4, dtype=torch.float64), torch.rand(4, dtype=torch.float64) + 0.5]
    stats_got = [s.clone() for s in stats_ref]
    leaves_ref = [t.clone().requires_grad_() for t in (x, weight, bias)]
    leaves_got = [t.clone().requires_grad_() for t in (x, weight, bias)]
    ref = F.batch_norm(leaves_ref[0], *stats_ref, leaves_ref[1], leaves_ref[2], True, 0.1, 1e-5)
    got = batch_norm_rows(leaves_got[0], leaves_got[1], leaves_got[2], *stats_got, 0.1, 1e-5)
    assert got.is_contiguous(memory_format=torch.channels_last) and got.dtype == x.dtype
    torch.testing.assert_close(got, ref, rtol=1e-12, atol=1e-12)
    for s_got, s_ref in zip(stats_got, stats_ref):
        torch.testing.assert_close(s_got, s_ref, rtol=1e-12, atol=1e-12)
    upstream = torch.randn_like(ref)
    (ref * upstream).sum().backward()
    (got * upstream).sum().backward()
    for l_got, l_ref in zip(leaves_got, leaves_ref):
        torch.testing.assert_close(l_got.grad, l_ref.grad, rtol=1e-10, atol=1e-12)
    small = [t[:1, :, :3, :2].contiguous(memory_format=torch.channels_last) if t.dim() == 4 else t
             for t in (x, weight, bias)]
    fresh_stats = lambda: (torch.zeros(4, dtype=torch.float64), torch.ones(4, dtype=torch.float64))  # noqa: E731
    assert torch.autograd.gradcheck(lambda a, w, b: batch_norm_rows(a, w, b, *fresh_stats(), 0.1, 1e-5),
                                    [t.clone().requires_grad_() for t in small])
    with pytest.raises(ValueError, match="channels_last"):
        batch_norm_rows(x.contiguous(), weight, bias, *stats_got, 0.1, 1e-5)


def test_compiled_batch_norm_module_trains_like_nn_batch_norm(monkeypatch):
    """The networks' BatchNorm2d under torch.compile (aot_eager: the traced graph, no C++ build)
    on channels_last input with fewer than ROW_BATCH_NORM_CHANNELS channels takes the row form, and
    gives nn.BatchNorm2d's output, gradients and buffers over three training steps; evaluation and
    NCHW input take nn.BatchNorm2d's own path."""
    from undeepvo.models.layers import ROW_BATCH_NORM_CHANNELS, BatchNorm2d, batch_norm_rows

    torch.manual_seed(0)
    ours, ref = BatchNorm2d(8).double(), nn.BatchNorm2d(8).double()
    assert 8 < ROW_BATCH_NORM_CHANNELS and list(ours.state_dict()) == list(ref.state_dict())
    with torch.no_grad():
        ours.weight.uniform_(0.5, 1.5), ours.bias.uniform_(-1, 1)
    ref.load_state_dict(ours.state_dict())
    import undeepvo.models.layers as layers

    calls = []
    monkeypatch.setattr(layers, "batch_norm_rows", lambda *args: calls.append(1) or batch_norm_rows(*args))
    compiled = torch.compile(ours, backend="aot_eager", fullgraph=True)
    for _ in range(3):
        x = torch.randn(2, 8, 4, 6, dtype=torch.float64).contiguous(memory_format=torch.channels_last)
        a, b = x.clone().requires_grad_(), x.clone().requires_grad_()
        out_ours, out_ref = compiled(a), ref(b)
        torch.testing.assert_close(out_ours, out_ref, rtol=1e-10, atol=1e-10)
        out_ours.square().sum().backward()
        out_ref.square().sum().backward()
        torch.testing.assert_close(a.grad, b.grad, rtol=1e-9, atol=1e-10)
    assert calls, "the compiled channels_last training pass did not take the row form"
    for got, want in zip(ours.parameters(), ref.parameters()):
        torch.testing.assert_close(got.grad, want.grad)
    for got, want in zip(ours.buffers(), ref.buffers()):
        torch.testing.assert_close(got, want)
    assert int(ours.num_batches_tracked) == 3
    calls.clear()
    compiled(torch.randn(2, 8, 4, 6, dtype=torch.float64))  # NCHW
    ours.eval()
    compiled(torch.randn(2, 8, 4, 6, dtype=torch.float64).contiguous(memory_format=torch.channels_last))
    assert not calls


@pytest.mark.parametrize("mode", ["nearest", "bilinear"])
def test_compiled_upsample_is_interpolate_values_gradients_and_layout(mode, monkeypatch):
    """layers.upsample under torch.compile (aot_eager, fullgraph) takes the stacked-slice form for
    an exact doubling and gives F.interpolate's values and gradients in float64, in both memory
    layouts, keeping channels_last; other sizes, eager, and inputs no backward goes through (export,
    compiled inference) take F.interpolate itself."""
    import undeepvo.models.layers as layers

    def reference(t, size):
        extra = {} if mode == "nearest" else {"align_corners": False}
        return F.interpolate(t, size=size, mode=mode, **extra)

    calls = []
    doubled = layers._doubled
    monkeypatch.setattr(layers, "_doubled", lambda *args: calls.append(1) or doubled(*args))
    torch.manual_seed(0)
    for channels, channels_last in ((1, False), (4, False), (4, True)):
        x = torch.randn(2, channels, 5, 7, dtype=torch.float64)
        if channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        for size in ((10, 14), (9, 13)):
            torch._dynamo.reset()
            compiled = torch.compile(lambda t: layers.upsample(t, size, mode), backend="aot_eager", fullgraph=True)
            calls.clear()
            a, b = x.clone().requires_grad_(), x.clone().requires_grad_()
            got, want = compiled(a), reference(b, size)
            assert bool(calls) == (size == (10, 14)), (size, len(calls))
            torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
            if channels_last and size == (10, 14):
                assert got.is_contiguous(memory_format=torch.channels_last), got.stride()
            weights = torch.randn_like(want)
            (got * weights).sum().backward()
            (want * weights).sum().backward()
            torch.testing.assert_close(a.grad, b.grad, rtol=1e-12, atol=1e-12)
            calls.clear()
            torch.testing.assert_close(compiled(x), want.detach(), rtol=1e-12, atol=1e-12)  # no gradient
            with torch.no_grad():
                compiled(a)
            assert not calls
    calls.clear()
    torch.testing.assert_close(layers.upsample(x, (10, 14), mode), reference(x, (10, 14)), rtol=0, atol=0)
    assert not calls  # eager: F.interpolate itself
    torch.autograd.gradcheck(lambda t: doubled(doubled(t, 2, mode == "bilinear"), 3, mode == "bilinear"),
                             (torch.randn(1, 2, 3, 4, dtype=torch.float64, requires_grad=True),))
    with pytest.raises(ValueError, match="mode must be"):
        layers.upsample(x, (10, 14), "bicubic")
