"""The main job end to end: synthesize -> train -> infer -> evaluate -> report.

Every stage is a list of ``undeepvo`` command-line arguments (:meth:`DemoOptions.stages`), and
the demo runs exactly those lists through the CLI. The report's reproduce section prints the
same lists, so a copied command writes the same files as the demo did (a test runs them).
Paths in the commands are the ``--out`` folder as given: a relative ``--out`` gives commands
that reproduce the run from any folder. Training runs a fixed number of steps (not a
wall-clock budget), so a second run with the same seed, on the same machine and thread count,
gives the same numbers.

The report is written twice from the same files: ``report.md`` (readable on a code host) and
``report.html`` (one self-contained file: tables, turns, interactive top view, depth strips and
the video of the held-out sequence, opened with a double click and no network).
"""

from __future__ import annotations

import json
import shlex
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from undeepvo.config import DEFAULT_SIZE
from undeepvo.errors import UndeepvoError
from undeepvo.inference.backends import DEFAULT_BACKEND


@dataclass(frozen=True)
class Stage:
    """One CLI command of the demo: ``undeepvo *argv``; ``kind`` groups stages for timings."""

    kind: str
    argv: tuple[str, ...]

    def command(self) -> str:
        """The shell command, quoted so that it can be pasted as it is."""
        return shlex.join(("undeepvo", *self.argv))


@dataclass
class DemoOptions:
    """What the demo builds. Defaults fit in about 15 minutes on 2 CPU cores."""

    out: str = "demo_out"
    seed: int = 0
    size: tuple = DEFAULT_SIZE  # synthetic image size (KITTI's aspect ratio); the cpu preset trains at 256x80
    train_sequences: tuple = ("00", "01", "02", "03")
    test_sequences: tuple = ("09",)
    train_frames: int = 300
    test_frames: int = 600
    steps: int = 1000  # cpu-preset steps (~1.6 step/s on 2 idle cores at batch 4: ~10 min)
    preset: str = "cpu"
    overrides: list = field(default_factory=list)
    progress: bool = True
    video: bool = True  # the held-out sequence as image | depth | top view (needs the [video] extra)
    # The pose back end of infer (docs/backends.md). With one other than "none", the pose
    # network's own trajectory is scored too (infer/NN_network, eval/odom_NN_network.json).
    backend: str = DEFAULT_BACKEND

    def paths(self) -> dict[str, Path]:
        out = Path(self.out)
        return {"out": out, "data": out / "data", "run": out / "run", "infer": out / "infer", "eval": out / "eval"}

    def stages(self) -> list[Stage]:
        """Every stage as the ``undeepvo`` arguments the demo runs, in order."""
        p = self.paths()
        data, run, infer, evaluation = (str(p[k]) for k in ("data", "run", "infer", "eval"))
        size = f"{self.size[0]}x{self.size[1]}"
        quiet = () if self.progress else ("--no-progress",)
        stages = [
            Stage("synth", ("synth", "--out", data, "--sequences", *self.train_sequences, "--frames",
                            str(self.train_frames), "--size", size, "--seed", str(self.seed))),
            Stage("synth", ("synth", "--out", data, "--sequences", *self.test_sequences, "--frames",
                            str(self.test_frames), "--size", size, "--seed", str(self.seed))),
        ]
        sets = [f"train.seed={self.seed}", f"data.train_sequences={json.dumps(list(self.train_sequences))}",
                f"data.val_sequences={json.dumps(list(self.test_sequences))}", *self.overrides]
        stages.append(Stage("train", ("train", "--data", data, "--preset", self.preset, "--out", run,
                                      "--steps", str(self.steps), *(a for s in sets for a in ("--set", s)), *quiet)))
        checkpoint = f"{run}/checkpoints/last.pt"
        for s in self.test_sequences:
            video = ("--video", f"{infer}/{s}/video.mp4") if self.video else ()
            backend = ("--backend", self.backend)
            if self.backend != "none":
                stages += [
                    Stage("infer", ("infer", f"{data}/sequences/{s}", "--checkpoint", checkpoint, "--out",
                                    f"{infer}/{s}_network", "--no-depth", "--backend", "none", *quiet)),
                    Stage("eval", ("eval", "odom", "--gt", f"{data}/poses/{s}.txt", "--est", f"{infer}/{s}_network/poses.txt",
                                   "--json", f"{evaluation}/odom_{s}_network.json")),
                ]
            stages += [
                Stage("infer", ("infer", f"{data}/sequences/{s}", "--checkpoint", checkpoint, "--out", f"{infer}/{s}",
                                *backend, *video, *quiet)),
                Stage("eval", ("eval", "odom", "--gt", f"{data}/poses/{s}.txt", "--est", f"{infer}/{s}/poses.txt",
                               "--json", f"{evaluation}/odom_{s}.json", "--plots", evaluation)),
                Stage("eval", ("eval", "depth", "--gt", f"{data}/sequences/{s}/depth_2", "--pred", f"{infer}/{s}/depth",
                               "--json", f"{evaluation}/depth_{s}.json")),
            ]
        return stages

    def commands(self) -> list[str]:
        """:meth:`stages` as shell commands (what the report prints)."""
        return [stage.command() for stage in self.stages()]


def _heading(name: str, index: int, total: int) -> None:
    print(f"\n== [{index}/{total}] {name}", flush=True)


def run_stage(stage: Stage) -> None:
    """Run one stage through the CLI, exactly as its printed command would."""
    from undeepvo.cli import main

    print(f"$ {stage.command()}", flush=True)
    code = main(list(stage.argv))
    if code != 0:
        raise UndeepvoError(f"demo stage failed (exit {code}): {stage.command()}")


def run_demo(opts: DemoOptions) -> dict:
    """Run every stage; returns the summary dict that is also written to ``OUT/summary.json``."""
    from undeepvo.data.kitti import read_poses

    p = opts.paths()
    out, data, run = p["out"], p["data"], p["run"]
    out.mkdir(parents=True, exist_ok=True)
    stages = opts.stages()
    timings = {}
    headings = {"synth": "synthesize the stereo world (KITTI layout, exact GT)",
                "train": f"train the {opts.preset} preset for {opts.steps} steps",
                "infer": "monocular inference on the held-out sequence(s)" + (", with video" if opts.video else ""),
                "eval": "evaluate (KITTI devkit relative error, ATE; depth metrics without scaling)"}
    total = len(headings) + 1
    for index, kind in enumerate(headings, 1):
        _heading(headings[kind], index, total)
        started = time.perf_counter()
        chosen = [s for s in stages if s.kind == kind]
        if kind == "synth":
            synth_info = _synthesize_cached(chosen, data)
        else:
            if kind == "train" and run.exists():
                shutil.rmtree(run)  # a fresh run every time: the demo proves reproducibility
            for stage in chosen:
                run_stage(stage)
        timings[f"{kind}_s"] = time.perf_counter() - started

    _heading("write the report", total, total)
    seqs = list(opts.test_sequences)
    odom = {s: _read_json(out / "eval" / f"odom_{s}.json") for s in seqs}
    depth = {s: _read_json(out / "eval" / f"depth_{s}.json") for s in seqs}
    infer = {s: _read_json(out / "infer" / s / "infer.json") for s in seqs}
    gt = {s: read_poses(data / "poses" / f"{s}.txt") for s in seqs}
    est = {s: read_poses(out / "infer" / s / "poses.txt") for s in seqs}
    turns = {s: odom[s]["turns"][s] for s in seqs}  # eval odom's per-turn table
    summary = {
        "options": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(opts).items()},
        "synth": synth_info,
        "train": _read_json(run / "summary.json"),
        "odometry": {s: _odometry_row(odom[s], s) for s in seqs},
        "backend": opts.backend,
        "odometry_network": {s: _odometry_row(_read_json(out / "eval" / f"odom_{s}_network.json"), s) for s in seqs}
        if opts.backend != "none" else None,
        "depth": {s: depth[s]["metrics"] for s in seqs},
        "video": {s: infer[s]["video"] for s in seqs},
        "timings_s": timings,
        "commands": [stage.command() for stage in stages],
    }
    from undeepvo.evaluation.report import write_json

    write_json(out / "summary.json", summary)
    samples = _depth_samples(data, out, seqs[0])
    report = _write_markdown(out, opts, summary, odom, depth, turns, samples)
    html_report = _write_html(out, opts, summary, odom, depth, gt, est, samples)
    print("\n" + summary_table(summary))
    print(f"\nreport: {report}\n        {html_report} (self-contained: open it in a browser)")
    return summary


def _odometry_row(odom: dict, s: str) -> dict:
    """The summary's odometry entry of sequence ``s`` from an ``eval odom --json`` result."""
    from undeepvo.evaluation.turns import turn_summary

    seq = odom["sequences"][s]
    return {k: seq[k] for k in ("t_rel", "r_rel", "segments", "path_length_m")} | {
        "ate_se3": seq["ate"]["se3"]["rmse"], "ate_sim3": seq["ate"]["sim3"]["rmse"],
        "sim3_scale": seq["ate"]["sim3"]["scale"], "turns": turn_summary(odom["turns"][s])}


def _read_json(path: Path) -> dict:
    if not path.is_file():
        raise UndeepvoError(f"{path}: the demo stage that writes it did not")
    return json.loads(path.read_text())


def _synthesize_cached(stages: list[Stage], data: Path) -> dict:
    """Run the synth stages, unless ``data`` holds a world that exactly these commands made."""
    wanted = {"commands": [list(s.argv) for s in stages]}
    stamp = data / "demo_world.json"
    if stamp.is_file() and json.loads(stamp.read_text()) == wanted and (data / "synth.json").is_file():
        print(f"reusing the identical synthetic world in {data} (made by the same commands)")
        return {**wanted, "reused": True}
    if data.exists():
        shutil.rmtree(data)
    for stage in stages:
        run_stage(stage)
    stamp.write_text(json.dumps(wanted, indent=2) + "\n")
    return {**wanted, "reused": False}


def _depth_samples(data: Path, out: Path, seq: str, count: int = 3) -> list[tuple[str, Path]]:
    """Image | predicted depth | GT depth strips of a few frames: ``[(caption, PNG path)]``."""
    from undeepvo.data.kitti import write_image
    from undeepvo.evaluation.html import depth_strips_from_files

    folder = data / "sequences" / seq
    written = []
    strips = depth_strips_from_files(folder / "depth_2", out / "infer" / seq / "depth", image_dir=folder / "image_2",
                                     count=count)
    for caption, strip in strips:
        target = out / "eval" / f"depth_sample_{seq}_{caption.split()[-1]}.png"
        write_image(target, strip)
        written.append((f"sequence {seq}, {caption}: image, predicted depth (metric, no scaling), ground truth",
                        target))
    return written


def summary_table(summary: dict) -> str:
    """The printed summary: UnDeepVO Table I layout plus depth metrics."""
    lines = [
        f"{'seq':<6}{'t_rel (%)':>10}{'r_rel (deg/100m)':>18}{'ATE se3 (m)':>13}{'sim3 scale':>12}"
        f"{'AbsRel':>9}{'SqRel':>8}{'RMSE':>8}{'d<1.25':>8}",
    ]
    for s, o in summary["odometry"].items():
        d = summary["depth"][s]
        t_rel, r_rel = (float("nan") if v is None else v for v in (o["t_rel"], o["r_rel"]))  # NaN is null in JSON
        lines.append(
            f"{s:<6}{t_rel:>10.3f}{r_rel:>18.3f}{o['ate_se3']:>13.3f}{o['sim3_scale']:>12.4f}"
            f"{d['abs_rel']:>9.4f}{d['sq_rel']:>8.4f}{d['rmse']:>8.3f}{d['a1']:>8.4f}"
        )
    for s, o in (summary.get("odometry_network") or {}).items():
        t_rel, r_rel = (float("nan") if v is None else v for v in (o["t_rel"], o["r_rel"]))
        lines.append(f"{s + '*':<6}{t_rel:>10.3f}{r_rel:>18.3f}{o['ate_se3']:>13.3f}{o['sim3_scale']:>12.4f}")
    if summary.get("odometry_network"):
        lines.append(f"(poses of infer --backend {summary.get('backend', DEFAULT_BACKEND)}; *: the pose network alone)")
    lines.append("(depth: no scale alignment; t_rel/r_rel: KITTI devkit; sim3 scale = 1 means correct absolute scale)")
    return "\n".join(lines)


def _training_line(opts: DemoOptions, summary: dict) -> str:
    t = summary["train"]
    return (f"Training: preset `{opts.preset}`, {t['step']} steps in {t['seconds'] / 60:.1f} min "
            f"({t['samples_per_s']:.2f} samples/s), seed {opts.seed}.")


def _timings_line(summary: dict) -> str:
    return "Timings (s): " + ", ".join(f"{k} {v:.0f}" for k, v in summary["timings_s"].items())


def _where_to_run(opts: DemoOptions) -> str:
    if Path(opts.out).is_absolute():
        return ""
    return f" Run them from the folder that holds `{Path(opts.out).parts[0]}` (the paths are relative to it)."


def _video_line(info: dict) -> str:
    return (f"{info['frames']} frames, {info['width']}x{info['height']} at {info['fps']:g} frames/s, "
            f"{info['duration_s']:.1f} s, {info['bytes'] / 1e6:.2f} MB")


def _write_markdown(out: Path, opts, summary, odom, depth, turns, samples) -> Path:
    from undeepvo.evaluation.report import format_depth_table, format_odometry_table
    from undeepvo.evaluation.turns import format_turn_table

    rel = lambda p: Path(p).relative_to(out).as_posix()  # noqa: E731
    md = [
        "# undeepvo demo report",
        "",
        "UnDeepVO trained without labels on stereo pairs of a synthetic KITTI-layout world, then run "
        "monocularly on held-out sequences. Ground truth is used only for this evaluation. "
        "The same report as one self-contained page, with the video and an interactive top view: "
        "[report.html](report.html).",
        "",
        "## Summary",
        "",
        "```",
        summary_table(summary),
        "```",
        "",
        _training_line(opts, summary),
        "",
        "## Odometry (KITTI devkit relative error; ATE after SE(3) alignment, i.e. no scale correction)",
        "",
    ]
    for s in odom:
        md += ["```", format_odometry_table(odom[s], align="se3"), "```", ""]
        md += [f"![trajectory_{s}](eval/trajectory_{s}.png)", "", f"![errors_{s}](eval/errors_{s}.png)", ""]
        md += ["```", format_turn_table(turns[s], f"turns of sequence {s} (heading change, deg; + = right turn)"),
               "```", ""]
        video = summary["video"][s]
        if video:
            md += [f"Video of sequence {s} (image | depth | top view so far): [{rel(video['path'])}]"
                   f"({rel(video['path'])}), {_video_line(video)}.", ""]
    md += ["## Depth (no median scaling: metric depth as predicted)", ""]
    for s, result in depth.items():
        md += [f"Sequence {s}:", "", "```", format_depth_table(result), "```", ""]
    for caption, path in samples:
        md += [f"![{path.stem}]({rel(path)})", "", caption, ""]
    md += ["## Reproduce", "", f"Each stage as a CLI command (exactly what `undeepvo demo` ran).{_where_to_run(opts)}",
           "", "```"]
    md += summary["commands"]
    md += ["```", "", _timings_line(summary), ""]
    path = out / "report.md"
    path.write_text("\n".join(md))
    return path


def _summary_rows(summary: dict) -> list[list]:
    from undeepvo.evaluation.html import Num, esc

    rows = []
    for s, o in summary["odometry"].items():
        d = summary["depth"][s]
        src = "summary.json"
        rows.append([esc(s)] + [Num(o[k], digits, src, f"odometry/{s}/{k}") for k, digits in
                                (("t_rel", 3), ("r_rel", 3), ("ate_se3", 3), ("sim3_scale", 4))]
                    + [Num(o["turns"]["sign_correct"], 0, src, f"odometry/{s}/turns/sign_correct"),
                       Num(o["turns"]["turns"], 0, src, f"odometry/{s}/turns/turns")]
                    + [Num(d[k], digits, src, f"depth/{s}/{k}") for k, digits in
                       (("abs_rel", 4), ("sq_rel", 4), ("rmse", 3), ("a1", 4))])
    return rows


def _write_html(out: Path, opts, summary, odom, depth, gt, est, samples) -> Path:
    from undeepvo.evaluation.html import (
        depth_sections,
        esc,
        metrics_table,
        odometry_sections,
        page,
        video_section,
        write_page,
    )

    header = ["sequence", "t_rel (%)", "r_rel (deg/100m)", "ATE se3 (m)", "sim3 scale", "turns right way", "turns",
              "Abs Rel", "Sq Rel", "RMSE (m)", "d<1.25"]
    caption = ("UnDeepVO's Table I layout: KITTI devkit relative error, ATE after SE(3) alignment (no scale "
               "correction; a sim3 scale of 1 means a correct absolute scale), depth with no scaling")
    parts = ["<h2>Summary</h2>", metrics_table(header, _summary_rows(summary), "summary", caption),
             f"<p>{esc(_training_line(opts, summary).replace('`', ''))}</p>"]
    for s, info in summary["video"].items():
        if info:
            parts += [f"<h2>Sequence {esc(s)}: what the camera saw</h2>",
                      video_section(info["path"], out, sequence=s, fps=info["fps"],
                                    caption=f"sequence {s}: image | predicted depth | top view so far "
                                            f"(blue estimate, red ground truth); {_video_line(info)}")]
    for s in odom:
        plots = {name: (out / "eval" / f"{name}.png").read_bytes() for name in (f"trajectory_{s}", f"errors_{s}")}
        parts += odometry_sections(odom[s], gt, est, f"eval/odom_{s}.json", "se3", plots,
                                   heading=f"Odometry: sequence {s}")
    strips = [(caption, path.read_bytes()) for caption, path in samples]
    parts += depth_sections(depth, {s: f"eval/depth_{s}.json" for s in depth}, strips)
    where = esc(_where_to_run(opts).replace("`", ""))
    parts += ["<h2>Reproduce</h2>", f"<p>Each stage as a CLI command (exactly what undeepvo demo ran).{where}</p>",
              "<pre>" + esc("\n".join(summary["commands"])) + "</pre>",
              f'<p class="sub">{esc(_timings_line(summary))}</p>']
    subtitle = ("UnDeepVO trained without labels on stereo pairs of a synthetic KITTI-layout world, then run "
                "monocularly on the held-out sequence(s); ground truth is used only for this evaluation.")
    return write_page(out / "report.html", page("undeepvo demo report", parts, subtitle))
