"""evo, the tool the field compares trajectories with, reads our outputs and agrees with our numbers.

``evo_ape`` / ``evo_rpe`` run as a user runs them, on ``undeepvo infer``'s ``poses.txt`` (KITTI
format) and ``poses_tum.txt`` (TUM) against ground truth, with the alignment of each of our ATEs
(none: no flag, SE(3): ``-a``, Sim(3): ``-as``). ATE and frame-to-frame RPE (translation and
rotation) must agree within 1e-6 relative. The same for the shared KITTI data (ORB-SLAM2 on 00).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
from test_infer import checkpoint, engine, make_kitti_sequence  # noqa: F401  (fixtures by name)
from test_turns import drive

from undeepvo.data.kitti import read_poses, read_times, write_poses
from undeepvo.evaluation.odometry import ate, rpe
from undeepvo.inference.io import read_tum, write_tum
from undeepvo.inference.odometry import run_sequence

pytest.importorskip("evo", reason="evo is not installed (pip install evo; the [test] extra has it)")
pytestmark = pytest.mark.slow  # each evo run starts a Python with numpy, scipy and matplotlib

KITTI = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti"
REL = 1e-6
EVO_ALIGN_FLAGS = {"none": [], "se3": ["-a"], "sim3": ["-a", "-s"]}


def evo_stats(tool: str, args: list[str], work: Path) -> dict:
    """Run ``evo_ape``/``evo_rpe`` with ``args`` and return the ``stats.json`` of its saved results."""
    executable = Path(sys.executable).with_name(tool)
    executable = str(executable) if executable.is_file() else shutil.which(tool)
    if executable is None:
        pytest.skip(f"{tool} not found beside {sys.executable} or on PATH")
    work.mkdir(parents=True, exist_ok=True)
    results = work / f"{tool}_{len(list(work.glob('*.zip')))}.zip"
    # evo keeps its settings in ~/.evo: a private HOME keeps the user's untouched
    env = {**os.environ, "HOME": str(work), "MPLBACKEND": "Agg"}
    done = subprocess.run([executable, *args, "--save_results", str(results), "--no_warnings"], env=env,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, f"{tool} {' '.join(args)} failed:\n{done.stdout}\n{done.stderr}"
    with zipfile.ZipFile(results) as archive:
        return json.loads(archive.read("stats.json"))


def compare(ours: dict, evo: dict, label: str) -> list[str]:
    """Rows 'label ours evo relative difference' (printed for the record) after asserting agreement."""
    rows = []
    for key, value in ours.items():
        assert value == pytest.approx(evo[key], rel=REL), f"{label} {key}: ours {value!r}, evo {evo[key]!r}"
        rows.append(f"{label:<32}{key:<8}{value:>22.15g}{evo[key]:>22.15g}{abs(value / evo[key] - 1):>10.1e}")
    return rows


def our_and_evo_numbers(format_: str, gt_file: Path, est_file: Path, gt: np.ndarray, est: np.ndarray,
                        work: Path) -> list[str]:
    """ATE (3 alignments) and RPE (translation, rotation) of ours and evo's, asserted equal; rows for the record."""
    rows = []
    for align, flags in EVO_ALIGN_FLAGS.items():
        evo = evo_stats("evo_ape", [format_, str(gt_file), str(est_file), *flags], work)
        ours = ate(gt, est, align)
        rows += compare({k: ours[k] for k in ("rmse", "mean", "median", "max")}, evo, f"{format_} ATE {align}")
    ours = rpe(gt, est)
    for relation, key in (("trans_part", "trans"), ("angle_deg", "rot")):
        evo = evo_stats("evo_rpe", [format_, str(gt_file), str(est_file), "-r", relation, "--delta", "1",
                                    "--delta_unit", "f"], work)
        rows += compare({"rmse": ours[f"{key}_rmse_{'m' if key == 'trans' else 'deg'}"],
                         "mean": ours[f"{key}_mean_{'m' if key == 'trans' else 'deg'}"]}, evo, f"{format_} RPE {key}")
    return rows


def test_evo_agrees_on_our_infer_outputs(tmp_path, engine, capsys):  # noqa: F811
    # A drive with turns (not a straight line, where the alignment's rotation about the line is free).
    seq = make_kitti_sequence(tmp_path / "kitti", "05", count=40, gt=False)
    gt = drive([(10, 0.0), (12, 60.0), (8, 0.0), (9, -40.0)], step_m=0.8)
    (tmp_path / "kitti" / "poses").mkdir()
    write_poses(tmp_path / "kitti" / "poses" / "05.txt", gt)
    out = tmp_path / "out"
    run_sequence(seq, engine, out, progress=False)
    est = read_poses(out / "poses.txt")
    assert np.ptp(est[:, :3, 3], axis=0).max() > 0.1  # the estimate moves

    rows = our_and_evo_numbers("kitti", tmp_path / "kitti" / "poses" / "05.txt", out / "poses.txt", gt, est,
                               tmp_path / "evo_kitti")
    # TUM: the same poses with timestamps (times.txt); evo associates them with the GT's by time.
    gt_tum = write_tum(tmp_path / "gt_tum.txt", read_times(seq / "times.txt"), gt)
    _, est_from_tum = read_tum(out / "poses_tum.txt")
    _, gt_from_tum = read_tum(gt_tum)
    rows += our_and_evo_numbers("tum", gt_tum, out / "poses_tum.txt", gt_from_tum, est_from_tum, tmp_path / "evo_tum")
    # and poses_tum.txt holds the trajectory of poses.txt (to its 10 significant digits)
    np.testing.assert_allclose(est_from_tum, est, atol=1e-8)
    with capsys.disabled():
        print("\n" + "\n".join(rows))


@pytest.mark.skipif(not (KITTI / "poses" / "00.txt").is_file(), reason=f"KITTI reference data not found at {KITTI}")
def test_evo_agrees_on_orb_slam2_kitti_00(tmp_path, capsys):
    # The published example of evo's own documentation: ORB-SLAM2 (stereo) on KITTI 00.
    gt_file, est_file = KITTI / "poses" / "00.txt", KITTI / "estimates" / "evo_ORB-SLAM2" / "00.txt"
    gt, est = read_poses(gt_file), read_poses(est_file)
    rows = []
    for align, flags in EVO_ALIGN_FLAGS.items():
        evo = evo_stats("evo_ape", ["kitti", str(gt_file), str(est_file), *flags], tmp_path)
        ours = ate(gt, est, align)
        rows += compare({"rmse": ours["rmse"], "max": ours["max"]}, evo, f"KITTI 00 ORB-SLAM2 ATE {align}")
    evo = evo_stats("evo_rpe", ["kitti", str(gt_file), str(est_file), "-r", "trans_part"], tmp_path)
    rows += compare({"rmse": rpe(gt, est)["trans_rmse_m"]}, evo, "KITTI 00 ORB-SLAM2 RPE trans")
    with capsys.disabled():
        print("\n" + "\n".join(rows))
