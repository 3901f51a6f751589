"""Video in and out: a real H.264 file through ``undeepvo infer``, and ``--video`` frames of
image | depth | top view at the input's rate (imageio + imageio-ffmpeg, the ``[video]`` extra)."""

from __future__ import annotations

import sys

import numpy as np
import pytest

# The tiny networks and synthetic sequences of the infer tests (fixtures are found by name).
from test_infer import (  # noqa: F401  (checkpoint, engine: fixtures, found by name)
    INTRINSICS,
    NATIVE,
    checkpoint,
    engine,
    make_kitti_sequence,
    panning_frames,
    write_folder,
)

from undeepvo.cli import main
from undeepvo.data.kitti import read_poses
from undeepvo.errors import ConfigError
from undeepvo.evaluation.odometry import rotation_angle
from undeepvo.inference.io import open_source, read_tum
from undeepvo.inference.odometry import run_sequence
from undeepvo.inference.plots import (
    ESTIMATE_RGB,
    REFERENCE_RGB,
    TopViewFrame,
    depth_colors,
    depth_strip,
    draw_top_view,
    scale_bar_m,
)
from undeepvo.inference.video import compose_frame, frame_rate, read_video_info

iio = pytest.importorskip("imageio.v3", reason='video tests need the [video] extra: pip install "undeepvo[video]"')
pytest.importorskip("imageio_ffmpeg", reason='video tests need the [video] extra: pip install "undeepvo[video]"')


def relative_motions(poses: np.ndarray) -> np.ndarray:
    return np.linalg.inv(poses[:-1]) @ poses[1:]


def motion_difference(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-pair translation (m) and rotation (deg) differences of two trajectories' frame-to-frame motions."""
    error = np.linalg.inv(relative_motions(a)) @ relative_motions(b)
    return np.linalg.norm(error[:, :3, 3], axis=1), np.degrees(rotation_angle(error[:, :3, :3]))


def color_count(image: np.ndarray, rgb, tolerance: int = 40) -> int:
    return int((np.abs(image.astype(int) - np.array(rgb)).max(axis=2) < tolerance).sum())


# ---------------------------------------------------------------------------------------------
# Video in
# ---------------------------------------------------------------------------------------------


def test_h264_video_gives_the_poses_of_its_frames_within_the_codec_error(tmp_path, engine):  # noqa: F811
    frames = panning_frames(12)
    clip = tmp_path / "clip.mp4"
    iio.imwrite(clip, np.stack(frames), fps=10, codec="libx264")  # imageio's own writer: a typical user file
    assert iio.immeta(clip)["codec"] == "h264"
    decoded = np.stack(list(iio.imiter(clip)))
    assert decoded.shape == (12, NATIVE[1], NATIVE[0], 3)
    codec_error = np.abs(decoded.astype(float) - np.stack(frames)).mean()
    assert 0 < codec_error < 25  # lossy (4:2:0 chroma, 4 px colour blocks), but the same pictures

    source = open_source(clip)
    assert source.kind == "video" and len(source) == 12 and source.size == NATIVE and source.fps == 10.0
    # The network path alone (backend="none"): refinement fits the pixels, so it would pass the codec's
    # noise into the poses, and this test is about reading the video, not about refinement.
    from_video = run_sequence(clip, engine, tmp_path / "video", INTRINSICS, progress=False, backend="none")
    assert from_video["frames"] == 12 and "video" in from_video["timestamps_from"]
    np.testing.assert_allclose(read_tum(tmp_path / "video" / "poses_tum.txt")[0], np.arange(12) / 10.0)
    video_poses = read_poses(tmp_path / "video" / "poses.txt")

    # 1. The reading path adds nothing: the decoded frames, saved as PNGs, give the same poses.
    decoded_folder = write_folder(tmp_path / "decoded", list(decoded))
    run_sequence(decoded_folder, engine, tmp_path / "dec", INTRINSICS, progress=False, backend="none")
    np.testing.assert_allclose(video_poses, read_poses(tmp_path / "dec" / "poses.txt"), atol=1e-9)

    # 2. Against the original frames only the codec's error remains: under 1% of a step, and
    #    well below what another order of the same frames (reversed) changes (so the comparison
    #    can tell frames apart, even with these random networks).
    run_sequence(write_folder(tmp_path / "png", frames), engine, tmp_path / "png_out", INTRINSICS, progress=False, backend="none")
    run_sequence(write_folder(tmp_path / "rev", frames[::-1]), engine, tmp_path / "rev_out", INTRINSICS, progress=False, backend="none")
    png_poses = read_poses(tmp_path / "png_out" / "poses.txt")
    reversed_poses = read_poses(tmp_path / "rev_out" / "poses.txt")
    codec_t, codec_r = motion_difference(png_poses, video_poses)
    other_t, other_r = motion_difference(png_poses, reversed_poses)
    step = np.linalg.norm(relative_motions(png_poses)[:, :3, 3], axis=1).mean()
    assert codec_t.max() < 0.01 * step and codec_r.max() < 0.01
    assert codec_t.mean() < 0.5 * other_t.mean() and codec_r.mean() < 0.5 * other_r.mean()


# ---------------------------------------------------------------------------------------------
# Video out
# ---------------------------------------------------------------------------------------------


def test_video_out_has_every_frame_at_the_input_rate_with_three_panels(tmp_path, engine):  # noqa: F811
    seq = make_kitti_sequence(tmp_path / "kitti", count=10)  # times.txt steps 0.1037 s; GT beside it
    summary = run_sequence(seq, engine, tmp_path / "out", video=tmp_path / "out" / "video.mp4", progress=False)
    width, height = NATIVE
    info = read_video_info(tmp_path / "out" / "video.mp4")
    assert info["codec"] == "h264" and info["frames"] == 10
    assert (info["width"], info["height"]) == (2 * width + height, height)
    assert info["fps"] == pytest.approx(1 / 0.1037, rel=1e-3)
    assert summary["video"]["frames"] == 10 and summary["video"]["bytes"] > 0
    assert summary["video"]["duration_s"] == pytest.approx(10 * 0.1037, rel=1e-3)
    assert summary["paths"]["video"] == str(tmp_path / "out" / "video.mp4")

    decoded = np.stack(list(iio.imiter(tmp_path / "out" / "video.mp4")))
    images = panning_frames(10)
    for k in (0, 9):
        frame = decoded[k].astype(int)
        assert np.abs(frame[:, :width] - images[k]).mean() < 25  # the input image, left
        depth = np.load(tmp_path / "out" / "depth" / f"{k:06d}.npy")
        assert np.abs(frame[:, width : 2 * width] - depth_colors(depth)).mean() < 25  # its depth, middle
    first_view, last_view = decoded[0][:, 2 * width :], decoded[-1][:, 2 * width :]
    assert color_count(last_view, (255, 255, 255), 20) > 0.5 * height * height  # a white top view, right
    assert color_count(last_view, REFERENCE_RGB) > 0  # the GT drawn in red
    # the trajectory grows: the estimate's blue line is longer in the last frame than in the first
    assert color_count(last_view, ESTIMATE_RGB) > color_count(first_view, ESTIMATE_RGB)


def test_cli_video_without_depth_maps_still_shows_depth(tmp_path, checkpoint, capsys):  # noqa: F811
    folder = write_folder(tmp_path / "frames", panning_frames(4))
    out, video = tmp_path / "out", tmp_path / "clips" / "run.mp4"
    args = ["infer", str(folder), "--checkpoint", str(checkpoint), "--out", str(out), "--intrinsics", INTRINSICS,
            "--no-depth", "--video", str(video), "--fps", "25", "--no-progress"]
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert "video: 4 frames, 320x64 at 25 frames/s" in printed
    assert not (out / "depth").exists()
    middle = np.stack(list(iio.imiter(video)))[0][:, NATIVE[0] : 2 * NATIVE[0]]
    assert middle.mean() > 5  # colour-mapped depth, not the black panel of a frame without depth
    assert read_video_info(video)["fps"] == pytest.approx(25.0)


def test_video_out_needs_imageio_ffmpeg_and_says_how_to_install_it(tmp_path, engine, monkeypatch):  # noqa: F811
    folder = write_folder(tmp_path / "frames", panning_frames(3))
    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)
    with pytest.raises(ConfigError, match=r'pip install "undeepvo\[video\]"'):
        run_sequence(folder, engine, tmp_path / "out", INTRINSICS, video=tmp_path / "v.mp4", progress=False)
    assert not (tmp_path / "out").exists()  # refused before anything was written


# ---------------------------------------------------------------------------------------------
# The pictures
# ---------------------------------------------------------------------------------------------


def test_depth_colours_are_on_one_fixed_scale():
    near_far = depth_colors(np.array([[1.0, 5.0, 80.0, 0.0]]))[0]
    assert near_far[0].sum() > near_far[1].sum() > near_far[2].sum()  # near is bright
    assert near_far[3].tolist() == [0, 0, 0]  # no depth is black
    # the same distance has the same colour whatever else is in the frame (no per-frame scale)
    assert depth_colors(np.array([[5.0, 2.0]]))[0, 0].tolist() == depth_colors(np.array([[5.0, 60.0]]))[0, 0].tolist()
    strip = depth_strip(np.full((4, 6), 5.0), gt=np.zeros((8, 12)), image=np.zeros((8, 12, 3), np.uint8))
    assert strip.shape == (12, 6, 3) and strip[8:].max() == 0  # image, prediction, then the (empty) GT


def test_top_view_marks_the_current_position_and_its_window_only_grows():
    window = TopViewFrame(x_min=0.0, z_min=0.0, extent=10.0)
    view = draw_top_view(np.array([[0.0, 0.0], [5.0, 5.0]]), 101, window)
    assert view.shape == (101, 101, 3)
    assert view[50, 50].tolist() == [0, 0, 0]  # the marker at (5, 5) m: the centre of the picture
    assert view[2, 98].tolist() == [255, 255, 255]
    assert window.grown(np.array([5.0, 5.0])) is window
    bigger = window.grown(np.array([30.0, -4.0]))
    assert bigger.holds(np.array([[30.0, -4.0], [0.0, 0.0], [10.0, 10.0]])) and bigger.extent > 30


def test_scale_bar_is_a_round_length_under_a_quarter_of_the_view():
    assert [scale_bar_m(e) for e in (4.0, 10.0, 33.0, 150.0, 900.0)] == [1.0, 2.0, 5.0, 20.0, 200.0]


def test_compose_frame_pads_to_even_sides_and_frame_rate_from_timestamps():
    frame = compose_frame(np.zeros((7, 5, 3), np.uint8), None, np.full((7, 7, 3), 255, np.uint8))
    assert frame.shape == (8, 18, 3) and frame[:7, 10:17].min() == 255
    assert frame_rate(np.arange(20) / 10.0) == 10.0
    assert frame_rate(np.array([0.0, 0.1, 0.2, 0.5, 0.6])) == pytest.approx(10.0)  # a dropped frame
    assert frame_rate(np.zeros(1)) == 10.0
