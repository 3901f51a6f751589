"""Frame-to-frame motion statistics (undeepvo.evaluation.motion) and benchmarks/motion_stats.py."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from undeepvo.data.kitti import read_poses, write_poses
from undeepvo.evaluation.motion import (
    KITTI_LIKE,
    check_criteria,
    format_motion_table,
    motion_statistics,
    relative_motion,
)

KITTI_POSES = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti" / "poses"
needs_kitti = pytest.mark.skipif(not KITTI_POSES.is_dir(), reason=f"KITTI ground-truth poses not found at {KITTI_POSES}")
SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "motion_stats.py"


def _drive(yaw_deg_per_frame, steps, pitch_deg_per_frame=None) -> np.ndarray:
    """``(N + 1, 4, 4)`` KITTI poses (x right, y down, z forward) of a planar drive with the given
    per-frame heading changes (positive: left) and step lengths, optionally pitching."""
    yaw = np.deg2rad(np.asarray(yaw_deg_per_frame, dtype=np.float64))
    pitch = np.deg2rad(np.zeros_like(yaw) if pitch_deg_per_frame is None else np.asarray(pitch_deg_per_frame))
    poses = [np.eye(4)]
    for y, p, s in zip(yaw, pitch, steps):
        # A left turn rotates the camera about -y (y points down); pitching up about +x.
        cy, sy, cp, sp = np.cos(-y), np.sin(-y), np.cos(p), np.sin(p)
        Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
        Rx = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
        rel = np.eye(4)
        rel[:3, :3] = Ry @ Rx
        rel[:3, 3] = [0.0, 0.0, s]
        poses.append(poses[-1] @ rel)
    return np.stack(poses)


def test_relative_motion_of_a_known_drive():
    poses = _drive([1.0] * 5 + [-2.0] * 5, [1.0] * 5 + [0.0] * 5, [0.0] * 9 + [0.5])
    motion = relative_motion(poses)
    np.testing.assert_allclose(motion["yaw_deg"], [1.0] * 5 + [-2.0] * 5, atol=1e-9)  # left positive
    np.testing.assert_allclose(motion["step_m"], [1.0] * 5 + [0.0] * 5, atol=1e-9)
    np.testing.assert_allclose(motion["pitch_deg"], [0.0] * 9 + [0.5], atol=1e-9)  # camera tilting up
    np.testing.assert_allclose(motion["roll_deg"], 0.0, atol=1e-9)
    # Frame-0 coordinates do not matter: the same drive seen from elsewhere moves the same.
    offset = np.eye(4)
    offset[:3, :3] = _drive([37.0], [0.0])[1, :3, :3]
    offset[:3, 3] = [5.0, -2.0, 9.0]
    moved = relative_motion(offset @ poses)
    for key in motion:
        np.testing.assert_allclose(moved[key], motion[key], atol=1e-9)
    with pytest.raises(ValueError, match="poses"):
        relative_motion(poses[:1])


def test_statistics_of_a_known_drive():
    # 100 frames: 20 stopped, 30 gentle (0.5 deg), 10 sharp (3 deg right), 40 straight and fast.
    yaw = [0.0] * 20 + [0.5] * 30 + [-3.0] * 10 + [0.0] * 40
    steps = [0.0] * 20 + [1.0] * 40 + [2.5] * 40
    stats = motion_statistics([_drive(yaw, steps)])
    assert stats["frames"] == 100 and stats["distance_m"] == pytest.approx(140.0)
    assert stats["yaw_band_share"] == pytest.approx(0.30)
    assert stats["yaw_left_deg"] == pytest.approx(15.0) and stats["yaw_right_deg"] == pytest.approx(30.0)
    assert stats["left_right_ratio"] == pytest.approx(0.5)
    assert stats["stopped_share"] == pytest.approx(0.20)
    assert stats["step_max_m"] == pytest.approx(2.5) and stats["step_p5_m"] == pytest.approx(0.0)
    assert stats["yaw_abs_p99_deg"] == pytest.approx(3.0)
    passed = check_criteria(stats, stats)  # against itself: every ratio is 1
    assert passed["yaw_abs_p50_deg"] and passed["stopped_share"] and passed["step_max_m"]
    assert not passed["left_right_ratio"]  # twice as much right turning as left


def test_table_says_which_criteria_fail():
    straight = motion_statistics([_drive([0.0] * 50, [1.0] * 50)])
    reference = motion_statistics([_drive([0.0, 0.3, 1.0, -0.3, -1.0, 2.0, -2.0, 0.1, 0.0, 0.0] * 5, [1.0] * 50)])
    table = format_motion_table(straight, reference, ("straight", "reference"))
    assert table.startswith("| per frame | straight | reference | target | pass |")
    assert "**NO**" in table and "\\|yaw\\| p90 (deg)" in table
    passed = check_criteria(straight, reference)
    assert table.rstrip().endswith(f"{sum(passed.values())} of {len(KITTI_LIKE)} criteria pass.")
    assert not passed["yaw_band_share"] and not passed["step_max_m"] and not passed["stopped_share"]


@needs_kitti
def test_kitti_ground_truth_statistics():
    """The numbers issue 9 quotes for KITTI 00-10, and KITTI passes its own criteria."""
    stats = motion_statistics([read_poses(KITTI_POSES / f"{i:02d}.txt") for i in range(11)])
    assert stats["frames"] == 23190
    expected = {"yaw_abs_p50_deg": 0.15, "yaw_abs_p75_deg": 0.58, "yaw_abs_p90_deg": 1.79, "yaw_abs_p99_deg": 3.56,
                "step_p5_m": 0.32, "step_p95_m": 1.50, "step_max_m": 2.74, "pitch_abs_p90_deg": 0.28}
    for key, value in expected.items():
        assert stats[key] == pytest.approx(value, abs=0.006), key
    assert stats["yaw_band_share"] == pytest.approx(0.31, abs=0.005)
    assert stats["stopped_share"] == pytest.approx(0.012, abs=0.001)
    assert all(check_criteria(stats, stats).values())


def _script():
    spec = importlib.util.spec_from_file_location("motion_stats_script", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_script_compares_pose_folders(tmp_path, capsys):
    judged, reference = tmp_path / "judged", tmp_path / "reference"
    judged.mkdir()
    reference.mkdir()
    write_poses(judged / "00.txt", _drive([0.0] * 30, [1.0] * 30))
    write_poses(reference / "00.txt", _drive([0.0, 0.5, 3.0, -0.5, -3.0] * 6, [0.0, 1.0, 2.5] * 10))
    write_poses(reference / "01.txt", _drive([0.4] * 20, [1.0] * 20))
    code = _script().main(["--poses", str(judged), "--reference", str(reference)])
    out = capsys.readouterr().out
    assert code == 1 and "**NO**" in out and "sequences 00 01" in out  # a straight line is not KITTI-like
    assert _script().main(["--poses", str(reference), "--reference", str(reference), "--sequences", "00"]) in (0, 1)
    assert _script().main(["--poses", str(tmp_path / "missing"), "--reference", str(reference)]) == 2
    assert "no such pose folder" in capsys.readouterr().err


@needs_kitti
def test_script_on_the_synthetic_routes(capsys):
    code = _script().main(["--synth", "0", "--frames", "400", "--reference", str(KITTI_POSES)])
    out = capsys.readouterr().out
    assert code == 0 and "12 of 12 criteria pass." in out
