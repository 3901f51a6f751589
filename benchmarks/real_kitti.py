"""Real KITTI, end to end: train on the synthetic world and on a real raw drive, score on real lidar.

    python benchmarks/real_kitti.py --shared ../shared --out RK

Every stage is the project's own command line, as a user would run it (the commands are written
into ``RK/real_kitti.md``):

1. ``undeepvo synth`` a small synthetic world (unless ``--synthetic-checkpoint`` is given);
2. three trainings, each for a wall-clock budget:
   (a) the cpu preset on the synthetic world alone;
   (b) (a) fine-tuned, self-supervised, on the stereo of raw drive 2011_09_26_drive_0001
       (``undeepvo train --finetune``): test-time training, since (b) is then scored on that drive;
   (c) the cpu preset on drive 0001's stereo alone, from scratch;
3. for each row, with no scaling and no alignment:
   - depth on the 6 velodyne frames of another 2011_09_26 drive (monodepth2's convention: the scans
     projected through the calibration, Garg crop, GT capped at 80 m): ``undeepvo eval depth --split``;
   - depth on the 3 annotated frames (the KITTI depth benchmark's GT): ``undeepvo eval depth --gt``.
     Their images are byte-identical to drive 0001's frames 5, 50 and 100 (checked here by SHA-256),
     so they are held out for row (a) only, and their camera is drive 0001's (2011_09_26 calibration);
   - drive 0001's trajectory (``undeepvo infer``, refined and ``--no-refine``) against its oxts
     (``undeepvo eval export-poses``): end-point error as % of the path, heading error at the end,
     and the Sim(3) scale (:func:`undeepvo.evaluation.odometry.end_point_errors`);
4. ``RK/real_kitti.json`` and ``RK/real_kitti.md`` (the table, the targets, the commands and timings).

Budget: 35 minutes on 2 CPU cores with the default minutes (synthetic 13, fine-tune 10, scratch 10),
compiled (2026-12-25, Zen 5: see docs/kitti.md).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shlex
import subprocess
import sys
import time
from datetime import date
from pathlib import Path

from undeepvo.cli import main as cli
from undeepvo.data.kitti import read_poses
from undeepvo.evaluation.odometry import end_point_errors

DATE = "2011_09_26"
DRIVE = f"{DATE}_drive_0001_sync"
VELODYNE_DRIVE = f"{DATE}_drive_unknown_sync"
VELODYNE_FRAMES = (0, 15, 30, 45, 60, 75)
ANNOTATED_FRAMES = ("0000000005", "0000000050", "0000000100")
ROWS = {
    "a": "(a) synthetic only",
    "b": "(b) (a) + drive 0001 stereo (test-time training)",
    "c": "(c) drive 0001 stereo only, from scratch",
}
TARGETS = {  # row (b)
    "depth_velodyne.abs_rel": ("<=", 0.20),
    "depth_annotated.abs_rel": ("<=", 0.20),
    "drive_0001.refined.endpoint_pct": ("<=", 3.0),
    "drive_0001.refined.yaw_error_deg": ("abs<=", 1.0),
    "drive_0001.refined.sim3_scale": ("in", (0.95, 1.05)),
}


class Paths:
    """Where the shared real data is, and where this run writes."""

    def __init__(self, shared: Path, out: Path):
        real = shared / "data" / "real"
        self.raw = real / "kitti_raw_2011_09_26_drive_0001_sync"
        self.drive = self.raw / DATE / DRIVE
        self.velodyne = real / "kitti_raw_2011_09_26_velodyne_6_frames_SFND"
        self.annotated = real / "kitti_depth_gt_3_frames_Metric3D"
        for path in (self.drive, self.velodyne, self.annotated):
            if not path.is_dir():
                raise SystemExit(f"{path}: not found (--shared must hold data/real/, see its PROVENANCE.md)")
        self.out = out
        self.synth = out / "synth"
        self.gt = out / "gt" / f"{DRIVE}_cam2.txt"
        self.velodyne_split = out / "splits" / "velodyne_6.txt"

    def run(self, row: str) -> Path:
        return self.out / "runs" / row

    def checkpoint(self, row: str) -> Path:
        return self.run(row) / "checkpoints" / "last.pt"


def cli_step(argv: list[str], log: list[dict]) -> float:
    """Run one ``undeepvo`` command, record it and its duration."""
    line = "undeepvo " + " ".join(shlex.quote(str(a)) for a in argv)
    print(f"\n$ {line}", flush=True)
    start = time.perf_counter()
    code = cli([str(a) for a in argv])
    seconds = time.perf_counter() - start
    log.append({"command": line, "seconds": round(seconds, 1)})
    if code:
        raise SystemExit(f"{line}: exit {code}")
    return seconds


def annotated_images_are_drive_0001(paths: Paths) -> bool:
    """Whether the annotated frames' images are drive 0001's own frames (byte for byte)."""
    def digest(path: Path) -> str:
        return hashlib.sha256(path.read_bytes()).hexdigest()

    return all(digest(paths.annotated / "rgb" / f"{name}.png") == digest(paths.drive / "image_02" / "data" / f"{name}.png")
               for name in ANNOTATED_FRAMES)


def train_rows(paths: Paths, args, log: list[dict]) -> dict:
    """Train rows (a), (b) and (c); returns ``{row: checkpoint}``."""
    # Compiled: after the first row's cold compile (about 6 minutes here), the others take ~3 minutes
    # from inductor's cache, and a compiled step is 0.29 s against 0.52 s eager (cpu preset, bf16, Zen 5).
    seed = ["--set", f"train.seed={args.seed}", "--set", "train.compile=true"]
    checkpoints = {}
    if args.synthetic_checkpoint:
        checkpoints["a"] = Path(args.synthetic_checkpoint).resolve()
    else:
        if not (paths.synth / "synth.json").is_file():
            cli_step(["synth", "--out", paths.synth, "--sequences", "00", "01", "02", "03", "--frames", "300",
                      "--seed", args.world_seed], log)
        cli_step(["train", "--data", paths.synth, "--preset", "cpu", "--out", paths.run("a"), "--overwrite",
                  "--minutes", args.minutes_synthetic, "--no-progress", *seed], log)
        checkpoints["a"] = paths.checkpoint("a")
    # On the raw root, the synthetic run's sequence names are dropped and the drives are found there.
    cli_step(["train", "--finetune", checkpoints["a"], "--data", paths.raw, "--out", paths.run("b"), "--overwrite",
              "--minutes", args.minutes_finetune, "--no-progress", *seed], log)
    cli_step(["train", "--data", paths.raw, "--preset", "cpu", "--out", paths.run("c"), "--overwrite",
              "--minutes", args.minutes_scratch, "--no-progress", *seed], log)
    checkpoints["b"], checkpoints["c"] = paths.checkpoint("b"), paths.checkpoint("c")
    return checkpoints


def score_row(row: str, checkpoint: Path, paths: Paths, log: list[dict]) -> dict:
    """Depth on both real sets and drive 0001's trajectory, for one checkpoint."""
    scores = paths.out / "scores" / row
    scores.mkdir(parents=True, exist_ok=True)
    velodyne_json, annotated_json = scores / "depth_velodyne.json", scores / "depth_annotated.json"
    cli_step(["eval", "depth", "--split", paths.velodyne_split, "--data", paths.velodyne, "--checkpoint", checkpoint,
              "--crop", "garg", "--json", velodyne_json], log)
    cli_step(["eval", "depth", "--gt", paths.annotated / "depth", "--images", paths.annotated / "rgb",
              "--calib", paths.raw / DATE / "calib_cam_to_cam.txt", "--checkpoint", checkpoint, "--crop", "garg",
              "--json", annotated_json], log)
    result = {"checkpoint": str(checkpoint)}
    for name, path in (("depth_velodyne", velodyne_json), ("depth_annotated", annotated_json)):
        scored = json.loads(path.read_text())
        result[name] = {**scored["metrics"], "bands": scored["bands"]}
    gt = read_poses(paths.gt)
    for mode, flags in (("refined", []), ("network", ["--no-refine"])):
        out = paths.out / "infer" / f"{row}_{mode}"
        cli_step(["infer", paths.drive, "--checkpoint", checkpoint, "--out", out, "--no-depth", "--no-progress", *flags],
                 log)
        result.setdefault("drive_0001", {})[mode] = end_point_errors(gt, read_poses(out / "poses.txt"))
    return result


def value(result: dict, key: str):
    for part in key.split("."):
        result = result[part]
    return result


def verdict(key: str, got) -> str:
    op, target = TARGETS[key]
    ok = {"<=": lambda: got <= target, "abs<=": lambda: abs(got) <= target,
          "in": lambda: target[0] <= got <= target[1]}[op]()
    return "met" if ok else "NOT met"


def markdown(result: dict) -> str:
    """The results table, the targets of row (b), and how the run went."""
    head = ("| row | velodyne Abs Rel | Sq Rel | RMSE | δ<1.25 | annotated Abs Rel | Sq Rel | RMSE | δ<1.25 "
            "| refined end point (% of path) | heading (°) | Sim(3) scale | network end point (%) | heading (°) | Sim(3) scale |")
    lines = [head, "|" + "---|" * 15]
    for row in result["rows"]:
        cells = [ROWS[row["row"]]]
        for depth in ("depth_velodyne", "depth_annotated"):
            m = row[depth]
            cells += [f"{m['abs_rel']:.3f}", f"{m['sq_rel']:.3f}", f"{m['rmse']:.2f}", f"{m['a1']:.3f}"]
        for mode in ("refined", "network"):
            t = row["drive_0001"][mode]
            cells += [f"{t['endpoint_pct']:.1f}", f"{t['yaw_error_deg']:+.2f}", f"{t['sim3_scale']:.3f}"]
        lines.append("| " + " | ".join(cells) + " |")
    b = next(r for r in result["rows"] if r["row"] == "b")
    lines += ["", "Targets of row (b):", "", "| target | value | verdict |", "|---|---|---|"]
    for key, (op, target) in TARGETS.items():
        got = value(b, key)
        lines.append(f"| {key} {op} {target} | {got:.3f} | {verdict(key, got)} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shared", required=True, type=Path, help="the shared folder (holds data/real/)")
    parser.add_argument("--out", required=True, type=Path, help="output folder (runs, scores, real_kitti.json, .md)")
    parser.add_argument("--synthetic-checkpoint", help="row (a): this checkpoint instead of training one")
    parser.add_argument("--minutes-synthetic", type=float, default=13.0)
    parser.add_argument("--minutes-finetune", type=float, default=10.0)
    parser.add_argument("--minutes-scratch", type=float, default=10.0)
    parser.add_argument("--world-seed", type=int, default=0)
    parser.add_argument("--seed", type=int, default=0, help="training seed of every row")
    args = parser.parse_args(argv)
    start = time.perf_counter()
    paths = Paths(args.shared.resolve(), args.out.resolve())
    paths.velodyne_split.parent.mkdir(parents=True, exist_ok=True)
    paths.velodyne_split.write_text("".join(f"{DATE}/{VELODYNE_DRIVE} {k:010d} l\n" for k in VELODYNE_FRAMES))
    log: list[dict] = []
    if not paths.gt.is_file():
        cli_step(["eval", "export-poses", "--data", paths.raw, "--drive", DRIVE, "--out", paths.gt], log)
    checkpoints = train_rows(paths, args, log)
    rows = [{"row": row, **score_row(row, checkpoints[row], paths, log)} for row in ("a", "b", "c")]
    b = next(r for r in rows if r["row"] == "b")
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                            cwd=Path(__file__).resolve().parent).stdout.strip() or None
    result = {
        "date": date.today().isoformat(),
        "commit": commit,
        "checkpoint": b["checkpoint"],
        "depth_velodyne": {"abs_rel": b["depth_velodyne"]["abs_rel"]},
        "depth_annotated": {"abs_rel": b["depth_annotated"]["abs_rel"]},
        "drive_0001": {mode: {k: b["drive_0001"][mode][k] for k in ("endpoint_pct", "yaw_error_deg", "sim3_scale")}
                       for mode in ("refined", "network")},
        "rows": rows,
        "annotated_images_are_drive_0001": annotated_images_are_drive_0001(paths),
        "minutes": {"synthetic": None if args.synthetic_checkpoint else args.minutes_synthetic,
                    "finetune": args.minutes_finetune, "scratch": args.minutes_scratch},
        "commands": log,
        "seconds": round(time.perf_counter() - start, 1),
    }
    (paths.out / "real_kitti.json").write_text(json.dumps(result, indent=2) + "\n")
    table = markdown(result)
    commands = "\n".join(f"    {c['command']}   # {c['seconds']:.0f} s" for c in log)
    (paths.out / "real_kitti.md").write_text(
        f"# Real KITTI ({result['date']}, commit {commit})\n\n{table}\nCommands ({result['seconds'] / 60:.1f} min in all):\n\n"
        f"{commands}\n")
    print("\n" + table)
    print(f"wrote {paths.out / 'real_kitti.json'} and {paths.out / 'real_kitti.md'} ({result['seconds'] / 60:.1f} min)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
