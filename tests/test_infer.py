"""``undeepvo infer``: output formats, streaming == batch, focal normalisation, and every refusal.

The test networks are random, so these tests check formats, shapes and consistency,
never accuracy.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from undeepvo.cli import main
from undeepvo.data.kitti import read_image, read_poses, read_times, write_calib, write_image, write_poses, write_times
from undeepvo.errors import CheckpointError, ConfigError, DataError
from undeepvo.geometry.camera import Camera
from undeepvo.inference.engine import InferenceEngine
from undeepvo.geometry.pose import quaternion_to_rotation, rotation_to_quaternion
from undeepvo.inference.io import camera_to_cam0, open_source, parse_intrinsics, read_tum
from undeepvo.inference.odometry import Odometry, run_sequence

MONO01 = Path(__file__).resolve().parents[2] / "shared" / "data" / "real"
MONO01 = MONO01 / "kitti_odometry_01_left_frames000000-000030_niconielsen32"

NATIVE = (128, 64)  # (width, height) of the fixture images; the tiny networks run at 64x32
FX = 74.0  # at NATIVE: 37 px at the network size, the test checkpoint's train focal (focal scale 1)
INTRINSICS = f"{FX},{FX},63.5,31.5"
CAM2_X = -0.06  # cam2 sits 6 cm left of cam0, as in KITTI


def panning_frames(count: int, seed: int = 0, size=NATIVE) -> list[np.ndarray]:
    """``count`` windows of one wide colour texture, each 3 px right of the previous one."""
    width, height = size
    rng = np.random.default_rng(seed)
    blocks = rng.integers(0, 256, (height // 4 + 1, (width + 3 * count) // 4 + 2, 3), dtype=np.uint8)
    texture = np.repeat(np.repeat(blocks, 4, axis=0), 4, axis=1)[:height]
    return [np.ascontiguousarray(texture[:, 3 * k : 3 * k + width]) for k in range(count)]


def write_folder(folder: Path, images, suffix=".png") -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for k, image in enumerate(images):
        write_image(folder / f"{k:06d}{suffix}", image)
    return folder


def make_kitti_sequence(root: Path, name: str = "05", count: int = 6, gt: bool = True) -> Path:
    """``root/sequences/NN`` with image_2, calib.txt (P0..P3), times.txt and, optionally, poses/NN.txt."""
    seq = root / "sequences" / name
    write_folder(seq / "image_2", panning_frames(count))
    width, height = NATIVE
    K = np.array([[FX, 0.0, (width - 1) / 2], [0.0, FX, (height - 1) / 2], [0.0, 0.0, 1.0]])
    P = {f"P{c}": np.hstack([K, (K @ np.array([-x, 0.0, 0.0]))[:, None]])
         for c, x in ((0, 0.0), (1, 0.54), (2, CAM2_X), (3, 0.48))}  # fmt: skip
    write_calib(seq / "calib.txt", P)
    write_times(seq / "times.txt", 0.1037 * np.arange(count))
    if gt:
        T = np.tile(np.eye(4), (count, 1, 1))
        T[:, 2, 3] = 0.8 * np.arange(count)
        (root / "poses").mkdir()
        write_poses(root / "poses" / f"{name}.txt", T)
    return seq


def stream(engine, camera, images) -> tuple[np.ndarray, list[np.ndarray]]:
    vo = Odometry(engine, camera)
    depths = [vo.step(image)[1] for image in images]
    return np.stack(vo.trajectory), depths


@pytest.fixture
def checkpoint(tmp_path, tiny_checkpoint) -> Path:
    """``tiny_checkpoint`` with pose heads that react to their input.

    Fresh pose heads predict almost no motion whatever the frames (a prior for training), so a
    test comparing trajectories could not tell one pair from another. Larger final weights give
    each pair its own, clearly non-zero, motion.
    """
    from undeepvo.models.checkpoint import save_model_checkpoint

    tiny = InferenceEngine.from_checkpoint(tiny_checkpoint)
    torch.manual_seed(1)
    for head in (tiny.pose_net.translation_head, tiny.pose_net.rotation_head):
        torch.nn.init.normal_(head[-1].weight, std=0.5)
    return save_model_checkpoint(tmp_path / "lively.pt", tiny.config, tiny.depth_net, tiny.pose_net, tiny.train_camera)


@pytest.fixture
def engine(checkpoint) -> InferenceEngine:
    return InferenceEngine.from_checkpoint(checkpoint)


# ---------------------------------------------------------------------------------------------
# Outputs
# ---------------------------------------------------------------------------------------------


def test_kitti_sequence_writes_every_output_in_cam0_convention(tmp_path, checkpoint, engine):
    seq = make_kitti_sequence(tmp_path / "kitti", count=6)
    out = tmp_path / "out"
    # backend="none": compared below with the streaming network path (Odometry's default, no refinement).
    summary = run_sequence(seq, checkpoint, out, batch=4, progress=False, backend="none")  # 2 batches: a boundary pair

    poses = read_poses(out / "poses.txt")
    assert poses.shape == (6, 4, 4)
    np.testing.assert_array_equal(poses[0], np.eye(4))
    assert summary["pose_frame"] == "cam0" and summary["intrinsics_from"].endswith("calib.txt P2")
    # poses.txt is cam0's trajectory: T_cam0_cam2 @ T_w_cam2 @ T_cam2_cam0 of the stepped camera-2 one.
    T_cam0_cam2 = np.eye(4)
    T_cam0_cam2[0, 3] = CAM2_X
    np.testing.assert_allclose(np.array(summary["T_cam0_camera"]), T_cam0_cam2, atol=1e-12)
    camera = Camera(FX, FX, 63.5, 31.5, *NATIVE)
    stepped, _ = stream(engine, camera, [read_image(p) for p in sorted((seq / "image_2").iterdir())])
    np.testing.assert_allclose(poses, camera_to_cam0(stepped, T_cam0_cam2), atol=1e-6)

    tum_lines = (out / "poses_tum.txt").read_text().splitlines()
    assert len(tum_lines) == 6 and all(len(line.split()) == 8 for line in tum_lines)
    rows = np.array([[float(v) for v in line.split()] for line in tum_lines])
    np.testing.assert_allclose(rows[:, 0], read_times(seq / "times.txt"), atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(rows[:, 4:], axis=1), 1.0, atol=1e-8)
    _, tum_poses = read_tum(out / "poses_tum.txt")
    np.testing.assert_allclose(tum_poses, poses, atol=1e-7)

    stems = [p.stem for p in sorted((seq / "image_2").iterdir())]
    depth_files = sorted((out / "depth").iterdir())
    assert [p.stem for p in depth_files] == stems
    for path in depth_files:
        depth = np.load(path)
        assert depth.dtype == np.float32 and depth.shape == (NATIVE[1], NATIVE[0])  # input size, for eval depth
        assert np.all(np.isfinite(depth)) and depth.min() > 0
    pngs = sorted((out / "depth_png").iterdir())
    assert [p.stem for p in pngs] == stems and read_image(pngs[0]).shape == (NATIVE[1], NATIVE[0], 3)
    assert (out / "trajectory.png").stat().st_size > 1000

    meta = json.loads((out / "infer.json").read_text())
    assert meta["status"] == "complete" and meta["frames"] == 6 and meta["source_kind"] == "kitti"
    assert meta["focal_scale"] == pytest.approx(1.0)
    assert meta["intrinsics"]["fx"] == pytest.approx(FX) and meta["image_size"] == list(NATIVE)
    assert meta["ground_truth"].endswith("05.txt") and meta["frames_per_s"] > 0
    assert Path(meta["paths"]["depth"]) == out / "depth"


def test_streaming_equals_batch_on_an_image_folder(tmp_path, engine):
    images = panning_frames(7, seed=3)
    folder = write_folder(tmp_path / "frames", images)
    out = tmp_path / "out"
    summary = run_sequence(folder, engine, out, INTRINSICS, batch=3, depth_size="network", progress=False, backend="none")
    assert summary["pose_frame"] == "camera" and summary["T_cam0_camera"] is None and not summary["pose_refinement"]

    stepped, depths = stream(engine, parse_intrinsics(INTRINSICS, *NATIVE), images)
    batch_poses = read_poses(out / "poses.txt")
    np.testing.assert_allclose(batch_poses, stepped, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(stepped[0], np.eye(4))
    assert not np.allclose(stepped[-1], np.eye(4))  # random nets still move: the comparison is not vacuous
    for k, depth in enumerate(depths):
        assert depth.shape == (32, 64) and depth.dtype == np.float32
        np.testing.assert_allclose(np.load(out / "depth" / f"{k:06d}.npy"), depth, rtol=1e-5)
    # TUM times default to 10 Hz without times.txt
    times, _ = read_tum(out / "poses_tum.txt")
    np.testing.assert_allclose(times, np.arange(7) / 10.0)


def test_odometry_step_reset_and_trajectory(engine):
    images = panning_frames(3)
    vo = Odometry(engine, Camera(FX, FX, 63.5, 31.5, *NATIVE))
    first, depth = vo.step(images[0])
    np.testing.assert_array_equal(first, np.eye(4))
    assert depth.shape == (32, 64)
    second, _ = vo.step(images[1])
    assert len(vo.trajectory) == 2 and np.array_equal(vo.trajectory[1], second)
    vo.trajectory[1][:] = 0  # a copy: the odometry's state is untouched
    np.testing.assert_array_equal(vo.trajectory[1], second)
    vo.reset()
    assert vo.trajectory == []
    np.testing.assert_array_equal(vo.step(images[2])[0], np.eye(4))
    with pytest.raises(DataError, match="64x32 differs from the camera's 128x64"):
        vo.step(np.zeros((32, 64, 3), np.uint8))


def test_focal_normalisation_scales_depth_and_translation(engine):
    images = panning_frames(3)
    base, depth_base = stream(engine, Camera(FX, FX, 63.5, 31.5, *NATIVE), images)
    double, depth_double = stream(engine, Camera(2 * FX, FX, 63.5, 31.5, *NATIVE), images)
    for a, b in zip(depth_base, depth_double):
        np.testing.assert_allclose(b, 2 * a, rtol=1e-5)
    np.testing.assert_allclose(double[:, :3, 3], 2 * base[:, :3, 3], rtol=1e-5, atol=1e-12)
    np.testing.assert_allclose(double[:, :3, :3], base[:, :3, :3], atol=1e-12)


def test_calib_for_a_plain_folder_and_no_depth(tmp_path, checkpoint):
    seq = make_kitti_sequence(tmp_path / "kitti", count=3, gt=False)
    out = tmp_path / "out"
    summary = run_sequence(seq / "image_2", checkpoint, out, calib=seq / "calib.txt", depth=False, fps=5.0, progress=False)
    assert summary["pose_frame"] == "cam0" and summary["depth_size"] is None
    assert summary["pose_refinement"]  # the default, as in `undeepvo infer`: refinement needs no depth output
    assert not (out / "depth").exists() and not (out / "depth_png").exists()
    times, _ = read_tum(out / "poses_tum.txt")
    np.testing.assert_allclose(times, [0.0, 0.2, 0.4])


def test_rerun_into_the_same_folder_drops_stale_depth_maps(tmp_path, engine):
    folder = write_folder(tmp_path / "frames", panning_frames(4))
    out = tmp_path / "out"
    run_sequence(folder, engine, out, INTRINSICS, progress=False)
    run_sequence(folder, engine, out, INTRINSICS, max_frames=2, progress=False)
    assert sorted(p.name for p in (out / "depth").iterdir()) == ["000000.npy", "000001.npy"]
    assert len(read_poses(out / "poses.txt")) == 2


def test_camera_to_cam0_by_hand():
    # cam2 sits 6 cm left of cam0 and turns 90 degrees right on the spot at frame 1. cam0 is 6 cm
    # along cam2's x axis, which now points to -z: so cam0 ends at z = -0.06, and at x = -0.06 (where
    # cam2 stands) in cam0's own frame-0 coordinates.
    T_cam0_cam2 = np.eye(4)
    T_cam0_cam2[0, 3] = CAM2_X
    turn = np.eye(4)
    turn[:3, :3] = [[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]]  # Ry(+90 deg): forward becomes +x
    cam0 = camera_to_cam0(np.stack([np.eye(4), turn]), T_cam0_cam2)
    np.testing.assert_allclose(cam0[0], np.eye(4), atol=1e-15)
    np.testing.assert_allclose(cam0[1, :3, 3], [CAM2_X, 0.0, CAM2_X], atol=1e-15)
    np.testing.assert_allclose(cam0[1, :3, :3], turn[:3, :3], atol=1e-15)


def test_quaternions_round_trip_including_half_turns():
    from undeepvo.geometry.pose import euler_to_matrix

    rng = np.random.default_rng(1)
    angles = np.concatenate([rng.uniform(-np.pi, np.pi, (50, 3)), [[np.pi, 0, 0], [0, np.pi, 0], [0, 0, np.pi], [0, 0, 0]]])
    R = euler_to_matrix(torch.from_numpy(angles)).numpy()
    q = rotation_to_quaternion(R)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    assert np.all(q[:, 3] >= 0)
    np.testing.assert_allclose(quaternion_to_rotation(q), R, atol=1e-9)
    np.testing.assert_allclose(rotation_to_quaternion(np.eye(3)[None]), [[0, 0, 0, 1]], atol=1e-12)


# ---------------------------------------------------------------------------------------------
# Refusals: each names the file or argument at fault
# ---------------------------------------------------------------------------------------------


def test_refuses_fewer_than_two_images(tmp_path, engine):
    folder = write_folder(tmp_path / "one", panning_frames(1))
    with pytest.raises(DataError, match="at least two images") as info:
        run_sequence(folder, engine, tmp_path / "out", INTRINSICS, progress=False)
    assert str(folder) in str(info.value)
    with pytest.raises(DataError, match="single image"):
        run_sequence(folder / "000000.png", engine, tmp_path / "out", INTRINSICS, progress=False)
    with pytest.raises(ConfigError, match="--max-frames"):
        run_sequence(folder, engine, tmp_path / "out", INTRINSICS, max_frames=1, progress=False)


def test_refuses_images_of_different_sizes(tmp_path, engine):
    frames = panning_frames(3)
    frames[2] = panning_frames(1, size=(96, 64))[0]
    folder = write_folder(tmp_path / "mixed", frames)
    with pytest.raises(DataError) as info:
        run_sequence(folder, engine, tmp_path / "out", INTRINSICS, progress=False)
    message = str(info.value)
    assert "000002.png" in message and "96x64" in message and "128x64" in message
    assert not (tmp_path / "out").exists()  # refused before writing anything


def test_refuses_a_checkpoint_that_is_not_ours(tmp_path):
    folder = write_folder(tmp_path / "frames", panning_frames(2))
    random_bytes = tmp_path / "random.pt"
    random_bytes.write_bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    foreign = tmp_path / "foreign.pt"
    torch.save({"state_dict": {"w": torch.zeros(3)}}, foreign)
    for path, reason in ((random_bytes, "not a loadable"), (foreign, "marker"), (tmp_path / "missing.pt", "not found")):
        with pytest.raises(CheckpointError, match=reason) as info:
            run_sequence(folder, path, tmp_path / "out", INTRINSICS, progress=False)
        assert str(path) in str(info.value)


def test_refuses_a_checkpoint_whose_weights_do_not_match_its_config(tmp_path):
    from conftest import tiny_config

    from undeepvo.models import build_models
    from undeepvo.models.checkpoint import save_model_checkpoint

    depth_net, pose_net = build_models(tiny_config(width=0.125))
    path = save_model_checkpoint(tmp_path / "mismatch.pt", tiny_config(width=0.25), depth_net, pose_net,
                                 Camera(37.0, 37.0, 31.5, 15.5, 64, 32))  # fmt: skip
    folder = write_folder(tmp_path / "frames", panning_frames(2))
    with pytest.raises(CheckpointError, match="do not match") as info:
        run_sequence(folder, path, tmp_path / "out", INTRINSICS, progress=False)
    assert str(path) in str(info.value)


def test_refuses_missing_intrinsics(tmp_path, engine):
    folder = write_folder(tmp_path / "frames", panning_frames(2))
    with pytest.raises(ConfigError, match="--intrinsics.*--calib") as info:
        run_sequence(folder, engine, tmp_path / "out", progress=False)
    assert str(folder) in str(info.value)
    with pytest.raises(DataError, match="nope.txt"):
        run_sequence(folder, engine, tmp_path / "out", calib=tmp_path / "nope.txt", progress=False)
    with pytest.raises(ConfigError, match="not both"):
        run_sequence(folder, engine, tmp_path / "out", INTRINSICS, calib=tmp_path / "nope.txt", progress=False)


@pytest.mark.parametrize("text", ["700,700,300", "700,700,300,200,1", "a,b,c,d", "0,700,300,200", "700,-1,300,200", "nan,1,1,1", ""])
def test_refuses_malformed_intrinsics(text):
    with pytest.raises(ConfigError, match="--intrinsics") as info:
        parse_intrinsics(text, 128, 64)
    assert repr(text) in str(info.value)


def test_refuses_a_missing_kitti_camera_and_an_unrelated_out_folder(tmp_path, engine):
    seq = make_kitti_sequence(tmp_path / "kitti", count=2, gt=False)
    with pytest.raises(DataError, match="image_0.*image_2.*--camera"):
        open_source(seq, camera_index=0)
    out = tmp_path / "busy"
    (out / "depth").mkdir(parents=True)
    with pytest.raises(DataError, match="no infer.json"):
        run_sequence(seq, engine, out, progress=False)


def test_video_without_imageio_says_how_to_install_it(tmp_path, monkeypatch):
    video = tmp_path / "clip.mp4"
    video.write_bytes(b"\x00" * 64)
    monkeypatch.setitem(sys.modules, "imageio", None)  # import fails even where imageio is installed
    monkeypatch.setitem(sys.modules, "imageio.v3", None)
    with pytest.raises(DataError, match=r'pip install "undeepvo\[video\]"') as info:
        open_source(video)
    assert str(video) in str(info.value)


def test_video_frames_through_a_stand_in_imageio(tmp_path, monkeypatch, engine):
    # A stand-in with imageio's v3 API checks our side of the contract (grey frames, fps, max_frames)
    # without a codec; test_video.py decodes a real H.264 file.
    import types

    frames = [np.asarray(f) for f in panning_frames(5)]
    frames[1] = frames[1][..., 0]  # a grey frame is expanded to 3 channels
    v3 = types.SimpleNamespace(imiter=lambda path: iter(frames), immeta=lambda path: {"fps": 25.0})
    monkeypatch.setitem(sys.modules, "imageio", types.SimpleNamespace(v3=v3))
    monkeypatch.setitem(sys.modules, "imageio.v3", v3)
    video = tmp_path / "clip.mp4"
    video.write_bytes(b"\x00")
    source = open_source(video)
    assert source.kind == "video" and len(source) == 5 and source.size == NATIVE
    summary = run_sequence(source, engine, tmp_path / "out", INTRINSICS, max_frames=4, progress=False)
    assert summary["frames"] == 4 and "video" in summary["timestamps_from"]
    times, _ = read_tum(tmp_path / "out" / "poses_tum.txt")
    np.testing.assert_allclose(times, np.arange(4) / 25.0)
    assert sorted(p.stem for p in (tmp_path / "out" / "depth").iterdir()) == [f"{k:06d}" for k in range(4)]


# ---------------------------------------------------------------------------------------------
# Command line and real KITTI frames
# ---------------------------------------------------------------------------------------------


def test_cli_end_to_end(tmp_path, checkpoint, capsys):
    seq = make_kitti_sequence(tmp_path / "kitti", count=4)
    out = tmp_path / "out"
    args = ["infer", str(seq), "--checkpoint", str(checkpoint), "--out", str(out), "--batch", "3", "--device", "cpu", "--no-progress"]
    assert main(args) == 0
    assert "4 frames" in capsys.readouterr().out
    assert len(read_poses(out / "poses.txt")) == 4 and len(list((out / "depth").glob("*.npy"))) == 4

    folder = write_folder(tmp_path / "frames", panning_frames(2))
    bad = ["infer", str(folder), "--checkpoint", str(checkpoint), "--out", str(tmp_path / "o2"), "--intrinsics", "1,2,x,4"]
    assert main(bad) == 2
    assert "--intrinsics" in capsys.readouterr().err
    assert main(bad[:-2]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no intrinsics" in err  # one line, no traceback


def test_depth_maps_feed_eval_depth_directly(tmp_path, engine, capsys):
    from undeepvo.data.kitti import write_depth_png

    seq = make_kitti_sequence(tmp_path / "kitti", count=3, gt=False)
    (seq / "depth_2").mkdir()
    for k in range(3):
        write_depth_png(seq / "depth_2" / f"{k:06d}.png", np.full((NATIVE[1], NATIVE[0]), 8.0))
    run_sequence(seq, engine, tmp_path / "out", progress=False)
    assert main(["eval", "depth", "--gt", str(seq / "depth_2"), "--pred", str(tmp_path / "out" / "depth")]) == 0
    assert "3 images" in capsys.readouterr().out


def test_real_kitti_frames_at_full_size(tmp_path, engine):
    if not MONO01.exists():
        pytest.skip(f"shared KITTI data not found at {MONO01} (expected ../shared/data beside the checkout)")
    summary = run_sequence(MONO01 / "image_l", engine, tmp_path / "out", "718.856,718.856,607.1928,185.2157",
                           max_frames=3, progress=False)  # fmt: skip
    assert summary["image_size"] == [1241, 376] and summary["frames"] == 3
    assert np.load(tmp_path / "out" / "depth" / "000002.npy").shape == (376, 1241)
    assert isinstance(summary["focal_scale"], float) and summary["focal_scale"] == pytest.approx(718.856 * 64 / 1241 / 37.0)

