"""Real frames end to end: ``undeepvo infer`` on 31 frames of KITTI odometry sequence 01, then ``eval odom``.

The network is a tiny random one (the fixture checkpoint): this checks that real images, their real
calibration and their GT poses go through the whole chain, not accuracy.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import REAL, require
from undeepvo.cli import main
from undeepvo.data.kitti import read_poses, write_poses

MONO01 = REAL / "kitti_odometry_01_left_frames000000-000030_niconielsen32"
FRAMES = 31


def test_infer_and_eval_odom_on_real_sequence_01(tmp_path, tiny_checkpoint, capsys):
    folder = require(MONO01)
    calib = folder / "calib.txt"  # P0 and P1 as two unlabelled rows, read in KITTI's order
    out = tmp_path / "infer"
    code = main(["infer", str(folder / "image_l"), "--checkpoint", str(tiny_checkpoint), "--out", str(out),
                 "--calib", str(calib), "--camera", "0", "--no-progress"])
    assert code == 0
    est = read_poses(out / "poses.txt")
    assert est.shape == (FRAMES, 4, 4) and np.all(np.isfinite(est))
    np.testing.assert_allclose(est[0], np.eye(4), atol=1e-9)
    depths = sorted((out / "depth").glob("*.npy"))
    assert len(depths) == FRAMES
    depth = np.load(depths[-1])
    assert depth.shape == (376, 1241) and np.all(depth > 0)
    info = json.loads((out / "infer.json").read_text())
    assert info["pose_frame"] == "cam0"  # with a KITTI calib, poses.txt holds cam0's trajectory like poses/01.txt

    gt = read_poses(folder / "poses.txt")[:FRAMES]  # poses.txt covers frames 0..50
    write_poses(tmp_path / "01.txt", gt)
    capsys.readouterr()
    code = main(["eval", "odom", "--gt", str(tmp_path / "01.txt"), "--est", str(out / "poses.txt"),
                 "--json", str(tmp_path / "odom.json")])
    assert code == 0
    result = json.loads((tmp_path / "odom.json").read_text())
    printed = capsys.readouterr().out
    assert "ATE" in printed
    scored = result["sequences"]["01"]
    assert scored["frames"] == FRAMES and scored["path_length_m"] == pytest.approx(29.3, abs=0.1)  # GT, frames 0-30
    assert scored["segments"] == 0  # too short for the devkit's 100..800 m segments; ATE and RPE still score it
    assert np.isfinite(scored["ate"]["se3"]["rmse"]) and scored["ate"]["se3"]["frames"] == FRAMES
    assert scored["rpe"]["pairs"] == FRAMES - 1 and np.isfinite(scored["rpe"]["trans_rmse_m"])
