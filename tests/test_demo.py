"""The main job end to end (`undeepvo demo --quick`): every stage runs, the report is complete,
and a second run with the same seed gives the same numbers."""

from __future__ import annotations

import json

import pytest

from undeepvo.cli import main


@pytest.mark.slow
def test_demo_quick_end_to_end_is_reproducible(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--quick", "--out", str(out), "--no-progress"]) == 0
    printed = capsys.readouterr().out
    report = (out / "report.md").read_text()
    for needle in ("t_rel (%)", "abs_rel", "undeepvo train", "undeepvo eval odom", "![trajectory_09]", "![depth_sample_09"):
        assert needle in report, needle
    assert "AbsRel" in printed and "report:" in printed
    for name in ("eval/odom.json", "eval/depth_09.json", "eval/trajectory_09.png", "eval/errors_pooled.png",
                 "infer/09/poses.txt", "run/checkpoints/last.pt", "summary.json"):
        assert (out / name).is_file(), name
    first = json.loads((out / "summary.json").read_text())
    assert first["train"]["step"] == 4 and 0 < first["depth"]["09"]["abs_rel"] < 10

    # Same seed again, into the same folder: the world is reused, training starts afresh.
    assert main(["demo", "--quick", "--out", str(out), "--no-progress"]) == 0
    second = json.loads((out / "summary.json").read_text())
    assert second["synth"]["reused"] is True
    assert second["depth"] == first["depth"]
    assert second["odometry"] == first["odometry"]
