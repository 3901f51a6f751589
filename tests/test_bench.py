"""`undeepvo bench`: a --quick run yields the documented JSON with sane numbers (no timing thresholds).

The runs use one thread: on a shared 2-core machine, two OpenMP threads whose core is taken by
another process spin at every barrier and tiny networks then run 100x slower.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import pytest
import torch

from undeepvo.bench import (
    FAST_VARIANT,
    INT8_VARIANT,
    ONNX_VARIANT,
    TARGETS,
    TORCH_VARIANTS,
    Timing,
    count_flops,
    parse_size,
    peak_rss_mb,
    run_bench,
    seconds_per_call,
)
from undeepvo.bench.inference import AOTI_INT8_VARIANT, AOTI_PRECISIONS
from undeepvo.bench.report import targets_met
from undeepvo.cli import main
from undeepvo.errors import ConfigError
from undeepvo.models import DepthNet, PoseNet
from undeepvo.utils.precision import native_bf16


def positive_finite(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) and value > 0


def assert_model_report(report: dict, batch: int):
    for key in ("pose_hz", "depth_hz", "full_hz", "peak_rss_mb"):
        assert positive_finite(report[key]), (key, report[key])
    names = {(v["variant"], v["batch"]) for v in report["variants"]}
    # bf16 is skipped, with its reason, on CPUs without bf16 kernels (AVX2), where it takes minutes a
    # call; the compiled variant under --quick, where compiling would take most of the time.
    skipped = set(report["skipped"]) - set(AOTI_PRECISIONS)
    assert all(report["skipped"][variant].startswith("--quick") for variant in AOTI_PRECISIONS)
    assert skipped <= {name for name, (precision, _) in TORCH_VARIANTS.items() if precision == "bf16"}
    assert all("no bf16 kernels" in report["skipped"][name] for name in skipped)
    expected = {(name, b) for name in [*TORCH_VARIANTS, ONNX_VARIANT, INT8_VARIANT] if name not in skipped for b in (1, batch)}
    assert names == expected | {(FAST_VARIANT, 1)}  # the fast path streams single frames
    for v in report["variants"]:
        assert all(positive_finite(v[k]) for k in ("pose_hz", "depth_hz", "full_hz", "pose_ms", "depth_ms", "full_ms")), v
    fast = next(v for v in report["variants"] if v["variant"] == FAST_VARIANT)
    assert positive_finite(fast["latency_ms"]) and fast["workers"] >= 1 and fast["precision"] == "int8"
    assert set(report["peak_rss_mb_by_variant"]) >= {ONNX_VARIANT, INT8_VARIANT, FAST_VARIANT}
    handoff = report["onnx_handoff"]
    for mode in ("spin", "no_spin"):
        h = handoff[mode]
        assert h["implied_full_hz"] == pytest.approx(1 / (1 / h["pose_hz"] + 1 / h["depth_hz"]))
        assert h["full_over_implied"] == pytest.approx(h["full_hz"] / h["implied_full_hz"])
    best = next(v for v in report["variants"] if v["variant"] == report["best_variant"] and v["batch"] == 1)
    assert best["full_hz"] == report["full_hz"] == max(v["full_hz"] for v in report["variants"] if v["batch"] == 1)
    for net in ("pose", "depth", "full"):
        assert positive_finite(report["gflop_per_frame"][net]) and positive_finite(report["gflops"][net])
        assert positive_finite(report["peak_fraction"][net])
    assert report["gflop_per_frame"]["full"] == pytest.approx(report["gflop_per_frame"]["pose"] + report["gflop_per_frame"]["depth"])
    assert set(report["targets"]) == set(TARGETS)
    for key, t in report["targets"].items():
        assert t["target"] == TARGETS[key] and t["value"] == report[key] and isinstance(t["met"], bool)
    for key, net in (("pose_hz", "pose"), ("full_hz", "full")):
        t = report["targets"][key]
        assert t["ceiling"] == report["ceiling_hz"][net] and t["reachable"] == (t["ceiling"] >= t["target"])


def test_quick_bench_cli_writes_the_documented_json(tmp_path, capsys):
    out = tmp_path / "bench.json"
    argv = ["bench", "--quick", "--preset", "cpu", "--size", "64x32", "--train-size", "64x32", "--batch", "2", "--threads", "1", "--json", str(out)]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "pose Hz" in printed and "targets" in printed and "training, cpu preset" in printed
    result = json.loads(out.read_text())

    assert_model_report(result, batch=2)
    # The ceiling: each rate at 100 % of the fastest peak of the run (both models share the peaks).
    peaks = {key: result[key] for key in ("matmul_peak_gflops", "matmul_peak_gflops_bf16", "matmul_peak_gops_int8", "matmul_peak_gops_int8_onednn")}
    for model in (result, result["comparison"]):
        assert model["ceiling_of"] == max(peaks, key=peaks.get)
        for net in ("pose", "depth", "full"):
            assert model["ceiling_hz"][net] * model["gflop_per_frame"][net] == pytest.approx(peaks[model["ceiling_of"]])
    assert "ceiling at 100% of the fastest peak measured" in printed
    assert result["model"]["preset"] == "cpu" and result["model"]["width"] == 0.25 and result["model"]["size"] == [64, 32]
    assert positive_finite(result["matmul_peak_gflops"]) and positive_finite(result["matmul_peak_gflops_bf16"])
    assert positive_finite(result["matmul_peak_gops_int8"]) and positive_finite(result["matmul_peak_gops_int8_onednn"])
    train = result["training"]["cpu"]  # --quick: the cpu preset, eager only (no minutes of compiling)
    assert positive_finite(train["eager_samples_per_s"]) and train["fast_samples_per_s"] is None
    assert train["size"] == [64, 32] and train["batch_size"] == 4
    # The cpu preset's precision is "auto": bf16 where this CPU computes it natively, else fp32, and
    # it trains channels_last; the eager fp32 NCHW reference is always timed, and eager at the
    # preset's precision and layout beside it (they differ in layout at least).
    assert train["precision"] == ("bf16" if native_bf16("cpu") else "fp32")
    assert train["channels_last"] is True
    assert positive_finite(train["eager_precision_samples_per_s"])
    assert "eager " + train["precision"] + " channels_last" in printed
    machine = result["machine"]
    assert machine["threads"] == 1 and machine["torch"] and machine["cpu"] is not None and machine["platform"]
    # The width is a choice: the other preset's model is reported beside it, at the same size.
    comparison = result["comparison"]
    assert comparison["model"]["width"] == 1.0 and comparison["model"]["size"] == [64, 32]
    assert_model_report(comparison, batch=2)
    # More channels cost more FLOPs: the counter really counts the convolutions.
    assert comparison["gflop_per_frame"]["depth"] > 10 * result["gflop_per_frame"]["depth"]
    # What users run: every back end, networks included; refined_hz is the default back end's.
    from undeepvo.inference.backends import BACKENDS, DEFAULT_BACKEND

    assert set(result["backends"]) == set(BACKENDS) and result["default_backend"] == DEFAULT_BACKEND
    assert result["refined_hz"] == result["backends"][DEFAULT_BACKEND]["hz"]
    for rates in result["backends"].values():
        assert positive_finite(rates["hz"]) and rates["frames"] == result["frames"] - result["warmup"]
        assert rates["ms_per_frame"] == pytest.approx(1e3 / rates["hz"])
    # The back ends do work on top of the networks: the network alone is the fastest path.
    assert result["backends"]["none"]["hz"] > result["backends"]["pair"]["hz"]
    assert "infer as users run it" in printed and "refined_hz" in printed


def test_bench_of_a_checkpoint_uses_its_model(tiny_checkpoint):
    result = run_bench(checkpoint=tiny_checkpoint, quick=True, batch=2, threads=1, compare=False, train=False)
    assert result["model"]["checkpoint"] == str(tiny_checkpoint)
    assert result["model"]["size"] == [64, 32] and result["model"]["width"] == 0.125
    assert "comparison" not in result and "training" not in result
    assert positive_finite(result["peak_rss_mb"])


@pytest.mark.parametrize("variant", list(AOTI_PRECISIONS))
def test_compiled_variant_times_what_export_aoti_writes(tmp_path, variant):
    # The bench's compiled variants (skipped under --quick): both batch sizes timed, the packages
    # kept for the memory probe, which loads them in a fresh process.
    from undeepvo.bench.inference import bench_aoti_variant
    from undeepvo.bench.memory import peak_rss_mb

    torch.manual_seed(0)
    depth_net, pose_net = DepthNet((64, 32), width=0.125).eval(), PoseNet((64, 32), width=0.125).eval()
    result = bench_aoti_variant(depth_net, pose_net, [1, 2], Timing.quick(), tmp_path, variant=variant)
    assert [v["batch"] for v in result["variants"]] == [1, 2]
    if variant == AOTI_INT8_VARIANT:
        assert result["compiled"]["precision"] == "int8" and result["compiled"]["calibration"]["kind"] == "synthetic"
        assert list(result["compiled"]["quantization"]["float_convolutions"]) == ["pose_net.encoder.0.0"]
    for v in result["variants"]:
        assert v["variant"] == variant and v["backend"] == "aoti" and v["precision"] == result["compiled"]["precision"]
        assert all(positive_finite(v[k]) for k in ("pose_hz", "depth_hz", "full_hz"))
    spec = {"backend": "aoti", "threads": 1, **result["paths"], "size": [64, 32], "iterations": 2}
    assert positive_finite(peak_rss_mb(spec))


def test_bench_refuses_a_size_the_checkpoint_was_not_trained_at(tiny_checkpoint):
    with pytest.raises(ConfigError, match="differs from the checkpoint's input size 64x32"):
        run_bench(checkpoint=tiny_checkpoint, size=(416, 128), quick=True, threads=1)


def test_cli_bench_bad_size_is_one_clear_error(capsys):
    assert main(["bench", "--quick", "--size", "416by128"]) == 2
    assert "--size must look like WIDTHxHEIGHT" in capsys.readouterr().err


def test_parse_size():
    assert parse_size("416x128") == (416, 128)
    assert parse_size("256X80") == (256, 80)
    for bad in ("416", "x128", "8x8", "a x b"):
        with pytest.raises(ConfigError):
            parse_size(bad)


def test_a_target_above_the_arithmetic_ceiling_is_reported_out_of_reach():
    # The paper preset on a 2-core AVX2 Zen 3 (stop 30): 12.8 GOP a frame against a 375 GOP/s
    # int8 peak allows at most 29.3 Hz, under the 30 Hz target; 0.667 GOP allows 562 Hz of pose.
    report = {"pose_hz": 247.0, "full_hz": 18.2, "peak_rss_mb": 336.0, "ceiling_hz": {"pose": 562.0, "depth": 30.9, "full": 29.3}}
    t = targets_met(report)
    assert t["pose_hz"] == {"target": 400.0, "value": 247.0, "met": False, "ceiling": 562.0, "reachable": True}
    assert t["full_hz"] == {"target": 30.0, "value": 18.2, "met": False, "ceiling": 29.3, "reachable": False}
    assert t["peak_rss_mb"] == {"target": 400.0, "value": 336.0, "met": True}
    # A report without a ceiling (an older JSON) keeps the three plain entries.
    assert "reachable" not in targets_met({"pose_hz": 1.0, "full_hz": 1.0, "peak_rss_mb": 1.0})["full_hz"]


def test_peak_rss_is_the_child_process_own():
    """ru_maxrss would report at least this (torch-loaded) process's RSS for any child; the probe
    must report only the child's own memory."""
    own_rss_kib = int(re.search(r"VmRSS:\s+(\d+)", Path("/proc/self/status").read_text()).group(1))
    assert own_rss_kib > 150 * 1024  # torch is imported here
    child_mb = peak_rss_mb({"backend": "none"})
    assert 1 < child_mb < 100  # a bare Python interpreter: the probe imports no package __init__


def test_seconds_per_call_runs_warmup_calibration_and_repeats():
    calls = []
    seconds = seconds_per_call(lambda: calls.append(1), Timing(warmup=2, repeats=3, min_repeat_s=0.0, max_iterations=1))
    assert len(calls) == 2 + 1 + 3  # warm-up, one calibration call, three single-call repeats
    assert seconds >= 0


def test_flops_scale_with_pixels():
    """Convolution FLOPs grow with the pixel count: 4x pixels (sizes divisible by 2**7) is 4x."""
    small = count_flops(DepthNet((256, 128), width=0.125), PoseNet((256, 128), width=0.125))
    large = count_flops(DepthNet((512, 256), width=0.125), PoseNet((512, 256), width=0.125))
    assert large["depth"] == 4 * small["depth"]
    assert small["full"] == small["pose"] + small["depth"] and small["pose"] > 0
