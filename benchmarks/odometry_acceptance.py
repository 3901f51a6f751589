"""Train for a wall-clock budget on the default synthetic split, then score held-out odometry and depth.

What issue 9 asks of a run, end to end, with the project's own commands (each stage is the CLI):

    python benchmarks/odometry_acceptance.py --out ACC --world-seed 0 --train-seed 0 --minutes 60

1. ``undeepvo synth`` the default split (00-08 x 400 frames for training, 09 and 10 x 1000 held out)
   unless ``ACC/data`` already holds it;
2. ``undeepvo train --preset cpu --minutes M`` (``--set`` options pass through);
3. ``undeepvo infer`` on 09 and 10, ``undeepvo eval odom`` (no alignment: devkit t_rel / r_rel,
   per-turn table, speed bins, Sim(3) scale) and ``undeepvo eval depth`` (no scaling);
4. ``ACC/acceptance.md``: every table, and each criterion with its verdict.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from pathlib import Path

from undeepvo.cli import main as cli

CRITERIA = {
    "t_rel (%)": ("<=", 8.0),
    "r_rel (deg/100 m)": ("<=", 3.0),
    "turns right (>= half the GT angle)": ("==", 1.0),
    "turn size error (max %)": ("<=", 30.0),
    "Sim(3) scale": ("in", (0.95, 1.05)),
    "depth Abs Rel": ("<=", 0.12),
    "speed-bin ratios": ("in", (0.9, 1.1)),
}


def run(argv: list[str], log: list[str]) -> None:
    line = "undeepvo " + " ".join(shlex.quote(a) for a in argv)
    print(f"\n$ {line}", flush=True)
    log.append(line)
    start = time.perf_counter()
    code = cli(argv)
    if code:
        raise SystemExit(f"{line}: exit {code}")
    log[-1] += f"   # {time.perf_counter() - start:.0f} s"


def verdict(name: str, value) -> str:
    op, target = CRITERIA[name]
    values = value if isinstance(value, (list, tuple)) else [value]
    if op == "<=":
        ok = all(v <= target for v in values)
    elif op == "==":
        ok = all(v == target for v in values)
    else:
        ok = all(target[0] <= v <= target[1] for v in values)
    return "met" if ok else "NOT met"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", required=True)
    parser.add_argument("--world-seed", type=int, default=0)
    parser.add_argument("--train-seed", type=int, default=0)
    parser.add_argument("--minutes", type=float, default=60.0)
    parser.add_argument("--set", dest="overrides", action="append", default=[])
    parser.add_argument("--test", nargs="+", default=["09", "10"])
    parser.add_argument("--train-sequences", nargs="+", default=["00", "01", "02", "03", "04", "05", "06", "07", "08"])
    parser.add_argument("--train-frames", type=int, default=400)
    parser.add_argument("--test-frames", type=int, default=1000)
    parser.add_argument("--data", help="use this dataset instead of synthesising ACC/data")
    parser.add_argument("--run", help="score this existing run instead of training")
    parser.add_argument("--refine", action=argparse.BooleanOptionalAction, default=True,
                        help="also score the poses refined at test time (undeepvo infer --refine); default on")
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    data = Path(args.data) if args.data else out / "data"
    run_dir = Path(args.run) if args.run else out / "run"
    log: list[str] = []
    if not args.data and not (data / "synth.json").is_file():
        run(["synth", "--out", str(data), "--sequences", *args.train_sequences, "--frames", str(args.train_frames),
             "--seed", str(args.world_seed)], log)
        run(["synth", "--out", str(data), "--sequences", *args.test, "--frames", str(args.test_frames),
             "--seed", str(args.world_seed)], log)
    if not args.run:
        sets = [f"train.seed={args.train_seed}", "train.val_frames=100", *args.overrides]
        run(["train", "--data", str(data), "--preset", "cpu", "--out", str(run_dir), "--minutes", str(args.minutes),
             "--no-progress", *[a for s in sets for a in ("--set", s)]], log)
    depth = {}
    odom = score_odometry(out, data, run_dir, args.test, log, depth=depth)
    report = summarise(odom, depth, args, log, run_dir, "pose network alone")
    if args.refine:
        refined = score_odometry(out, data, run_dir, args.test, log, refine=True)
        report += "\n" + summarise(refined, depth, args, log, run_dir, "refined at test time (infer --refine)")
    (out / "acceptance.md").write_text(report)
    print(report)
    return 0


def score_odometry(out: Path, data: Path, run_dir: Path, test: list[str], log: list[str], refine: bool = False,
                   depth: dict | None = None) -> dict:
    """``undeepvo infer`` (``--refine`` with ``refine``) on each held-out sequence, then ``eval odom``
    with no alignment into ``OUT/odom.json`` (``odom_refined.json``), which is returned. With a
    ``depth`` dict, the depth maps are written and scored too (``depth[seq]``: the metrics)."""
    suffix = "_refined" if refine else ""
    est = out / f"est{suffix}"
    est.mkdir(exist_ok=True)
    for seq in test:
        infer_dir = out / f"infer{suffix}" / seq
        run(["infer", str(data / "sequences" / seq), "--checkpoint", str(run_dir / "checkpoints" / "last.pt"),
             "--out", str(infer_dir), "--refine" if refine else "--no-refine", *([] if depth is not None else ["--no-depth"])], log)
        (est / f"{seq}.txt").write_text((infer_dir / "poses.txt").read_text())
        if depth is not None:
            run(["eval", "depth", "--gt", str(data / "sequences" / seq / "depth_2"), "--pred", str(infer_dir / "depth"),
                 "--json", str(out / f"depth_{seq}.json")], log)
            depth[seq] = json.loads((out / f"depth_{seq}.json").read_text())["metrics"]
    run(["eval", "odom", "--gt", str(data / "poses"), "--est", str(est), "--align", "none",
         "--json", str(out / f"odom{suffix}.json"), "--plots", str(out / f"plots{suffix}")], log)
    return json.loads((out / f"odom{suffix}.json").read_text())


def summarise(odom: dict, depth: dict, args, log: list[str], run_dir: Path, poses: str) -> str:
    from undeepvo.evaluation.report import format_speed_bins
    from undeepvo.evaluation.turns import format_turn_table

    pooled = odom["pooled"]
    turns = [t for s in odom["sequences"].values() for t in s["turns"]]
    summary = json.loads((run_dir / "summary.json").read_text()) if (run_dir / "summary.json").is_file() else {}
    ratios = [r["ratio"] for r in pooled["speed_bins"] if r["lo_m"] > 0 and r["pairs"]]
    values = {
        "t_rel (%)": pooled["t_rel"],
        "r_rel (deg/100 m)": pooled["r_rel"],
        "turns right (>= half the GT angle)": sum(t["sign_correct"] for t in turns) / max(1, len(turns)),
        "turn size error (max %)": max((abs(t["size_error_pct"]) for t in turns), default=0.0),
        "Sim(3) scale": [v for v in pooled["ate"]["sim3"]["scales"].values()],
        "depth Abs Rel": [d["abs_rel"] for d in depth.values()],
        "speed-bin ratios": ratios,
    }
    lines = [
        f"# Acceptance: run {args.run}" if args.run else
        f"# Acceptance: world seed {args.world_seed}, training seed {args.train_seed}, {args.minutes:g} min budget",
        "",
        f"Poses: {poses}.",
        "",
        f"Training: {summary.get('step')} steps in {summary.get('seconds', 0) / 60:.1f} min, "
        f"{summary.get('samples_per_s', 0):.2f} samples/s, compiled {summary.get('compiled')} "
        f"(compile {summary.get('compile_seconds')} s).",
        "",
        "| criterion | value | target | verdict |",
        "|---|---|---|---|",
    ]
    for name, value in values.items():
        shown = ", ".join(f"{v:.3f}" for v in value) if isinstance(value, list) else f"{value:.3f}"
        op, target = CRITERIA[name]
        lines.append(f"| {name} | {shown} | {op} {target} | {verdict(name, value)} |")
    lines += ["", "| seq | length (m) | t_rel (%) | r_rel (deg/100 m) | ATE none (m) | Sim(3) scale | Abs Rel |", "|---|---|---|---|---|---|---|"]
    for name, s in odom["sequences"].items():
        lines.append(
            f"| {name} | {s['path_length_m']:.0f} | {s['t_rel']:.2f} | {s['r_rel']:.2f} | {s['ate']['none']['rmse']:.2f} | "
            f"{s['ate']['sim3']['scale']:.3f} | {depth[name]['abs_rel']:.3f} |"
        )
    lines += ["", "```", format_speed_bins(pooled["speed_bins"]), "```"]
    for name, s in odom["sequences"].items():
        lines += ["", "```", format_turn_table(s["turns"], f"turns of {name}:"), "```"]
    lines += ["", "Commands:", "", *[f"    {c}" for c in log], ""]
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
