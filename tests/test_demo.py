"""The main job end to end (`undeepvo demo --quick`): every stage runs, both reports are complete,
report.html passes in a browser, and the commands the report prints reproduce the same files."""

from __future__ import annotations

import json
import os
import shlex
from pathlib import Path

import numpy as np
import pytest
from _chromium import SKIP_REASON, check_cells, check_loaded, find_chromium, inspect_page

from undeepvo.cli import main
from undeepvo.demo import DemoOptions, _synthesize_cached

OUT = "demo"  # relative, as a user types it: the printed commands then work from any folder


def reproduce_commands(report_md: str) -> list[str]:
    """The commands of the report's Reproduce section, as a user would copy them."""
    section = report_md[report_md.index("## Reproduce"):]
    block = section[section.index("```") + 3:]
    return [line for line in block[: block.index("```")].splitlines() if line.strip()]


@pytest.fixture(scope="module")
def quick_demo(tmp_path_factory):
    """``undeepvo demo --quick --out demo`` run in a fresh folder; yields ``(folder, printed output)``."""
    import contextlib
    import io

    import torch

    folder = tmp_path_factory.mktemp("first")
    before, threads = os.getcwd(), torch.get_num_threads()
    printed = io.StringIO()
    os.chdir(folder)
    # The thread count of conftest's per-test fixture (set up after this module's fixture): the
    # reproduce test retrains under it, and float sums depend on the thread count.
    torch.set_num_threads(min(threads, 2))
    try:
        with contextlib.redirect_stdout(printed):
            assert main(["demo", "--quick", "--out", OUT, "--no-progress"]) == 0
    finally:
        os.chdir(before)
        torch.set_num_threads(threads)
    return folder, printed.getvalue()


@pytest.mark.slow
def test_demo_quick_writes_every_stage_and_both_reports(quick_demo):
    folder, printed = quick_demo
    out = folder / OUT
    report = (out / "report.md").read_text()
    for needle in ("t_rel (%)", "abs_rel", "undeepvo train", "undeepvo eval odom", "![trajectory_09]",
                   "![depth_sample_09", "turns of sequence 09", "[report.html](report.html)", "infer/09/video.mp4"):
        assert needle in report, needle
    assert "AbsRel" in printed and "report:" in printed and "report.html" in printed
    for name in ("eval/odom_09.json", "eval/depth_09.json", "eval/trajectory_09.png", "eval/errors_09.png",
                 "infer/09/poses.txt", "infer/09/video.mp4", "run/checkpoints/last.pt", "summary.json", "report.html"):
        assert (out / name).is_file(), name
    summary = json.loads((out / "summary.json").read_text())
    assert summary["train"]["step"] == 4 and 0 < summary["depth"]["09"]["abs_rel"] < 10
    assert reproduce_commands(report) == summary["commands"]
    # every file a printed command names with --json / --out / --video is one the demo wrote
    for command in summary["commands"]:
        argv = shlex.split(command)
        for flag in ("--json", "--video"):
            if flag in argv:
                assert (folder / argv[argv.index(flag) + 1]).is_file(), command
    video = summary["video"]["09"]
    assert video["frames"] == 20 and video["fps"] == pytest.approx(10.0) and video["duration_s"] == pytest.approx(2.0)


@pytest.mark.slow
@pytest.mark.skipif(find_chromium() is None, reason=SKIP_REASON)
def test_demo_report_html_in_chromium(quick_demo, tmp_path):
    folder, _ = quick_demo
    out = folder / OUT
    report = inspect_page(out / "report.html", tmp_path)
    # top view (devkit style), errors by length, three depth strips; the video of sequence 09
    check_loaded(report, images=5, videos=1)
    assert report["videos"][0]["duration"] == pytest.approx(2.0)
    assert {"summary", "odometry", "per-length", "depth-09"} <= set(report["tables"])
    summary_cells = [c for c in report["cells"] if c["table"] == "summary"]
    assert check_cells(summary_cells, out) == 10  # the summary table's numbers are summary.json's
    assert check_cells(report["cells"], out) > 40  # and every other table's are its JSON's


@pytest.mark.slow
def test_the_printed_commands_reproduce_what_the_demo_wrote(quick_demo, tmp_path, monkeypatch):
    folder, _ = quick_demo
    first = folder / OUT
    commands = reproduce_commands((first / "report.md").read_text())
    monkeypatch.chdir(tmp_path)
    for command in commands:
        argv = shlex.split(command)
        assert argv[0] == "undeepvo"
        assert main(argv[1:]) == 0, command
    second = tmp_path / OUT
    for name in ("data/poses/09.txt", "data/sequences/09/calib.txt", "infer/09/poses.txt", "infer/09/poses_tum.txt"):
        assert (second / name).read_bytes() == (first / name).read_bytes(), name
    for name in ("eval/odom_09.json", "eval/depth_09.json"):  # the report's numbers, and the paths they name
        assert json.loads((second / name).read_text()) == json.loads((first / name).read_text()), name
    depth_names = sorted(p.name for p in (first / "infer/09/depth").iterdir())
    assert depth_names == sorted(p.name for p in (second / "infer/09/depth").iterdir()) and len(depth_names) == 20
    for name in depth_names:
        np.testing.assert_array_equal(np.load(second / "infer/09/depth" / name), np.load(first / "infer/09/depth" / name))
    assert json.loads((second / "infer/09/infer.json").read_text())["video"]["frames"] == 20


def test_synth_stage_reuses_a_world_made_by_the_same_commands(tmp_path, capsys):
    opts = DemoOptions(out=str(tmp_path / "demo"), size=(64, 32), train_sequences=("00",), train_frames=3, test_frames=3)
    stages = [s for s in opts.stages() if s.kind == "synth"]
    data = Path(opts.paths()["data"])
    assert _synthesize_cached(stages, data)["reused"] is False
    assert _synthesize_cached(stages, data)["reused"] is True
    opts.test_frames = 4  # other commands: the world is made again
    assert _synthesize_cached([s for s in opts.stages() if s.kind == "synth"], data)["reused"] is False
    assert len(list((data / "sequences" / "09" / "image_2").glob("*.png"))) == 4


def test_stages_train_on_the_demo_split_and_eval_the_files_the_report_reads():
    opts = DemoOptions(out="demo_out", overrides=["train.batch_size=2"])
    train = next(s for s in opts.stages() if s.kind == "train")
    argv = list(train.argv)
    sets = [argv[i + 1] for i, a in enumerate(argv) if a == "--set"]
    assert sets == ["train.seed=0", 'data.train_sequences=["00", "01", "02", "03"]', 'data.val_sequences=["09"]',
                    "train.batch_size=2"]
    assert shlex.split(train.command())[1:] == argv  # the printed command parses back to what ran
    odom = [s.argv for s in opts.stages() if s.argv[:2] == ("eval", "odom")]
    # The files run_demo reads for the report: refined poses, and the pose network's alone.
    assert any("demo_out/eval/odom_09.json" in a and "demo_out/infer/09/poses.txt" in a for a in odom)
    assert any("demo_out/eval/odom_09_network.json" in a and "demo_out/infer/09_network/poses.txt" in a for a in odom)
    infer = {s.argv[s.argv.index("--out") + 1]: s.argv for s in opts.stages() if s.kind == "infer"}
    # Explicit both ways: the network-alone stage must say so, whatever infer's default.
    backend = infer["demo_out/infer/09"].index("--backend")
    assert infer["demo_out/infer/09"][backend + 1] == DemoOptions().backend != "none"
    network = infer["demo_out/infer/09_network"]
    assert network[network.index("--backend") + 1] == "none"
