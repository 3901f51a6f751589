"""`make gpu-check`: every CUDA path of the project in one run of at most 8 minutes, and one table.

    python benchmarks/gpu_check.py [--dry-run] [--json OUT.json] [--work DIR]

No GPU had been available to the project, so every CUDA path was untested (issue 38, part 4).
On a CUDA machine this runs, in order, each in its own time box:

1. the CUDA tests (``pytest -k cuda tests/``: ``tests/test_cuda.py`` and any other test named for CUDA);
2. a 2-minute AMP training run (``train.precision=fp16``, GradScaler) of the paper preset on a small
   synthetic world rendered first, with a validation at the end: the whole loop (loader, steps,
   checkpoint, validation) on the GPU, and from its speed the time of a KITTI-sized epoch (20,000 pairs);
3. the bench at the paper and the cpu presets at 416x128: pose network at batch 1 (fp32 and fp16,
   the faster is reported), pose + depth, and the refined path as ``undeepvo infer`` runs it
   (batch 1, streaming, steady state after warm-up);
4. export parity on CUDA: the ONNX and TorchScript exports against the networks on the GPU.

Then it prints one table with the targets of issue 38: paper-preset pose at batch 1 >= 2,000 Hz,
the refined path >= 200 Hz at 416x128, a 20,000-pair paper-preset epoch < 10 minutes. Exit status 1
when a correctness check fails (tests, training, parity); a missed speed target is reported, not failed.

``--dry-run`` runs the same plan on the CPU with tiny sizes (64x32, a few steps, quick timing), so
that the script itself is tested where no GPU is (``tests/test_gpu_check.py``); its numbers mean
nothing and its targets are not judged.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
EPOCH_PAIRS = 20_000  # about KITTI odometry 00-08's training pairs
TARGETS = {"pose_hz": 2000.0, "refined_hz": 200.0, "epoch_minutes": 10.0}
BUDGET_S = 8 * 60


@dataclass(frozen=True)
class Plan:
    """What one run does: the real plan on CUDA, or the same steps tiny on the CPU (``--dry-run``)."""

    device: str
    size: tuple[int, int]  # bench and parity input (W, H)
    train_size: tuple[int, int]
    train_minutes: float | None
    train_steps: int | None
    synth_frames: int
    synth_size: tuple[int, int]
    bench_frames: int  # frames streamed through the refined path after warm-up
    quick_timing: bool
    pytest_args: tuple[str, ...]
    presets: tuple[str, ...] = ("paper", "cpu")
    dry_run: bool = False
    notes: list = field(default_factory=list)


def cuda_plan() -> Plan:
    return Plan(device="cuda", size=(416, 128), train_size=(416, 128), train_minutes=2.0, train_steps=None,
                synth_frames=120, synth_size=(416, 128), bench_frames=200, quick_timing=False,
                pytest_args=("-q", "-k", "cuda", "tests"))


def dry_plan() -> Plan:
    return Plan(device="cpu", size=(64, 32), train_size=(64, 32), train_minutes=None, train_steps=2,
                synth_frames=12, synth_size=(64, 32), bench_frames=3, quick_timing=True,
                pytest_args=("-q", "tests/test_cuda.py"), dry_run=True)


@dataclass
class Row:
    """One line of the table: what was checked, what came out, the target and the verdict."""

    check: str
    result: str
    target: str = ""
    status: str = "ok"  # ok | FAIL | met | missed | n/a
    value: float | None = None


def _sync(device: str) -> None:
    import torch

    if device == "cuda":
        torch.cuda.synchronize()


# -- 1. the CUDA tests ----------------------------------------------------------------------------


def run_cuda_tests(plan: Plan, timeout_s: float) -> list[Row]:
    command = [sys.executable, "-m", "pytest", *plan.pytest_args, "-p", "no:cacheprovider"]
    start = time.perf_counter()
    proc = subprocess.run(command, cwd=REPO, capture_output=True, text=True, timeout=timeout_s, check=False)
    last = (proc.stdout.strip().splitlines() or ["(no output)"])[-1]
    # pytest exits 5 when it selected no test; that is not a failure of the code.
    ok = proc.returncode in (0, 5)
    if not ok:
        sys.stderr.write(proc.stdout[-4000:] + proc.stderr[-2000:])
    return [Row("CUDA tests (" + " ".join(plan.pytest_args[1:]) + ")", f"{last} [{time.perf_counter() - start:.0f} s]",
                status="ok" if ok else "FAIL")]


# -- 2. the AMP training run ----------------------------------------------------------------------


def run_training(plan: Plan, work: Path) -> list[Row]:
    from undeepvo.config import resolve_config
    from undeepvo.synth.writer import synthesize
    from undeepvo.training.trainer import train

    data = work / "world"
    start = time.perf_counter()
    synthesize(data, sequences=["00", "09"], test_sequences=["09"], frames=plan.synth_frames, size=plan.synth_size,
               progress=False)
    synth_s = time.perf_counter() - start
    precision = "fp16" if plan.device == "cuda" else "fp32"  # fp16 autocast + GradScaler needs CUDA
    overrides = [f"data.root={json.dumps(str(data))}", f"data.size={json.dumps(list(plan.train_size))}",
                 f"train.precision={json.dumps(precision)}", "train.compile=false", "train.val_every=0",
                 "train.val_frames=20", "train.val_pose_frames=0", "data.num_workers=2" if plan.device == "cuda" else "data.num_workers=0"]
    if plan.dry_run:
        # At 64x32 the synthetic world's pairs look static to data.static_threshold; keep them all.
        overrides += ["model.width=0.0625", "model.pose_width=0.0625", "train.batch_size=2", "data.static_threshold=0"]
    config = resolve_config("paper", overrides=overrides)
    summary = train(config, work / "run", steps=plan.train_steps, minutes=plan.train_minutes, device=plan.device,
                    progress=False)
    sps = summary["samples_per_s"]
    val = summary["val"]
    finite = all(math.isfinite(val.get(k, math.nan)) for k in ("abs_rel", "trans_err_m"))
    ok = summary["step"] > 0 and finite
    epoch_min = EPOCH_PAIRS / sps / 60 if sps > 0 else float("inf")
    rows = [
        Row(f"AMP training ({precision}, paper preset, {plan.train_size[0]}x{plan.train_size[1]})",
            f"{summary['step']} steps in {summary['seconds']:.0f} s, {sps:.1f} samples/s; val abs_rel "
            f"{val.get('abs_rel', float('nan')):.3f} [synth {synth_s:.0f} s]", status="ok" if ok else "FAIL"),
        Row(f"paper-preset epoch of {EPOCH_PAIRS:,} pairs (eager, from the run's speed)", f"{epoch_min:.1f} min",
            f"< {TARGETS['epoch_minutes']:g} min", _verdict(plan, epoch_min <= TARGETS["epoch_minutes"]), epoch_min),
    ]
    return rows


# -- 3. the bench ---------------------------------------------------------------------------------


def bench_preset(plan: Plan, preset: str) -> list[Row]:
    """Pose at batch 1, pose + depth, and the refined path, for one preset at ``plan.size``."""
    import numpy as np
    import torch

    from undeepvo.bench.timing import Timing, random_frames, seconds_per_call
    from undeepvo.config import resolve_config
    from undeepvo.geometry.camera import Camera
    from undeepvo.inference.engine import InferenceEngine
    from undeepvo.inference.odometry import infer_frames
    from undeepvo.inference.refine import RefinedEngine
    from undeepvo.models.factory import build_models

    torch.manual_seed(0)
    W, H = plan.size
    config = resolve_config(preset, overrides=[f"data.size=[{W}, {H}]"])
    if plan.dry_run:
        config["model"]["width"] = config["model"]["pose_width"] = 0.0625
    depth_net, pose_net = build_models(config)
    camera = Camera(0.58 * W, 0.58 * W, (W - 1) / 2, (H - 1) / 2, W, H)
    timing = Timing.quick() if plan.quick_timing else Timing(warmup=10, repeats=5, min_repeat_s=0.5, max_iterations=2000)
    frame_k, frame_k1 = random_frames(1, plan.size)
    rates = {}
    precisions = ("fp32", "fp16") if plan.device == "cuda" else ("fp32",)
    for precision in precisions:
        engine = InferenceEngine(depth_net, pose_net, camera, plan.device, precision)
        k, k1 = frame_k.to(plan.device), frame_k1.to(plan.device)

        def pose(engine=engine, k=k, k1=k1):
            engine.pose_vectors(k, k1)
            _sync(plan.device)

        def full(engine=engine, k=k, k1=k1):
            engine.pose_vectors(k, k1)
            engine.depth(k1)
            _sync(plan.device)

        rates[precision] = {"pose": 1 / seconds_per_call(pose, timing), "full": 1 / seconds_per_call(full, timing)}
    best = max(rates, key=lambda p: rates[p]["pose"])
    # The refined path as infer runs it: batch 1, each frame with the one before, depth of each frame.
    refined = RefinedEngine(InferenceEngine(depth_net, pose_net, camera, plan.device, best))
    generator = torch.Generator().manual_seed(1)
    stream = [torch.rand(1, 3, H, W, generator=generator) for _ in range(plan.bench_frames + 5)]
    previous = None
    for frame in stream[:5]:  # warm-up (allocator, cuDNN autotune)
        infer_frames(refined, frame, previous, camera)
        previous = frame
    _sync(plan.device)
    start = time.perf_counter()
    for frame in stream[5:]:
        relative, _ = infer_frames(refined, frame, previous, camera)
        previous = frame
    _sync(plan.device)
    refined_hz = plan.bench_frames / (time.perf_counter() - start)
    assert np.isfinite(relative).all()
    detail = ", ".join(f"{p} {r['pose']:.0f}" for p, r in rates.items())
    rows = [Row(f"{preset}: pose batch 1 ({detail} Hz)", f"{rates[best]['pose']:.0f} Hz ({best})",
                f">= {TARGETS['pose_hz']:g} Hz" if preset == "paper" else "",
                _verdict(plan, rates[best]["pose"] >= TARGETS["pose_hz"]) if preset == "paper" else "n/a",
                rates[best]["pose"]),
            Row(f"{preset}: pose + depth batch 1", f"{rates[best]['full']:.0f} Hz ({best})", status="n/a",
                value=rates[best]["full"]),
            Row(f"{preset}: refined path batch 1 ({W}x{H}, streaming)", f"{refined_hz:.0f} Hz ({best})",
                f">= {TARGETS['refined_hz']:g} Hz" if preset == "paper" else "",
                _verdict(plan, refined_hz >= TARGETS["refined_hz"]) if preset == "paper" else "n/a", refined_hz)]
    return rows


# -- 4. export parity -----------------------------------------------------------------------------


def export_parity(plan: Plan, work: Path) -> list[Row]:
    """ONNX (ONNX Runtime: CUDA provider where installed, else CPU) and TorchScript (loaded onto
    the device) against the PyTorch networks on the device, fp32, on random images."""
    import numpy as np
    import torch

    from undeepvo.config import resolve_config
    from undeepvo.export import export_onnx, export_torchscript
    from undeepvo.models.factory import build_models

    torch.manual_seed(0)
    W, H = plan.size
    config = resolve_config("cpu", overrides=[f"data.size=[{W}, {H}]"])
    depth_net, pose_net = (m.eval() for m in build_models(config))
    generator = torch.Generator().manual_seed(2)
    k, k1 = torch.rand(2, 3, H, W, generator=generator), torch.rand(2, 3, H, W, generator=generator)
    device = torch.device(plan.device)
    with torch.inference_mode():
        pose_ref = pose_net.to(device)(k.to(device), k1.to(device)).cpu()
        depth_ref = depth_net.to(device)(k.to(device))[0].cpu()
    depth_net, pose_net = depth_net.cpu(), pose_net.cpu()
    rows = []
    ts = export_torchscript(depth_net, pose_net, work / "torchscript")
    with torch.inference_mode():
        pose_ts = torch.jit.load(str(ts["pose"]), map_location=device)(k.to(device), k1.to(device)).cpu()
        depth_ts = torch.jit.load(str(ts["depth"]), map_location=device)(k.to(device)).cpu()
    rows.append(_parity_row(f"export parity: TorchScript on {plan.device}", pose_ts, pose_ref, depth_ts, depth_ref))
    onnx_paths = export_onnx(depth_net, pose_net, work / "onnx")
    import onnxruntime as ort

    providers = [p for p in ("CUDAExecutionProvider", "CPUExecutionProvider") if p in ort.get_available_providers()]
    pose_sess = ort.InferenceSession(str(onnx_paths["pose"]), providers=providers)
    depth_sess = ort.InferenceSession(str(onnx_paths["depth"]), providers=providers)
    names = [i.name for i in pose_sess.get_inputs()]
    pose_onnx = torch.from_numpy(pose_sess.run(None, dict(zip(names, (k.numpy(), k1.numpy()))))[0])
    depth_onnx = torch.from_numpy(depth_sess.run(None, {depth_sess.get_inputs()[0].name: k.numpy()})[0])
    where = pose_sess.get_providers()[0].replace("ExecutionProvider", "")
    rows.append(_parity_row(f"export parity: ONNX ({where}) vs PyTorch on {plan.device}", pose_onnx, pose_ref,
                            depth_onnx, depth_ref))
    assert np.isfinite(pose_onnx.numpy()).all()
    return rows


def _parity_row(check: str, pose, pose_ref, depth, depth_ref) -> Row:
    pose_diff = float((pose - pose_ref).abs().max())
    depth_rel = float(((depth - depth_ref).abs() / depth_ref.abs().clamp_min(1e-6)).max())
    # TF32 / cuDNN algorithm choices differ from the CPU's in the last bits; these bounds are far above that.
    ok = pose_diff < 1e-3 and depth_rel < 1e-3
    return Row(check, f"pose max |diff| {pose_diff:.1e}, depth max rel {depth_rel:.1e}", "< 1e-3",
               "ok" if ok else "FAIL", max(pose_diff, depth_rel))


# -- the run --------------------------------------------------------------------------------------


def _verdict(plan: Plan, met: bool) -> str:
    return "n/a" if plan.dry_run else ("met" if met else "missed")


def format_table(rows: list[Row], header: str) -> str:
    widths = [max(len(r.check) for r in rows), max(len(r.result) for r in rows), max(len(r.target) for r in rows)]
    widths = [max(w, len(h)) for w, h in zip(widths, ("check", "result", "target"))]
    lines = [header, f"{'check':<{widths[0]}}  {'result':<{widths[1]}}  {'target':<{widths[2]}}  status"]
    lines.append("-" * (sum(widths) + 14))
    lines += [f"{r.check:<{widths[0]}}  {r.result:<{widths[1]}}  {r.target:<{widths[2]}}  {r.status}" for r in rows]
    return "\n".join(lines)


def run_plan(plan: Plan, work: Path) -> list[Row]:
    """Every step of ``plan``; a step that raises becomes a FAIL row and the others still run."""
    deadline = time.perf_counter() + BUDGET_S
    steps = [("CUDA tests", lambda: run_cuda_tests(plan, timeout_s=150)),
             ("AMP training", lambda: run_training(plan, work / "train")),
             *[(f"bench {p}", lambda p=p: bench_preset(plan, p)) for p in plan.presets],
             ("export parity", lambda: export_parity(plan, work / "export"))]
    rows: list[Row] = []
    for name, step in steps:
        if time.perf_counter() > deadline:
            rows.append(Row(name, "skipped: the 8-minute budget is spent", status="FAIL"))
            continue
        start = time.perf_counter()
        print(f"gpu-check: {name} ...", file=sys.stderr, flush=True)
        try:
            rows += step()
        except Exception as exc:  # noqa: BLE001 - one failing step must not hide the others
            traceback.print_exc()
            rows.append(Row(name, f"error: {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"[:120],
                            status="FAIL"))
        print(f"gpu-check: {name} done in {time.perf_counter() - start:.0f} s", file=sys.stderr, flush=True)
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dry-run", action="store_true", help="the same plan on the CPU with tiny sizes")
    parser.add_argument("--json", type=Path, help="also write the rows as JSON")
    parser.add_argument("--work", type=Path, help="scratch folder (default: a temporary one, removed after)")
    args = parser.parse_args(argv)
    import torch

    if not args.dry_run and not torch.cuda.is_available():
        print("gpu-check: no CUDA device on this machine; run with --dry-run to check the script on the CPU",
              file=sys.stderr)
        return 2
    plan = dry_plan() if args.dry_run else cuda_plan()
    start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="gpu_check_") as tmp:
        work = args.work or Path(tmp)
        rows = run_plan(plan, work)
    device = torch.cuda.get_device_name(0) if plan.device == "cuda" else f"CPU ({os.cpu_count()} cores)"
    header = (f"gpu-check{' --dry-run (tiny sizes on the CPU: numbers mean nothing)' if plan.dry_run else ''}: "
              f"{device}, torch {torch.__version__}, {time.perf_counter() - start:.0f} s")
    print(format_table(rows, header))
    if args.json:
        args.json.write_text(json.dumps([r.__dict__ for r in rows], indent=2) + "\n")
    return 1 if any(r.status == "FAIL" for r in rows) else 0


if __name__ == "__main__":
    raise SystemExit(main())
