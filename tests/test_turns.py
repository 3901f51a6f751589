"""Turns of a drive: found in GT, each scored for sign and size on the estimate."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from undeepvo.data.kitti import read_poses
from undeepvo.evaluation.turns import find_turns, format_turn_table, headings_deg, turn_summary, turn_table

KITTI = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti"


def drive(plan, step_m: float = 1.0, noise_deg: float = 0.0, seed: int = 0) -> np.ndarray:
    """``(N, 4, 4)`` poses of a planar drive: ``plan`` is ``[(frames, total heading change deg), ...]``;
    each stretch spreads its heading change evenly over its frames (positive: right turn)."""
    rng = np.random.default_rng(seed)
    poses = [np.eye(4)]
    for frames, total_deg in plan:
        for _ in range(frames):
            angle = np.radians(total_deg / frames + noise_deg * rng.standard_normal())
            c, s = np.cos(angle), np.sin(angle)
            step = np.eye(4)
            step[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]  # about +y (down): z turns towards +x
            step[2, 3] = step_m
            poses.append(poses[-1] @ step)
    return np.stack(poses)


PLAN = [(40, 0.0), (30, 90.0), (40, 0.0), (20, -90.0), (30, 0.0), (25, 45.0), (30, 0.0)]


def test_heading_is_positive_for_a_right_turn_and_unwrapped():
    circle = drive([(72, 360.0)])
    heading = headings_deg(circle)
    assert heading[-1] == pytest.approx(360.0)  # not 0: unwrapped
    # turning right moves the camera towards +x (x right, z forward)
    assert circle[10, 0, 3] > 0 and heading[10] > 0


def test_finds_each_turn_with_its_frames_and_size():
    gt = drive(PLAN, noise_deg=0.01)
    turns = find_turns(gt)
    assert len(turns) == 3
    starts = [40, 40 + 30 + 40, 40 + 30 + 40 + 20 + 30]
    lengths = [30, 20, 25]
    for (start, end), s, n in zip(turns, starts, lengths):
        # smoothing blurs the edges by a few frames, never more
        assert abs(start - s) <= 3 and abs(end - (s + n)) <= 3
    rows = turn_table(gt, gt)
    assert [round(r["gt_deg"]) for r in rows] == [90, -90, 45]
    assert all(r["sign_correct"] and abs(r["size_error_pct"]) < 1e-9 for r in rows)


def test_min_turn_deg_drops_small_turns():
    gt = drive(PLAN)
    assert len(find_turns(gt, min_turn_deg=50)) == 2
    assert find_turns(drive([(100, 0.0)], noise_deg=0.02)) == []  # straight with GT-like noise: no turn


def test_a_pause_inside_a_turn_merges_but_a_turn_the_other_way_splits():
    paused = drive([(20, 0.0), (15, 45.0), (6, 0.0), (15, 45.0), (20, 0.0)])
    assert len(find_turns(paused)) == 1
    assert turn_table(paused, paused)[0]["gt_deg"] == pytest.approx(90.0, abs=1e-6)
    s_bend = drive([(20, 0.0), (15, 45.0), (15, -45.0), (20, 0.0)])
    assert [round(r["gt_deg"]) for r in turn_table(s_bend, s_bend)] == [45, -45]


def test_wrong_sign_and_wrong_size_are_reported_separately():
    gt = drive(PLAN)
    mirrored = drive([(n, -deg) for n, deg in PLAN])
    smaller = drive([(n, deg * 0.6) for n, deg in PLAN])
    wrong = turn_table(gt, mirrored)
    assert not any(r["sign_correct"] for r in wrong) and {r["direction"] for r in wrong} == {"wrong"}
    assert all(abs(r["size_error_pct"]) < 1e-6 for r in wrong)  # right size, wrong way
    small = turn_table(gt, smaller)
    assert all(r["sign_correct"] for r in small)  # 60 % of the turn is still taking it
    np.testing.assert_allclose([r["size_error_pct"] for r in small], -40.0, atol=1e-6)
    assert turn_summary(wrong) == {"turns": 3, "sign_correct": 0, "missed": 0,
                                   "mean_abs_size_error_pct": pytest.approx(0.0, abs=1e-6)}
    text = format_turn_table(wrong)
    assert text.count("WRONG") == 3 and "0 of 3 turns" in text


def test_a_still_estimate_is_never_sign_correct():
    gt = drive(PLAN)
    still = np.tile(np.eye(4), (len(gt), 1, 1))
    rows = turn_table(gt, still)
    assert not any(r["sign_correct"] for r in rows) and {r["direction"] for r in rows} == {"missed"}
    np.testing.assert_allclose([r["size_error_pct"] for r in rows], -100.0)


def test_a_tiny_turn_of_the_right_sign_is_missed_not_right():
    # The demo's pose network turned -0.6 deg at a -91 deg corner: the sign matched, the plot was straight.
    gt = drive(PLAN)
    rows = turn_table(gt, drive([(n, deg * 0.01) for n, deg in PLAN]))
    assert [r["direction"] for r in rows] == ["missed"] * 3 and not any(r["sign_correct"] for r in rows)
    assert turn_summary(rows)["missed"] == 3
    text = format_turn_table(rows)
    assert text.count("MISSED") == 3 and "0 of 3 turns in the right direction (3 missed" in text
    # Just under / just over half the GT turn: the boundary is MIN_TURN_FRACTION.
    assert {r["direction"] for r in turn_table(gt, drive([(n, deg * 0.45) for n, deg in PLAN]))} == {"missed"}
    assert {r["direction"] for r in turn_table(gt, drive([(n, deg * 0.55) for n, deg in PLAN]))} == {"right"}


def test_refuses_mismatched_inputs():
    with pytest.raises(ValueError, match="150 poses"):
        turn_table(drive([(149, 0.0)]), drive([(100, 0.0)]))
    with pytest.raises(ValueError, match=r"\(N, 4, 4\)"):
        headings_deg(np.eye(4))
    with pytest.raises(ValueError, match="min_turn_deg"):
        find_turns(drive([(10, 0.0)]), min_turn_deg=0)


def test_kitti_09_has_its_known_turns():
    path = KITTI / "poses" / "09.txt"
    if not path.is_file():
        pytest.skip(f"KITTI reference data not found at {path}")
    gt = read_poses(path)
    rows = turn_table(gt, gt)
    assert len(rows) >= 8
    # every reported turn is at least 20 deg; 09 has three turns of about 130-160 deg
    assert all(abs(r["gt_deg"]) >= 20 for r in rows)
    assert sum(abs(r["gt_deg"]) > 120 for r in rows) >= 3
