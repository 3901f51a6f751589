"""The readable table of a benchmark result."""

from __future__ import annotations

import math

TARGETS = {"pose_hz": 400.0, "full_hz": 30.0, "peak_rss_mb": 400.0}
# Which direction meets a target.
TARGET_IS_MINIMUM = {"pose_hz": True, "full_hz": True, "peak_rss_mb": False}


# The rate targets and the entry of the report's ``ceiling_hz`` that bounds each.
CEILING_OF_TARGET = {"pose_hz": "pose", "full_hz": "full"}


def targets_met(report: dict) -> dict:
    """``{key: {"target", "value", "met"}}`` of :data:`TARGETS` for one model report. The rate
    targets also get ``ceiling`` (the report's ``ceiling_hz`` for that rate) and ``reachable``
    (whether the target lies at or below it), where the report has a ceiling."""
    out = {}
    for key, target in TARGETS.items():
        value = report.get(key)
        met = None if value is None else (value >= target if TARGET_IS_MINIMUM[key] else value <= target)
        out[key] = {"target": target, "value": value, "met": met}
        if key in CEILING_OF_TARGET and report.get("ceiling_hz"):
            ceiling = report["ceiling_hz"][CEILING_OF_TARGET[key]]
            out[key].update(ceiling=ceiling, reachable=ceiling >= target)
    return out


def fmt_number(value, digits: int = 1) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "n/a"
    return f"{value:.{digits}f}"


def rates_line(v: dict) -> str:
    return (
        f"{v['variant']:<20} batch {v['batch']:>2}: pose {fmt_number(v['pose_hz'])} Hz, "
        f"depth {fmt_number(v['depth_hz'])} Hz, full {fmt_number(v['full_hz'])} Hz"
    )


def _model_table(report: dict, model: dict) -> list[str]:
    W, H = model["size"]
    name = f"{model['preset']} preset" if model.get("preset") else f"checkpoint {model.get('checkpoint')}"
    params = model.get("params", {})
    lines = [
        f"{name}, width {model['width']}, {W}x{H}, "
        f"{params.get('pose', 0) / 1e6:.1f}M pose + {params.get('depth', 0) / 1e6:.1f}M depth parameters",
        f"  {'variant':<20}{'batch':>6}{'pose Hz':>10}{'depth Hz':>10}{'full Hz':>10}{'full ms':>10}",
    ]
    for v in report["variants"]:
        mark = " *" if v["variant"] == report["best_variant"] and v["batch"] == 1 else ""
        latency = f"  (stream of {v['workers']} frames in flight; latency {fmt_number(v['latency_ms'], 1)} ms)" if "latency_ms" in v else ""
        lines.append(
            f"  {v['variant']:<20}{v['batch']:>6}{fmt_number(v['pose_hz']):>10}{fmt_number(v['depth_hz']):>10}"
            f"{fmt_number(v['full_hz']):>10}{fmt_number(v['full_ms'], 2):>10}{mark}{latency}"
        )
    for variant, reason in report.get("skipped", {}).items():
        lines.append(f"  {variant:<20} skipped: {reason}")
    g, a, f = report["gflop_per_frame"], report["gflops"], report["peak_fraction"]
    lines.append(
        f"  * best at batch 1: {report['best_variant']}. Cost per frame: pose {g['pose']:.3f} GFLOP, depth {g['depth']:.3f} GFLOP; "
        f"achieved pose {a['pose']:.0f}, depth {a['depth']:.0f}, full {a['full']:.0f} GFLOP/s "
        f"= {100 * f['full']:.0f}% of the {report['peak_fraction_of']} measured"
    )
    rss = ", ".join(f"{k} {fmt_number(v, 0)} MiB" for k, v in report["peak_rss_mb_by_variant"].items())
    lines.append(f"  peak RSS, inference-only process (batch 1): {rss}")
    if report.get("onnx_handoff"):
        h = report["onnx_handoff"]
        lines.append(
            "  onnxruntime pose + depth in turn, 2-thread pools: "
            + "; ".join(f"{label} full {fmt_number(h[k]['full_hz'])} Hz vs {fmt_number(h[k]['implied_full_hz'])} implied "
                        f"(x{fmt_number(h[k]['full_over_implied'], 2)}), depth {fmt_number(h[k]['depth_after_pose_ms'], 1)} ms "
                        f"right after pose vs {fmt_number(h[k]['depth_after_pause_ms'], 1)} ms after a pause"
                        for k, label in (("spin", "spinning"), ("no_spin", "not spinning")))
        )
    t = report["targets"]
    checks = []
    for key, label, unit in (("pose_hz", "pose", "Hz"), ("full_hz", "full", "Hz"), ("peak_rss_mb", "RSS", "MiB")):
        sign = ">=" if TARGET_IS_MINIMUM[key] else "<="
        verdict = {True: "met", False: "NOT met", None: "n/a"}[t[key]["met"]]
        checks.append(f"{label} {fmt_number(t[key]['value'])} {sign} {t[key]['target']:.0f} {unit}: {verdict}")
    lines.append("  targets (best setting, batch 1): " + "; ".join(checks))
    if report.get("ceiling_hz"):
        c = report["ceiling_hz"]
        out_of_reach = [net for key, net in CEILING_OF_TARGET.items() if t[key].get("reachable") is False]
        lines.append(
            f"  ceiling at 100% of the fastest peak measured ({report['ceiling_of']}): pose {fmt_number(c['pose'])} Hz, "
            f"depth {fmt_number(c['depth'])} Hz, full {fmt_number(c['full'])} Hz"
            + (f"; the {' and '.join(out_of_reach)} target{'s lie' if len(out_of_reach) > 1 else ' lies'} above it: "
               "out of reach on this CPU at this model's multiply-add count" if out_of_reach else "")
        )
    return lines


def training_line(preset: str, tr: dict) -> str:
    """One line of :func:`undeepvo.bench.training.bench_training`'s result."""
    head = (
        f"training, {preset} preset (width {tr['width']}/{tr['pose_width']}, {tr['size'][0]}x{tr['size'][1]}, "
        f"batch {tr['batch_size']}, full loss, Adam): eager fp32 {fmt_number(tr['eager_samples_per_s'], 2)}"
    )
    layout = " channels_last" if tr.get("channels_last") else ""
    if tr.get("eager_precision_samples_per_s") is not None:
        head += f", eager {tr['precision']}{layout} {fmt_number(tr['eager_precision_samples_per_s'], 2)}"
    if tr["fast_samples_per_s"] is None:
        return head + " samples/s"
    fell_back = "" if tr["fast_compiled"] else " (compilation failed: eager fallback)"
    return (
        f"{head}, fast ({tr['precision']}{layout}, compiled loss and networks) {fmt_number(tr['fast_samples_per_s'], 2)} samples/s = "
        f"x{fmt_number(tr['speedup'], 2)} over fp32 eager (x{fmt_number(tr['compile_speedup'], 2)} from compiling)"
        f"{fell_back}; compile {fmt_number(tr['compile_seconds'], 0)} s"
    )


def backends_line(result: dict) -> str:
    """What users run (:mod:`undeepvo.bench.backends`): each back end's frames/s, networks included."""
    rates = ", ".join(f"{name}{' (default)' if name == result['default_backend'] else ''} {fmt_number(r['hz'])} Hz "
                      f"({fmt_number(r['ms_per_frame'], 1)} ms)" for name, r in result["backends"].items())
    return (f"infer as users run it (fp32 networks + pose back end, batch 1, streaming, {result['frames'] - result['warmup']} "
            f"frames of a synthetic drive after {result['warmup']} of warm-up): {rates}; refined_hz {fmt_number(result['refined_hz'])}")


def format_bench_table(result: dict) -> str:
    """A readable summary of :func:`run_bench`'s result."""
    m = result["machine"]
    lines = [
        f"undeepvo bench: {m['cpu']} ({m['logical_cpus']} logical CPUs, {m['cpu_capability']}), "
        f"torch {m['torch']}, onnxruntime {m['onnxruntime']}, {m['threads']} threads, "
        f"load average {m.get('load_average_before')} -> {m.get('load_average_after')}",
        f"matmul peak: fp32 {result['matmul_peak_gflops']:.0f} GFLOP/s, bf16 {result['matmul_peak_gflops_bf16']:.0f} GFLOP/s"
        + (f"; int8 (ONNX Runtime, 1024x1024) {result['matmul_peak_gops_int8']:.0f} GOP/s" if result.get("matmul_peak_gops_int8") else "")
        + (f"; int8 (oneDNN) {result['matmul_peak_gops_int8_onednn']:.0f} GOP/s" if result.get("matmul_peak_gops_int8_onednn") else ""),
        "",
    ]
    lines += _model_table(result, result["model"])
    if result.get("backends"):
        lines += ["", backends_line(result)]
    if "comparison" in result:
        lines += [""] + _model_table(result["comparison"], result["comparison"]["model"])
    for preset, tr in result.get("training", {}).items():
        lines += ["", training_line(preset, tr)]
    if result["settings"]["quick"]:
        lines.append("(--quick: minimal iterations, numbers are rough)")
    return "\n".join(lines)
