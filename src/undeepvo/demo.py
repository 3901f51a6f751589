"""The main job end to end: synthesize -> train -> infer -> evaluate -> report.

Every stage calls the same library function as its CLI command, and the report lists those
commands, so each number in it can be reproduced stage by stage. Training runs a fixed number of
steps (not a wall-clock budget) so that a second run with the same seed, on the same machine and
thread count, gives the same numbers.
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from undeepvo.errors import UndeepvoError


@dataclass
class DemoOptions:
    """What the demo builds. Defaults fit in about 15 minutes on 2 CPU cores."""

    out: str = "demo_out"
    seed: int = 0
    size: tuple = (416, 128)  # synthetic image size (KITTI's aspect ratio); the cpu preset trains at 256x80
    train_sequences: tuple = ("00", "01", "02", "03")
    test_sequences: tuple = ("09",)
    train_frames: int = 300
    test_frames: int = 600
    steps: int = 1000  # cpu-preset steps (~1.6 step/s on 2 idle cores at batch 4: ~10 min)
    preset: str = "cpu"
    overrides: list = field(default_factory=list)
    progress: bool = True

    def commands(self, out: Path) -> list[str]:
        """The CLI commands equivalent to each stage (shell-quoted)."""
        import shlex

        data, run = out / "data", out / "run"
        size = f"{self.size[0]}x{self.size[1]}"
        sets = "".join(f" --set {shlex.quote(o)}" for o in self.overrides)
        cmds = [
            f"undeepvo synth --out {data} --sequences {' '.join(self.train_sequences)} --frames {self.train_frames} --size {size} --seed {self.seed}",
            f"undeepvo synth --out {data} --sequences {' '.join(self.test_sequences)} --frames {self.test_frames} --size {size} --seed {self.seed}",
            f"undeepvo train --data {data} --preset {self.preset} --out {run} --steps {self.steps}"
            f" --set train.seed={self.seed}{sets}",
        ]
        for s in self.test_sequences:
            cmds += [
                f"undeepvo infer {data}/sequences/{s} --checkpoint {run}/checkpoints/last.pt --out {out}/infer/{s}",
                f"undeepvo eval odom --gt {data}/poses/{s}.txt --est {out}/infer/{s}/poses.txt --json {out}/eval/odom_{s}.json --plots {out}/eval",
                f"undeepvo eval depth --gt {data}/sequences/{s}/depth_2 --pred {out}/infer/{s}/depth --json {out}/eval/depth_{s}.json",
            ]
        return cmds


def _stage(name: str, index: int, total: int) -> None:
    print(f"\n== [{index}/{total}] {name}", flush=True)


def run_demo(opts: DemoOptions) -> dict:
    """Run every stage; returns the summary dict that is also written to ``OUT/summary.json``."""
    from undeepvo.config import resolve_config
    from undeepvo.data.kitti import read_poses
    from undeepvo.evaluation.depth import evaluate_depth_files
    from undeepvo.evaluation.odometry import evaluate_odometry
    from undeepvo.evaluation.plots import save_odometry_plots
    from undeepvo.evaluation.report import format_depth_table, format_odometry_table, write_json
    from undeepvo.inference.odometry import run_sequence
    from undeepvo.synth import synthesize
    from undeepvo.training.trainer import train

    out = Path(opts.out)
    out.mkdir(parents=True, exist_ok=True)
    data, run = out / "data", out / "run"
    timings = {}
    stages = 5

    _stage("synthesize the stereo world (KITTI layout, exact GT)", 1, stages)
    t = time.perf_counter()
    synth_info = _synthesize_cached(synthesize, data, opts)
    timings["synth_s"] = time.perf_counter() - t

    _stage(f"train the {opts.preset} preset for {opts.steps} steps", 2, stages)
    t = time.perf_counter()
    if run.exists():
        shutil.rmtree(run)  # a fresh run every time: the demo proves reproducibility
    overrides = [f'data.root="{data}"', f"train.seed={opts.seed}",
                 f"data.train_sequences={json.dumps(list(opts.train_sequences))}",
                 f"data.val_sequences={json.dumps(list(opts.test_sequences))}", *opts.overrides]
    config = resolve_config(opts.preset, overrides=overrides)
    train_summary = train(config, run, steps=opts.steps, progress=opts.progress)
    timings["train_s"] = time.perf_counter() - t
    checkpoint = run / "checkpoints" / "last.pt"

    _stage("monocular inference on the held-out sequence(s)", 3, stages)
    t = time.perf_counter()
    infer_info = {}
    for s in opts.test_sequences:
        infer_info[s] = run_sequence(data / "sequences" / s, checkpoint, out / "infer" / s, progress=opts.progress)
    timings["infer_s"] = time.perf_counter() - t

    _stage("evaluate (KITTI devkit relative error, ATE; depth metrics without scaling)", 4, stages)
    t = time.perf_counter()
    gt = {s: read_poses(data / "poses" / f"{s}.txt") for s in opts.test_sequences}
    est = {s: read_poses(out / "infer" / s / "poses.txt") for s in opts.test_sequences}
    odom = evaluate_odometry(gt, est)
    write_json(out / "eval" / "odom.json", odom)
    plots = save_odometry_plots(gt, est, odom, out / "eval", align="se3")
    depth = {}
    for s in opts.test_sequences:
        depth[s] = evaluate_depth_files(data / "sequences" / s / "depth_2", out / "infer" / s / "depth")
        write_json(out / "eval" / f"depth_{s}.json", depth[s])
    timings["eval_s"] = time.perf_counter() - t

    _stage("write the report", 5, stages)
    samples = _depth_samples(data, out, opts.test_sequences[0])
    odom_table = format_odometry_table(odom, align="se3")
    depth_tables = {s: format_depth_table(r) for s, r in depth.items()}
    summary = {
        "options": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(opts).items()},
        "synth": synth_info,
        "train": train_summary,
        "odometry": {s: {k: odom["sequences"][s][k] for k in ("t_rel", "r_rel", "segments", "path_length_m")}
                     | {"ate_se3": odom["sequences"][s]["ate"]["se3"]["rmse"],
                        "ate_sim3": odom["sequences"][s]["ate"]["sim3"]["rmse"],
                        "sim3_scale": odom["sequences"][s]["ate"]["sim3"]["scale"]}
                     for s in opts.test_sequences},
        "depth": {s: r["metrics"] for s, r in depth.items()},
        "timings_s": timings,
        "commands": opts.commands(out),
    }
    write_json(out / "summary.json", summary)
    report = _write_report(out, opts, summary, odom_table, depth_tables, plots, samples, infer_info)
    print("\n" + summary_table(summary))
    print(f"\nreport: {report}")
    return summary


def _synthesize_cached(synthesize, data: Path, opts: DemoOptions) -> dict:
    """Synthesize train and test sequences, reusing an identical earlier world (same manifest)."""
    wanted = {"seed": opts.seed, "size": list(opts.size), "train": list(opts.train_sequences),
              "test": list(opts.test_sequences), "train_frames": opts.train_frames, "test_frames": opts.test_frames}
    stamp = data / "demo_world.json"
    if stamp.is_file() and json.loads(stamp.read_text()) == wanted:
        print(f"reusing the identical synthetic world in {data}")
        return {**wanted, "reused": True}
    if data.exists():
        shutil.rmtree(data)
    synthesize(data, sequences=list(opts.train_sequences), frames=opts.train_frames, size=tuple(opts.size),
               seed=opts.seed, progress=opts.progress, test_sequences=list(opts.test_sequences))
    synthesize(data, sequences=list(opts.test_sequences), frames=opts.test_frames, size=tuple(opts.size),
               seed=opts.seed, progress=opts.progress, test_sequences=list(opts.test_sequences))
    stamp.write_text(json.dumps(wanted, indent=2) + "\n")
    return {**wanted, "reused": False}


def _depth_samples(data: Path, out: Path, seq: str, count: int = 3) -> list[Path]:
    """Image | predicted depth | GT depth strips for a few frames of the test sequence."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from undeepvo.data.kitti import read_depth_png, read_image
    from undeepvo.utils.visualize import depth_to_png_array

    images = sorted((data / "sequences" / seq / "image_2").glob("*.png"))
    picks = [images[i] for i in np.linspace(0, len(images) - 1, count).astype(int)]
    written = []
    for path in picks:
        gt = read_depth_png(data / "sequences" / seq / "depth_2" / path.name)
        pred = np.load(out / "infer" / seq / "depth" / f"{path.stem}.npy")
        vmax = 80.0
        fig, axes = plt.subplots(3, 1, figsize=(8, 7.5))
        for ax, img, title in zip(
            axes,
            [read_image(path), depth_to_png_array(pred, vmax), depth_to_png_array(gt, vmax)],
            [f"sequence {seq}, frame {path.stem}", "predicted depth (metric, no scaling)", "ground-truth depth"],
        ):
            ax.imshow(img)
            ax.set_title(title, fontsize=9)
            ax.axis("off")
        fig.tight_layout()
        target = out / "eval" / f"depth_sample_{seq}_{path.stem}.png"
        fig.savefig(target, dpi=90)
        plt.close(fig)
        written.append(target)
    return written


def summary_table(summary: dict) -> str:
    """The printed summary: UnDeepVO Table I layout plus depth metrics."""
    lines = [
        f"{'seq':<6}{'t_rel (%)':>10}{'r_rel (deg/100m)':>18}{'ATE se3 (m)':>13}{'sim3 scale':>12}"
        f"{'AbsRel':>9}{'SqRel':>8}{'RMSE':>8}{'d<1.25':>8}",
    ]
    for s, o in summary["odometry"].items():
        d = summary["depth"][s]
        lines.append(
            f"{s:<6}{o['t_rel']:>10.3f}{o['r_rel']:>18.3f}{o['ate_se3']:>13.3f}{o['sim3_scale']:>12.4f}"
            f"{d['abs_rel']:>9.4f}{d['sq_rel']:>8.4f}{d['rmse']:>8.3f}{d['a1']:>8.4f}"
        )
    lines.append("(depth: no scale alignment; t_rel/r_rel: KITTI devkit; sim3 scale = 1 means correct absolute scale)")
    return "\n".join(lines)


def _write_report(out: Path, opts, summary, odom_table, depth_tables, plots, samples, infer_info) -> Path:
    rel = lambda p: Path(p).relative_to(out).as_posix()  # noqa: E731
    t = summary["train"]
    md = [
        "# undeepvo demo report",
        "",
        "UnDeepVO trained without labels on stereo pairs of a synthetic KITTI-layout world, then run "
        "monocularly on held-out sequences. Ground truth is used only for this evaluation.",
        "",
        "## Summary",
        "",
        "```",
        summary_table(summary),
        "```",
        "",
        f"Training: preset `{opts.preset}`, {t['step']} steps in {t['seconds'] / 60:.1f} min "
        f"({t['samples_per_s']:.2f} samples/s), seed {opts.seed}.",
        "",
        "## Odometry (KITTI devkit relative error; ATE after SE(3) alignment, i.e. no scale correction)",
        "",
        "```",
        odom_table,
        "```",
        "",
    ]
    for p in plots:
        md += [f"![{Path(p).stem}]({rel(p)})", ""]
    md += ["## Depth (no median scaling: metric depth as predicted)", ""]
    for s, table in depth_tables.items():
        md += [f"Sequence {s}:", "", "```", table, "```", ""]
    for p in samples:
        md += [f"![{Path(p).stem}]({rel(p)})", ""]
    md += ["## Reproduce", "", "Each stage as a CLI command (what `undeepvo demo` ran):", "", "```"]
    md += summary["commands"]
    md += ["```", "", "Timings (s): " + ", ".join(f"{k} {v:.0f}" for k, v in summary["timings_s"].items()), ""]
    path = out / "report.md"
    path.write_text("\n".join(md))
    return path
