"""The fast (compiled) training step optimises the same loss as the eager one."""

from __future__ import annotations

import copy
import warnings

import pytest
import torch

from undeepvo.bench import random_training_batch
from undeepvo.config import resolve_config
from undeepvo.losses.undeepvo import TERMS, UnDeepVOLoss
from undeepvo.models.undeepvo import UnDeepVO
from undeepvo.training.distributed import DistInfo
from undeepvo.training.step import TrainStep, adam, should_compile

CPU = DistInfo(rank=0, world_size=1, local_rank=0, device=torch.device("cpu"))


def _step(config, compile: bool, model=None):
    torch.manual_seed(0)
    model = model if model is not None else UnDeepVO(config).train()
    optimizer = adam(model.parameters(), config["train"])  # the trainer's optimizer
    scaler = torch.amp.GradScaler("cpu", enabled=False)
    step = TrainStep(model, model, UnDeepVOLoss(config["loss"]), optimizer, scaler, precision="fp32", dist=CPU,
                     grad_clip=None, compile=compile)
    return model, step


def _relative(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).norm() / b.norm().clamp(min=1e-12))


def _assert_same_loss_and_gradients(ref, got, grad_rtol: float, param_rtol: float | None = None) -> None:
    """``ref``, ``got``: ``(total, terms, model)`` after backward. Total and every term within 1e-4
    relative; the whole gradient (every parameter's, concatenated) within ``grad_rtol``, and each
    non-zero parameter gradient (more than 20 of them) within ``param_rtol`` (default: ``grad_rtol``).

    Per parameter, float32 rounding alone reaches 1e-4 on small tensors: with the networks
    compiled, a 3-element head bias differs by 1.00025e-4 (channels_last). A wrong operation
    differs by orders of magnitude more, on both measures."""
    param_rtol = grad_rtol if param_rtol is None else param_rtol
    (total_r, terms_r, model_r), (total_g, terms_g, model_g) = ref, got
    assert abs(float(total_g) - float(total_r)) <= 1e-4 * abs(float(total_r))
    for name in TERMS:
        assert abs(float(terms_g[name]) - float(terms_r[name])) <= 1e-4 * abs(float(terms_r[name])) + 1e-9, name
    grads_r, grads_g = [], []
    for (name, p_r), p_g in zip(model_r.named_parameters(), model_g.parameters()):
        if p_r.grad is None or p_r.grad.norm() == 0:
            continue
        assert _relative(p_g.grad, p_r.grad) <= param_rtol, name
        grads_r.append(p_r.grad.flatten())
        grads_g.append(p_g.grad.flatten())
    assert len(grads_r) > 20
    assert _relative(torch.cat(grads_g), torch.cat(grads_r)) <= grad_rtol


@pytest.mark.slow
def test_compiled_step_matches_eager_loss_terms_and_gradients():
    """Loss and networks compiled against eager, with the cpu preset's channels_last networks (the
    layout in which replicate padding failed inductor's stride check) on an NCHW batch, as the
    trainer feeds them: same loss, same gradients. Layout
    against layout: test_channels_last_step_optimises_the_same_loss. The NCHW variant (the paper
    preset's layout) passes too, but a cold compile of each costs ~5 minutes on 2 cores, so the
    suite runs the preset that trains compiled by default on a CPU."""
    config = resolve_config("cpu", overrides=["data.size=[64, 32]", "train.batch_size=2"])
    assert config["train"]["channels_last"]
    batch = random_training_batch(config)
    eager_model, eager = _step(config, compile=False)
    fast_model = copy.deepcopy(eager_model)
    eager_model, fast_model = (m.to(memory_format=torch.channels_last) for m in (eager_model, fast_model))
    fast_model, fast = _step(config, compile=True, model=fast_model)
    total_e, terms_e, _, _ = eager.compute_loss(batch)
    total_e.backward()
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # a fallback to eager would make the test vacuous
        total_f, terms_f, _, _ = fast._first_compiled_loss(batch)
    assert fast.compiled, "torch.compile fell back to eager"
    _assert_same_loss_and_gradients((total_e, terms_e, eager_model), (total_f, terms_f, fast_model), grad_rtol=1e-4,
                                    param_rtol=1e-3)


def test_compile_failure_falls_back_to_eager_with_one_warning(monkeypatch):
    config = resolve_config("cpu", overrides=["data.size=[64, 32]", "train.batch_size=2"])
    batch = random_training_batch(config)
    model, step = _step(config, compile=True)

    def broken(*args, **kwargs):
        raise RuntimeError("no C++ compiler found")

    step._loss = broken  # what a failing inductor backend looks like at the first call
    with pytest.warns(RuntimeWarning, match="training continues eagerly"):
        applied, total, *_ = step(batch)
    assert applied and torch.isfinite(total)
    assert not step.compiled and step.compile_seconds is not None
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert step(batch)[0]  # later steps are plain eager steps, with no further warning


def test_auto_compile_only_for_runs_long_enough_to_win_it_back():
    assert should_compile("auto", 5000, None) and should_compile("auto", None, 60.0)
    assert not should_compile("auto", 50, None) and not should_compile("auto", None, 2.0)
    assert should_compile(True, 10, None) and not should_compile(False, 10_000, None)
    with pytest.raises(ValueError, match="train.compile"):
        should_compile("yes", 10, None)


def test_auto_precision_is_bf16_only_where_the_device_computes_it_natively(monkeypatch):
    from undeepvo.errors import ConfigError
    from undeepvo.utils import precision as prec

    assert resolve_config("cpu")["train"]["precision"] == "auto"
    assert resolve_config("paper")["train"]["precision"] == "fp32"  # the paper's default is untouched
    for amx, avx512_bf16, expected in ((False, False, "fp32"), (True, False, "bf16"), (False, True, "bf16")):
        monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda amx=amx: amx)
        monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda v=avx512_bf16: v)
        assert prec.resolve_precision("auto", "cpu") == expected
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert prec.resolve_precision("auto", "cuda") == "fp32"
    assert prec.resolve_precision("fp32", "cpu") == "fp32" and prec.resolve_precision("bf16", "cpu") == "bf16"
    with pytest.raises(ConfigError, match="train.precision=fp16 needs a CUDA GPU"):
        prec.resolve_precision("fp16", "cpu")
    with pytest.raises(ConfigError, match="train.precision must be one of"):
        prec.resolve_precision("fp8", "cpu")


def test_channels_last_step_optimises_the_same_loss():
    """The cpu preset trains channels_last networks (a memory layout for oneDNN) on the trainer's NCHW
    batches: same loss, same gradients as NCHW networks. A channels_last batch gives them too (the
    step hands the loss NCHW images either way)."""
    config = resolve_config("cpu", overrides=["data.size=[64, 32]", "train.batch_size=2"])
    assert config["train"]["channels_last"]
    batch = random_training_batch(config)
    nchw_model, nchw = _step(config, compile=False)
    nhwc_models = [copy.deepcopy(nchw_model).to(memory_format=torch.channels_last) for _ in range(2)]
    total_a, terms_a, _, _ = nchw.compute_loss(batch)
    total_a.backward()
    nhwc_batch = {k: v.contiguous(memory_format=torch.channels_last) if v.ndim == 4 else v for k, v in batch.items()}
    assert nhwc_batch["left_k"].is_contiguous(memory_format=torch.channels_last)
    for fed, model in zip((batch, nhwc_batch), nhwc_models):
        nhwc_model, nhwc = _step(config, compile=False, model=model)
        total_b, terms_b, _, _ = nhwc.compute_loss(fed)
        total_b.backward()
        _assert_same_loss_and_gradients((total_a, terms_a, nchw_model), (total_b, terms_b, nhwc_model), grad_rtol=1e-3)
