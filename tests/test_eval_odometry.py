"""KITTI odometry evaluation: devkit reference figures, known synthetic values, errors, CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from undeepvo.cli import main
from undeepvo.data.kitti import read_poses, write_poses
from undeepvo.errors import DataError
from undeepvo.evaluation.odometry import (
    PRECISIONS,
    ate,
    evaluate_odometry,
    last_frames_from_segment_length,
    load_odometry_inputs,
    load_pose_pair,
    mean_relative_error,
    per_length_errors,
    read_trajectory,
    relative_errors,
    rotation_error,
    rpe,
    snippet_ate,
    snippet_errors,
    trajectory_distances,
    umeyama_alignment,
)
from undeepvo.evaluation.report import format_odometry_table

KITTI = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti"
needs_kitti = pytest.mark.skipif(
    not (KITTI / "poses" / "00.txt").is_file(), reason=f"KITTI reference data not found at {KITTI}"
)


def rot_y(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def straight_line(n: int, step_m: float = 1.0) -> np.ndarray:
    """``(n, 4, 4)`` poses driving along +z, ``step_m`` per frame."""
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 2, 3] = step_m * np.arange(n)
    return poses


def curvy(n: int, seed: int = 0) -> np.ndarray:
    """A smooth planar drive with turning heading, ~1 m per frame."""
    rng = np.random.default_rng(seed)
    poses = [np.eye(4)]
    for _ in range(n - 1):
        step = np.eye(4)
        step[:3, :3] = rot_y(0.02 * np.sin(len(poses) / 40.0) + 0.001 * rng.standard_normal())
        step[:3, 3] = [0.0, 0.0, 1.0]
        poses.append(poses[-1] @ step)
    return np.stack(poses)


# ---------------------------------------------------------------------------------------------
# Official devkit reference figures
# ---------------------------------------------------------------------------------------------

REFERENCE_ROWS = [
    # estimate, GT, segments, t_rel (%), r_rel (deg/100m) of the official devkit
    ("estimates/evo_ORB-SLAM2/00.txt", "poses/00.txt", 3283, 0.69973371, 0.253352139),
    ("estimates/kitti-odom-eval_example_1/09.txt", "poses/09.txt", 958, 2.60684229, 0.287709546),
    ("cases/09_scale1.05.txt", "poses/09.txt", 958, 3.7864577, 0.0),
]


@needs_kitti
@pytest.mark.parametrize("precision", PRECISIONS)
@pytest.mark.parametrize("est_file, gt_file, segments, t_ref, r_ref", REFERENCE_ROWS)
def test_devkit_reference_figures(est_file, gt_file, segments, t_ref, r_ref, precision):
    score = mean_relative_error(
        relative_errors(read_poses(KITTI / gt_file), read_poses(KITTI / est_file), precision=precision)
    )
    assert score["segments"] == segments
    assert score["t_rel"] == pytest.approx(t_ref, rel=1e-4)
    if r_ref == 0.0:
        # a pure scale error: the devkit's float acos rounds to exactly 0; double gives ~1e-8
        if precision == "float32":
            assert score["r_rel"] == 0.0
        else:
            assert score["r_rel"] == pytest.approx(0.0, abs=1e-6)
    else:
        assert score["r_rel"] == pytest.approx(r_ref, rel=1e-4)


@needs_kitti
@pytest.mark.parametrize("est_file, gt_file, segments, t_ref, r_ref", REFERENCE_ROWS[:2])
def test_float32_mode_mirrors_the_devkit_closely(est_file, gt_file, segments, t_ref, r_ref):
    # the float32 mode reproduces the devkit's float arithmetic, so it is much closer than 1e-4
    score = mean_relative_error(
        relative_errors(read_poses(KITTI / gt_file), read_poses(KITTI / est_file), precision="float32")
    )
    assert score["t_rel"] == pytest.approx(t_ref, rel=1e-6)
    assert score["r_rel"] == pytest.approx(r_ref, rel=1e-6)


@needs_kitti
def test_ate_of_orb_slam2_on_00():
    gt = read_poses(KITTI / "poses/00.txt")
    est = read_poses(KITTI / "estimates/evo_ORB-SLAM2/00.txt")
    se3, sim3, none = ate(gt, est, "se3"), ate(gt, est, "sim3"), ate(gt, est, "none")
    assert se3["rmse"] == pytest.approx(1.30344971, rel=1e-6)
    assert se3["scale"] == 1.0
    assert sim3["rmse"] == pytest.approx(0.937709074, rel=1e-6)
    assert sim3["scale"] == pytest.approx(1.0047, abs=5e-5)
    assert none["rmse"] > se3["rmse"] > sim3["rmse"]


@needs_kitti
def test_rigid_world_change_leaves_relative_error_and_se3_ate_at_zero():
    gt = read_poses(KITTI / "poses/09.txt")
    est = read_poses(KITTI / "cases/09_rigid_world.txt")
    score = mean_relative_error(relative_errors(gt, est, precision="float64"))
    assert score["segments"] == 958
    assert score["t_rel"] < 1e-6 and score["r_rel"] < 1e-4
    assert ate(gt, est, "se3")["rmse"] < 1e-6
    assert ate(gt, est, "none")["rmse"] > 10.0  # the world frame really differs


@needs_kitti
def test_similarity_case_needs_sim3_with_scale_two():
    gt = read_poses(KITTI / "poses/09.txt")
    est = read_poses(KITTI / "cases/09_sim_scale0.5_rigid_world.txt")
    sim3 = ate(gt, est, "sim3")
    assert sim3["rmse"] < 1e-6
    assert sim3["scale"] == pytest.approx(2.0, rel=1e-9)
    assert ate(gt, est, "se3")["rmse"] > 10.0


@needs_kitti
@pytest.mark.parametrize("precision", PRECISIONS)
def test_ground_truth_against_itself_scores_zero(precision):
    gt = read_poses(KITTI / "poses/09.txt")
    result = evaluate_odometry({"09": gt}, {"09": gt.copy()}, precision=precision)["sequences"]["09"]
    assert result["segments"] == 958
    assert result["t_rel"] < 1e-10 and result["r_rel"] < 1e-6
    assert all(result["ate"][a]["rmse"] < 1e-9 for a in ("none", "se3", "sim3"))
    assert result["rpe"]["trans_rmse_m"] < 1e-9 and result["snippet_ate"]["mean"] < 1e-9


@needs_kitti
def test_short_sequence_04_has_no_segments_from_400_m():
    gt = read_poses(KITTI / "poses/04.txt")
    assert 390.0 < trajectory_distances(gt)[-1] < 400.0
    rows = per_length_errors(relative_errors(gt, read_poses(KITTI / "cases/04_scale1.05.txt")))
    counts = {int(r["length_m"]): r["segments"] for r in rows}
    assert [counts[m] for m in (100, 200, 300)] == [21, 15, 7]
    assert all(counts[m] == 0 for m in (400, 500, 600, 700, 800))
    assert all(np.isnan(r["t_rel"]) for r in rows if r["segments"] == 0)


@needs_kitti
def test_pooled_mean_weights_segments_not_sequences(tmp_path):
    names = ("09", "10")
    gt = {n: read_poses(KITTI / f"poses/{n}.txt") for n in names}
    est = {n: read_poses(KITTI / f"estimates/kitti-odom-eval_example_1/{n}.txt") for n in names}
    result = evaluate_odometry(gt, est, precision="float64")
    seqs = result["sequences"]
    weighted = sum(seqs[n]["t_rel"] * seqs[n]["segments"] for n in names) / sum(seqs[n]["segments"] for n in names)
    assert result["pooled"]["segments"] == 958 + 464
    assert result["pooled"]["t_rel"] == pytest.approx(weighted, rel=1e-9)
    # the plain mean of the two sequences is a different number
    plain = result["sequence_mean"]["t_rel"]
    assert plain == pytest.approx((seqs["09"]["t_rel"] + seqs["10"]["t_rel"]) / 2)
    assert abs(plain - result["pooled"]["t_rel"]) > 1e-3


@needs_kitti
def test_indexed_estimate_is_matched_by_frame_index():
    gt_file, est_file = KITTI / "poses/09.txt", KITTI / "estimates/kitti-odom-eval_example_0/09.txt"
    poses, index = read_trajectory(est_file)
    assert index is not None and index[0] == 2 and len(poses) == 1589
    gt, est, info = load_pose_pair(gt_file, est_file)
    assert info["format"] == "indexed" and info["missing_frames"] == 2
    np.testing.assert_array_equal(gt, read_poses(gt_file)[index])
    # the example is up to scale (about 21-22, see PROVENANCE.md)
    assert 20.0 < ate(gt, est, "sim3")["scale"] < 23.0


# ---------------------------------------------------------------------------------------------
# Known values on synthetic trajectories
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("precision", PRECISIONS)
def test_trajectory_distances_of_a_straight_line(precision):
    dist = trajectory_distances(straight_line(11, 2.0), precision)
    assert dist.dtype == np.dtype(precision)
    np.testing.assert_allclose(dist, 2.0 * np.arange(11))


def test_last_frame_is_the_first_strictly_beyond_the_length():
    dist = np.arange(301, dtype=np.float64)  # 1 m per frame
    last = last_frames_from_segment_length(dist, np.array([0, 10, 199, 200]), 100.0)
    # dist[i] > dist[first] + 100 first holds at first + 101; 200 + 101 is beyond the end
    np.testing.assert_array_equal(last, [101, 111, 300, -1])


@pytest.mark.parametrize("precision", PRECISIONS)
def test_segment_grid_and_a_known_translation_error(precision):
    gt = straight_line(301)
    est = straight_line(301, 1.01)  # 1 % too long
    segments = relative_errors(gt, est, precision=precision)
    # starts 0..190 fit a 100 m segment (end at +101), starts 0..90 a 200 m one, nothing longer
    assert len(segments) == 20 + 10
    np.testing.assert_array_equal(segments.first_frame[:3], [0, 0, 10])
    np.testing.assert_array_equal(segments.length_m[:3], [100, 200, 100])
    # errors divide by the nominal length: 101 m of GT vs 102.01 m -> 1.01 m / 100 m
    np.testing.assert_allclose(segments.t_err[segments.length_m == 100], 0.0101, rtol=1e-5)
    np.testing.assert_allclose(segments.t_err[segments.length_m == 200], 2.01 / 200, rtol=1e-5)
    score = mean_relative_error(segments)
    assert score["t_rel"] == pytest.approx((20 * 1.01 + 10 * 1.005) / 30, rel=1e-5)
    assert score["r_rel"] == pytest.approx(0.0, abs=1e-6)


def test_rotation_error_of_the_devkit_formula():
    pose = np.tile(np.eye(4), (3, 1, 1))
    pose[1, :3, :3] = rot_y(0.1)
    pose[2, :3, :3] = rot_z(np.pi) @ rot_y(0.0)
    for precision in PRECISIONS:
        np.testing.assert_allclose(rotation_error(pose, precision), [0.0, 0.1, np.pi], rtol=1e-5, atol=1e-6)


def test_constant_heading_drift_gives_its_rate():
    gt = straight_line(400)
    est = [np.eye(4)]
    for i in range(1, 400):
        step = np.linalg.inv(gt[i - 1]) @ gt[i]
        drift = np.eye(4)
        drift[:3, :3] = rot_y(1e-4)
        est.append(est[-1] @ drift @ step)
    segments = relative_errors(gt, np.stack(est), precision="float64")
    # a segment ending 101 frames later has turned 101e-4 rad over nominal 100 m
    np.testing.assert_allclose(segments.r_err[segments.length_m == 100], 101e-4 / 100, rtol=1e-6)


def test_umeyama_recovers_a_similarity():
    rng = np.random.default_rng(3)
    source = rng.normal(size=(50, 3)) * 10
    R_true = rot_z(0.5) @ rot_y(-0.3)
    target = 1.7 * source @ R_true.T + np.array([1.0, -2.0, 3.0])
    R, t, s = umeyama_alignment(source, target, with_scale=True)
    np.testing.assert_allclose(R, R_true, atol=1e-10)
    np.testing.assert_allclose(t, [1.0, -2.0, 3.0], atol=1e-9)
    assert s == pytest.approx(1.7)
    R, t, s = umeyama_alignment(source, target, with_scale=False)
    assert s == 1.0 and np.linalg.det(R) == pytest.approx(1.0)


def test_ate_alignments_on_a_transformed_trajectory():
    gt = curvy(200)
    world = np.eye(4)
    world[:3, :3] = rot_y(0.4)
    world[:3, 3] = [5.0, 0.0, -3.0]
    est = world @ gt
    est[:, :3, 3] *= 0.5  # and half scale
    assert ate(gt, est, "none")["rmse"] > 1.0
    assert ate(gt, est, "se3")["rmse"] > 1.0
    sim3 = ate(gt, est, "sim3")
    assert sim3["rmse"] < 1e-9 and sim3["scale"] == pytest.approx(2.0)
    with pytest.raises(ValueError, match="align"):
        ate(gt, est, "affine")


def test_rpe_frame_to_frame():
    gt = straight_line(50)
    est = straight_line(50, 1.1)
    result = rpe(gt, est)
    assert result["pairs"] == 49
    assert result["trans_rmse_m"] == pytest.approx(0.1)
    assert result["rot_rmse_deg"] == pytest.approx(0.0, abs=1e-9)
    turned = gt.copy()
    for i in range(50):
        turned[i, :3, :3] = rot_y(np.radians(0.5) * i)  # 0.5 deg per frame, GT has none
    assert rpe(gt, turned)["rot_rmse_deg"] == pytest.approx(0.5)


def test_snippet_ate_scales_each_snippet_and_uses_the_sfmlearner_formula():
    gt = curvy(30)
    scaled = gt.copy()
    scaled[:, :3, 3] *= 3.0
    result = snippet_ate(gt, scaled)
    assert result["snippets"] == 30 - 5 + 1
    assert result["mean"] < 1e-9  # a global scale is removed per snippet
    # hand example: GT moves 1 m per frame, the estimate stands still except one 1 m sideways jump
    gt = straight_line(5)
    est = np.tile(np.eye(4), (5, 1, 1))
    est[4, 0, 3] = 1.0
    sfm, rmse = snippet_errors(gt, est)
    # scale = sum(gt*pred)/sum(pred^2) = 0: the error is the GT itself, sum of squares 0+1+4+9+16
    assert sfm[0] == pytest.approx(np.sqrt(30.0) / 5)
    assert rmse[0] == pytest.approx(np.sqrt(30.0 / 5))


@pytest.mark.parametrize("precision", PRECISIONS)
def test_evaluate_odometry_structure(precision):
    gt = {"01": curvy(300, 1), "00": curvy(250, 2)}
    est = {n: g.copy() for n, g in gt.items()}
    for e in est.values():
        e[:, :3, 3] *= 1.02
    result = evaluate_odometry(gt, est, precision=precision)
    assert list(result["sequences"]) == ["00", "01"]  # sorted, as the devkit pools them
    assert result["pooled"]["segments"] == sum(s["segments"] for s in result["sequences"].values())
    # scaling positions by s scales every segment's relative translation: error |1 - s| * chord
    chords = []
    for name in sorted(gt):
        seg = relative_errors(gt[name], est[name], precision=precision)
        g = gt[name]
        chords.append(np.linalg.norm(g[seg.last_frame, :3, 3] - g[seg.first_frame, :3, 3], axis=1) / seg.length_m)
    expected = 0.02 * np.mean(np.concatenate(chords)) * 100
    assert result["pooled"]["t_rel"] == pytest.approx(expected, rel=1e-4)
    assert 1.8 < result["pooled"]["t_rel"] < 2.05
    assert set(result["pooled"]["ate"]) == {"none", "se3", "sim3"}
    assert result["sequences"]["00"]["ate"]["sim3"]["scale"] == pytest.approx(1 / 1.02)
    table = format_odometry_table(result, "sim3")
    assert "Sim(3)" in table and "pooled" in table and "mean of seqs" in table


def test_float32_and_float64_agree_on_ordinary_data():
    gt = curvy(400, 5)
    rng = np.random.default_rng(1)
    est = gt.copy()
    est[:, :3, 3] += np.cumsum(rng.normal(scale=0.01, size=(400, 3)), axis=0)
    a = mean_relative_error(relative_errors(gt, est, precision="float32"))
    b = mean_relative_error(relative_errors(gt, est, precision="float64"))
    assert a["segments"] == b["segments"] > 0
    assert a["t_rel"] == pytest.approx(b["t_rel"], rel=1e-4)


# ---------------------------------------------------------------------------------------------
# Bad input
# ---------------------------------------------------------------------------------------------


def test_wrong_column_count_names_file_and_line(tmp_path):
    path = tmp_path / "poses.txt"
    path.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1\n")
    with pytest.raises(DataError, match=r"poses\.txt:2: expected 12 numbers, found 11"):
        read_trajectory(path)
    path.write_text("1 0 0 0 0 1 0 0 0 0 1 0 5 6\n")
    with pytest.raises(DataError, match=r"poses\.txt:1: expected 12 numbers .* or 13 .*found 14"):
        read_trajectory(path)


def test_non_finite_value_names_file_and_line(tmp_path):
    path = tmp_path / "est.txt"
    path.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 nan 0 1 0 0 0 0 1 0\n")
    with pytest.raises(DataError, match=r"est\.txt:2: non-finite"):
        read_trajectory(path)
    path.write_text("0 1 0 0 0 0 1 0 0 0 0 1 0\n1 1 0 0 inf 0 1 0 0 0 0 1 0\n")
    with pytest.raises(DataError, match=r"est\.txt:2: non-finite"):
        read_trajectory(path)


def test_indexed_format_must_increase(tmp_path):
    path = tmp_path / "est.txt"
    row = " 1 0 0 0 0 1 0 0 0 0 1 0\n"
    path.write_text("0" + row + "2" + row + "2" + row)
    with pytest.raises(DataError, match=r"est\.txt:3: frame index 2 does not increase"):
        read_trajectory(path)
    path.write_text("0.5" + row)
    with pytest.raises(DataError, match=r"est\.txt:1: frame index 0.5"):
        read_trajectory(path)


def test_length_mismatch_names_both_files(tmp_path):
    write_poses(tmp_path / "gt.txt", straight_line(10))
    write_poses(tmp_path / "est.txt", straight_line(9))
    with pytest.raises(DataError, match=r"est\.txt has 9 poses but its ground truth .*gt\.txt has 10"):
        load_pose_pair(tmp_path / "gt.txt", tmp_path / "est.txt")


def test_indexed_frame_beyond_ground_truth(tmp_path):
    write_poses(tmp_path / "gt.txt", straight_line(3))
    (tmp_path / "est.txt").write_text("0 1 0 0 0 0 1 0 0 0 0 1 0\n5 1 0 0 0 0 1 0 0 0 0 1 0\n")
    with pytest.raises(DataError, match=r"frame index 5 is beyond .*gt\.txt \(3 frames\)"):
        load_pose_pair(tmp_path / "gt.txt", tmp_path / "est.txt")


def test_folder_without_ground_truth_for_a_sequence(tmp_path):
    write_poses(tmp_path / "gt/00.txt", straight_line(5))
    write_poses(tmp_path / "est/00.txt", straight_line(5))
    write_poses(tmp_path / "est/07.txt", straight_line(5))
    with pytest.raises(DataError, match=r"no ground truth for sequence\(s\) 07 .*07\.txt"):
        load_odometry_inputs(tmp_path / "gt", tmp_path / "est")
    with pytest.raises(DataError, match="both be pose files or both folders"):
        load_odometry_inputs(tmp_path / "gt", tmp_path / "est/00.txt")


def test_kitti_root_with_poses_folder_is_accepted(tmp_path):
    write_poses(tmp_path / "root/poses/03.txt", straight_line(5))  # creates the folders
    write_poses(tmp_path / "est/03.txt", straight_line(5))
    gt, est, info = load_odometry_inputs(tmp_path / "root", tmp_path / "est")
    assert list(gt) == ["03"] and info["03"]["gt_file"].endswith("poses/03.txt")


# ---------------------------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------------------------


def test_cli_eval_odom_folders_json_and_plots(tmp_path, capsys):
    for name, seed in (("00", 1), ("05", 2)):
        gt = curvy(260, seed)
        est = gt.copy()
        est[:, :3, 3] *= 1.03
        write_poses(tmp_path / f"gt/{name}.txt", gt)  # creates the folders
        write_poses(tmp_path / f"est/{name}.txt", est)
    out = tmp_path / "out.json"
    code = main(["eval", "odom", "--gt", str(tmp_path / "gt"), "--est", str(tmp_path / "est"),
                 "--align", "sim3", "--json", str(out), "--plots", str(tmp_path / "plots")])
    assert code == 0
    printed = capsys.readouterr().out
    assert "ATE alignment: sim3" in printed and "pooled" in printed
    result = json.loads(out.read_text())
    assert set(result["sequences"]) == {"00", "05"}
    assert result["headline_align"] == "sim3" and result["precision"] == "float32"
    seq = result["sequences"]["00"]
    assert 2.5 < seq["t_rel"] <= 3.0  # 3 % of the chord of each (curved) segment
    assert seq["ate"]["sim3"]["scale"] == pytest.approx(1 / 1.03, rel=1e-6)
    assert {"none", "se3", "sim3"} == set(seq["ate"]) and "rpe" in seq and "snippet_ate" in seq
    assert len(seq["per_length"]) == 8 and seq["per_length"][0]["length_m"] == 100
    assert seq["per_length"][3]["t_rel"] is None  # 260 m: no 400 m segment, NaN written as null
    assert result["pooled"]["segments"] == sum(s["segments"] for s in result["sequences"].values())
    plots = sorted(p.name for p in (tmp_path / "plots").iterdir())
    assert plots == ["errors_00.png", "errors_05.png", "errors_pooled.png", "trajectory_00.png", "trajectory_05.png"]
    assert all((tmp_path / "plots" / p).stat().st_size > 1000 for p in plots)


def test_cli_eval_odom_reports_bad_input_in_one_line(tmp_path, capsys):
    write_poses(tmp_path / "gt.txt", straight_line(10))
    write_poses(tmp_path / "est.txt", straight_line(8))
    assert main(["eval", "odom", "--gt", str(tmp_path / "gt.txt"), "--est", str(tmp_path / "est.txt")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("undeepvo eval: error:") and "8 poses" in err and "\n" not in err


def test_motion_fit_recovers_a_known_gain_and_bias():
    """An estimate that turns 0.7x as much as GT plus 0.05 deg/frame to the right, and moves
    0.6x GT + 0.4 m a frame (the regression-to-the-mean pattern), is measured as exactly that."""
    from undeepvo.evaluation.odometry import motion_fit_of
    import torch

    from undeepvo.geometry.pose import pose_vec_to_matrix

    rng = np.random.default_rng(0)
    n = 300
    yaw_deg = rng.uniform(-3, 3, n)  # + = right: a positive rotation about camera y (down)
    step = rng.uniform(0.0, 2.5, n)

    def chain(yaw, forward):
        vec = torch.zeros(n, 6, dtype=torch.float64)
        vec[:, 2] = torch.from_numpy(forward)
        vec[:, 4] = torch.from_numpy(np.radians(yaw))
        poses = [np.eye(4)]
        for rel in pose_vec_to_matrix(vec).numpy():
            poses.append(poses[-1] @ rel)
        return np.stack(poses)

    gt, est = chain(yaw_deg, step), chain(0.7 * yaw_deg + 0.05, 0.6 * step + 0.4)
    fit = motion_fit_of([(gt, est)])
    assert fit["pairs"] == n
    assert fit["yaw_gain"] == pytest.approx(0.7, abs=1e-6) and fit["yaw_bias_deg"] == pytest.approx(0.05, abs=1e-6)
    assert fit["step_gain"] == pytest.approx(0.6, abs=1e-6) and fit["step_offset_m"] == pytest.approx(0.4, abs=1e-6)
    assert fit["yaw_bias_deg_per_100m"] == pytest.approx(0.05 * n / step.sum() * 100, rel=1e-6)
    perfect = motion_fit_of([(gt, gt)])
    assert perfect["yaw_gain"] == pytest.approx(1.0) and abs(perfect["yaw_bias_deg"]) < 1e-9
