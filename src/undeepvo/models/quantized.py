"""Static int8 versions of the networks, written as quantise-dequantise (QDQ) graphs for TorchInductor.

:func:`quantize_static` returns a copy of a network in which every convolution (and, on
request, every linear layer) reads int8 data: its input is quantised to uint8 per tensor, with
a range calibrated on real frames, and its weights to int8 per output channel. Everything
between those layers (ELU, upsampling, concatenation, the depth heads' conversion to metres)
stays float32, and so does every layer's output: nothing is quantised after a layer, so the depth
logits and the pose vector keep their full precision.

The graph is *reference* arithmetic: ``dequantize(quantize(x)) -> conv(dequantize(w_int8))``
with the ``quantized_decomposed`` operators that PyTorch's own PT2E quantisation emits. Run
eagerly, it is the float model with rounded inputs and weights (slow, exact, what the tests
check). Compiled by TorchInductor with *freezing* (``undeepvo export --format aoti --precision
int8``), the x86 quantisation passes turn each such pattern into one oneDNN int8 convolution
(``onednn::qconv_pointwise``, AVX512-VNNI or AMX where the CPU has them) with prepacked weights,
and fuse each ELU with the next layer's quantisation into one loop. On 2 cores of a Zen 4 EPYC
an int8 convolution ran 1.7-2.2x faster than the same one in bf16 (measured per layer of the
paper-size depth network; ``onednn`` has no ELU post-op for int8, hence the separate loop).

Why no output quantisation and no uint8 tensors between layers: a ``uint8`` tensor between
layers saves one memory pass per layer, but every consumer of a tensor then needs the same
scale (a skip connection feeds an encoder convolution and a decoder concatenation with very
different ranges), and the depth logits would lose the precision that ``exp`` turns into
several percent of depth. Inductor fuses the quantisation into the preceding loop anyway.

BatchNorm (the ``cpu`` preset) is folded into its convolution *before* the weights are
quantised, so the int8 weights are those of the folded convolution. Replicate padding becomes an
explicit pad ahead of the quantisation (oneDNN pads with zeros only).

Calibration: per-tensor min/max of every quantised layer's input over the calibration inputs
(:func:`calibrate`), widened to include 0 so that zero padding is exact.
"""

from __future__ import annotations

import copy

import torch
import torch.nn as nn
import torch.nn.functional as F

try:  # registers torch.ops.quantized_decomposed (PyTorch's own QDQ operators)
    import torch.ao.quantization.fx._decomposed  # noqa: F401
except ImportError:  # pragma: no cover - present in every supported torch; checked where used
    pass

_QD = torch.ops.quantized_decomposed


def check_available() -> None:
    """Raise a clear :class:`~undeepvo.errors.UndeepvoError` where this torch lacks the QDQ operators."""
    from undeepvo.errors import UndeepvoError

    try:
        _QD.quantize_per_tensor.default
    except (AttributeError, RuntimeError):
        raise UndeepvoError(f"torch {torch.__version__} has no quantized_decomposed operators: the int8 compiled "
                            "path needs them") from None


QUANT_MIN, QUANT_MAX = 0, 255  # uint8 activations


def weight_levels() -> int:
    """The largest int8 weight code on this CPU: 127, or 63 (7 bits) where it has neither VNNI nor AMX.

    Without them, oneDNN's int8 convolution (AVX2, ``vpmaddubsw``) adds pairs of u8 x s8 products
    in int16, which saturates unless one factor loses a bit. Measured on a Zen 3 (AVX2): a compiled
    two-layer network was off its QDQ reference by up to 17 % of its output range with 8-bit weights,
    and by 3e-7 with 7-bit ones (7-bit inputs instead also fixed it, but the pose network needs its
    inputs' fine detail). ONNX Runtime's ``reduce_range`` (export_quantize.py) is the same cure.
    """
    probes = [getattr(torch.cpu, name, None) for name in ("_is_vnni_supported", "_is_amx_tile_supported")]
    return 127 if any(probe() for probe in probes if probe is not None) else 63


WEIGHT_MAX = weight_levels()  # int8 weights, symmetric per output channel (7 bits without VNNI: see above)


def activation_qparams(low: float, high: float) -> tuple[float, int]:
    """``(scale, zero_point)`` of uint8 covering ``[low, high]`` (widened to contain 0, which then
    has an exact code: zero padding and ReLU-like zeros are represented without error)."""
    low, high = min(float(low), 0.0), max(float(high), 0.0)
    if high - low < 1e-8:
        high = low + 1e-8
    scale = (high - low) / (QUANT_MAX - QUANT_MIN)
    zero_point = int(min(QUANT_MAX, max(QUANT_MIN, round(QUANT_MIN - low / scale))))
    return float(scale), zero_point


def quantize_weight(weight: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``weight (C_out, ...)`` float -> ``(int8 weight, per-channel scale (C_out,))``, symmetric."""
    w = weight.detach().float()
    scale = w.reshape(len(w), -1).abs().amax(1).clamp_min(1e-12) / WEIGHT_MAX
    shape = (-1,) + (1,) * (w.ndim - 1)
    q = torch.clamp(torch.round(w / scale.reshape(shape)), -WEIGHT_MAX - 1, WEIGHT_MAX).to(torch.int8)
    return q, scale


def fake_quantize(x: torch.Tensor, scale: float, zero_point: int) -> torch.Tensor:
    """``dequantize(quantize(x))`` to uint8, per tensor, float32: ``x`` as an int8 layer reads it."""
    q = _QD.quantize_per_tensor.default(x.float(), scale, zero_point, QUANT_MIN, QUANT_MAX, torch.uint8)
    return _QD.dequantize_per_tensor.default(q, scale, zero_point, QUANT_MIN, QUANT_MAX, torch.uint8)


class _QuantizedLayer(nn.Module):
    """Shared part of :class:`QdqConv2d` and :class:`QdqLinear`: int8 weights, per-channel scales,
    the input's ``(scale, zero_point)``, and a float32 bias."""

    def __init__(self, layer: nn.Conv2d | nn.Linear, input_scale: float, input_zero_point: int):
        super().__init__()
        q, scale = quantize_weight(layer.weight)
        self.register_buffer("weight_int8", q)
        self.register_buffer("weight_scale", scale)
        self.register_buffer("weight_zero_point", torch.zeros(len(q), dtype=torch.int64))
        bias = layer.bias.detach().float().clone() if layer.bias is not None else None
        self.register_buffer("bias", bias)
        self.input_scale, self.input_zero_point = float(input_scale), int(input_zero_point)

    def dequantized_weight(self) -> torch.Tensor:
        return _QD.dequantize_per_channel.default(self.weight_int8, self.weight_scale, self.weight_zero_point, 0,
                                                  -WEIGHT_MAX - 1, WEIGHT_MAX, torch.int8)

    def extra_repr(self) -> str:
        return f"input_scale={self.input_scale:.4g}, input_zero_point={self.input_zero_point}"


class QdqConv2d(_QuantizedLayer):
    """A calibrated ``nn.Conv2d`` on int8 data. Shapes as the convolution it replaces:
    ``(B, C_in, H, W) -> (B, C_out, H', W')`` float32."""

    def __init__(self, conv: nn.Conv2d, input_scale: float, input_zero_point: int):
        if conv.groups != 1 or isinstance(conv.padding, str):
            raise ValueError("QdqConv2d supports groups=1 and explicit integer padding")
        super().__init__(conv, input_scale, input_zero_point)
        self.stride, self.dilation = tuple(conv.stride), tuple(conv.dilation)
        self.replicate = conv.padding_mode == "replicate"
        if conv.padding_mode not in ("zeros", "replicate"):
            raise ValueError(f"QdqConv2d: padding_mode {conv.padding_mode!r} is not supported")
        self.pad_hw = tuple(conv.padding)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        padding = self.pad_hw
        if self.replicate:  # ahead of the quantisation: oneDNN pads with zeros only
            ph, pw = self.pad_hw
            x = F.pad(x, [pw, pw, ph, ph], mode="replicate")
            padding = (0, 0)
        x = fake_quantize(x, self.input_scale, self.input_zero_point)
        return F.conv2d(x, self.dequantized_weight(), self.bias, self.stride, padding, self.dilation)


class QdqLinear(_QuantizedLayer):
    """A calibrated ``nn.Linear`` on int8 data: ``(B, in) -> (B, out)`` float32."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.linear(fake_quantize(x, self.input_scale, self.input_zero_point), self.dequantized_weight(), self.bias)


def fold_batch_norms(net: nn.Module) -> nn.Module:
    """In place: every ``Conv2d`` directly followed by a ``BatchNorm2d`` in an ``nn.Sequential``
    becomes one convolution (eval-mode statistics) and the BatchNorm an ``nn.Identity``."""
    from torch.nn.utils.fusion import fuse_conv_bn_eval

    for module in net.modules():
        if not isinstance(module, nn.Sequential):
            continue
        for i in range(len(module) - 1):
            conv, bn = module[i], module[i + 1]
            if isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d):
                module[i] = fuse_conv_bn_eval(conv.eval(), bn.eval())
                module[i + 1] = nn.Identity()
    return net


@torch.no_grad()
def calibrate(net: nn.Module, batches, layer_types=(nn.Conv2d,)) -> dict[str, tuple[float, float]]:
    """``{module name: (min, max)}`` of the input of every ``layer_types`` module of ``net`` over
    ``batches`` (each a tuple of ``net``'s positional arguments), running ``net`` in eval mode."""
    ranges: dict[str, tuple[float, float]] = {}

    def hook(name):
        def record(module, inputs, output):
            x = inputs[0]
            low, high = x.min().item(), x.max().item()
            old = ranges.get(name)
            ranges[name] = (low, high) if old is None else (min(old[0], low), max(old[1], high))
        return record

    handles = [m.register_forward_hook(hook(name)) for name, m in net.named_modules() if isinstance(m, layer_types)]
    try:
        net.eval()
        for args in batches:
            net(*args)
    finally:
        for handle in handles:
            handle.remove()
    return ranges


class CastLayer(nn.Module):
    """A layer computed in ``dtype``: its input cast to ``dtype``, its output back to float32."""

    def __init__(self, layer: nn.Module, dtype: torch.dtype):
        super().__init__()
        self.layer, self.dtype = copy.deepcopy(layer).to(dtype), dtype

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.layer(x.to(self.dtype)).float()


def first_convolution(net: nn.Module) -> str:
    """The name of the first ``Conv2d`` of ``net`` (in ``named_modules`` order)."""
    return next(name for name, m in net.named_modules() if isinstance(m, nn.Conv2d))


def quantize_static(net: nn.Module, batches, linear: bool = False, keep_float=(), float_dtype: torch.dtype = torch.float32) -> nn.Module:
    """A copy of ``net`` (eval mode, float32) with every ``Conv2d`` (and with ``linear`` every
    ``Linear``) replaced by its calibrated int8 QDQ form; BatchNorms folded first.

    Args:
        net: a float network (left untouched).
        batches: iterable of argument tuples for ``net``, e.g. ``[(images,), ...]`` for the depth
            network or ``[(frames_k, frames_k1), ...]`` for the pose network; the calibration data.
        linear: quantise the fully connected layers too.
        keep_float: names of layers (as in ``net.named_modules()``) to leave in float, computed in
            ``float_dtype`` (e.g. bf16 on a CPU that has it).

    Raises:
        ValueError: a layer never ran on the calibration data (it would have no range).
    """
    check_available()
    layer_types = (nn.Conv2d, nn.Linear) if linear else (nn.Conv2d,)
    net = fold_batch_norms(copy.deepcopy(net).float().eval())
    ranges = calibrate(net, batches, layer_types)
    names = {id(m): n for n, m in net.named_modules()}
    replaced = 0
    for parent in list(net.modules()):
        for child_name, child in list(parent.named_children()):
            name = names.get(id(child))
            if name in keep_float:
                if float_dtype != torch.float32:
                    setattr(parent, child_name, CastLayer(child, float_dtype))
                continue
            if not isinstance(child, layer_types):
                continue
            if name not in ranges:
                raise ValueError(f"quantize_static: layer {name!r} did not run on the calibration data")
            scale, zero_point = activation_qparams(*ranges[name])
            kind = QdqConv2d if isinstance(child, nn.Conv2d) else QdqLinear
            setattr(parent, child_name, kind(child, scale, zero_point))
            replaced += 1
    if replaced == 0:
        raise ValueError("quantize_static: the network has no layer to quantise")
    return net
