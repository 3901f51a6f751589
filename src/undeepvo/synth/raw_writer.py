"""Write a synthetic drive in the KITTI raw layout, with velodyne scans and exact depth.

Under ``out_dir`` (see :mod:`undeepvo.data.kitti_raw` for the layout)::

    DATE/calib_cam_to_cam.txt, DATE/calib_velo_to_cam.txt
    DATE/DATE_drive_NNNN_sync/image_00, image_01/data/*.png   grey cameras (cam0, cam1)
    DATE/DATE_drive_NNNN_sync/image_02, image_03/data/*.png   colour cameras (cam2, cam3)
    DATE/DATE_drive_NNNN_sync/image_0i/timestamps.txt
    DATE/DATE_drive_NNNN_sync/velodyne_points/data/*.bin      float32 x, y, z, reflectance (velodyne frame)
    DATE/DATE_drive_NNNN_sync/velodyne_points/timestamps{,_start,_end}.txt
    DATE/DATE_drive_NNNN_sync/proj_depth/groundtruth/image_02/*.png   exact z-depth of cam2 (metres x 256),
        where KITTI's annotated maps (data_depth_annotated) would be; dense here, semi-dense in KITTI
    splits/synth_NNNN/train_files.txt, test_files.txt         every frame, ``DATE/DRIVE FRAME l`` (train:
        all but the last)

The rig is the synthetic world's (:mod:`undeepvo.synth.writer`): rectified cameras with centres
``c_i`` on cam0's x axis, ``P_rect_0i = K [I | -c_i]``. The calibration is written so that KITTI's
whole chain is exercised: the physical cameras are turned by :data:`R_RECT_00` away from the rectified
frame (``R_rect_0i = R_RECT_00``, ``R_0i = I``, ``T_0i = -R_RECT_00^T c_i``, no distortion), and the
velodyne sits 0.27 m behind and 0.08 m above cam0, slightly rotated (:data:`T_RECT0_VELO`), so that
``calib_velo_to_cam.txt`` holds ``T_cam0_velo = R_RECT_00^T T_RECT0_VELO``, neither being the identity.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import torch

from undeepvo.config import DEFAULT_SIZE
from undeepvo.data.kitti import write_depth_png, write_image
from undeepvo.data.kitti_raw import (
    RawCameraCalib,
    frame_name,
    write_cam_to_cam,
    write_raw_timestamps,
    write_velo_to_cam,
    write_velodyne_bin,
)
from undeepvo.errors import ConfigError
from undeepvo.geometry.pose import euler_to_matrix
from undeepvo.synth.lidar import DEFAULT_AZIMUTH_STEPS, hdl64_pattern, scan, world_caster

DEFAULT_DATE = "2000_01_01"
EPOCH_S = 946_728_000.0  # 2000-01-01 12:00:00 UTC, the first frame's timestamp
SCAN_HALF_PERIOD_S = 0.05  # a 10 Hz spin: the scan starts 50 ms before the frame and ends 50 ms after
_DATE = re.compile(r"^\d{4}_\d{2}_\d{2}$")


def _rotation(rx_deg: float, ry_deg: float, rz_deg: float) -> np.ndarray:
    """``(3, 3)`` float64 ``Rz Ry Rx`` of angles in degrees (the package's Euler convention)."""
    angles = torch.tensor(np.radians([rx_deg, ry_deg, rz_deg]), dtype=torch.float64)
    return euler_to_matrix(angles).numpy()


#: Rectified cam0 <- unrectified cam0: a small turn, as in KITTI (about 0.5 deg there).
R_RECT_00 = _rotation(0.35, -0.25, 0.55)
#: Rectified cam0 <- velodyne: KITTI's axis swap (x forward, y left, z up -> x right, y down, z forward),
#: a small turn, and the sensor 0.27 m behind and 0.08 m above cam0.
T_RECT0_VELO = np.eye(4)
T_RECT0_VELO[:3, :3] = _rotation(0.3, 0.8, -0.4) @ np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
T_RECT0_VELO[:3, 3] = [0.01, -0.08, -0.27]


def drive_folder(date: str, drive: int) -> str:
    """``"DATE/DATE_drive_NNNN_sync"``."""
    return f"{date}/{date}_drive_{int(drive):04d}_sync"


def raw_calibration(camera, centres_x) -> tuple[dict, np.ndarray]:
    """``({i: RawCameraCalib}, T_cam0_velo (4, 4))`` of the synthetic rig (see the module docstring)."""
    from undeepvo.synth.writer import projection_matrices

    P = projection_matrices(camera)
    size = np.array([camera.width, camera.height], dtype=np.float64)
    cameras = {}
    for i, x in enumerate(centres_x):
        centre = np.array([x, 0.0, 0.0])
        cameras[i] = RawCameraCalib(index=i, S=size, K=camera.K, D=np.zeros(5), R=np.eye(3), T=-R_RECT_00.T @ centre,
                                    S_rect=size, R_rect=R_RECT_00, P_rect=P[f"P{i}"])
    R = np.eye(4)
    R[:3, :3] = R_RECT_00
    return cameras, np.linalg.inv(R) @ T_RECT0_VELO


def frame_views(T_world_cam0: np.ndarray) -> np.ndarray:
    """``(4, 4, 4)`` poses of cam0..cam3 for one frame: cam0 shifted along its own x axis by each centre."""
    from undeepvo.synth.writer import CAMERA_CENTRES_X

    views = np.repeat(np.asarray(T_world_cam0, dtype=np.float64)[None], 4, 0)
    views[:, :3, 3] += np.asarray(CAMERA_CENTRES_X)[:, None] * views[0, :3, 0]
    return views


def _grey(rgb: np.ndarray) -> np.ndarray:
    """ITU-R 601 luma of ``(..., 3)`` uint8, as PIL's ``convert("L")``."""
    weights = np.array([299, 587, 114], dtype=np.uint32)
    return ((rgb.astype(np.uint32) @ weights + 500) // 1000).astype(np.uint8)


def write_raw_drive(out_dir, *, frames: int = 20, size=DEFAULT_SIZE, seed: int = 0, sequence: str = "00",
                    date: str = DEFAULT_DATE, drive: int = 1, azimuth_steps: int = DEFAULT_AZIMUTH_STEPS,
                    lidar: bool = True, on_frame=None) -> dict:
    """Render one synthetic drive into the KITTI raw layout (module docstring).

    Args:
        out_dir: raw root (created if needed).
        frames: frames (>= 2), at 10 Hz. size: ``(width, height)``. seed, sequence: pick the world and
            route, as for :func:`~undeepvo.synth.writer.synthesize`.
        date, drive: names the folders (``DATE/DATE_drive_NNNN_sync``).
        azimuth_steps: lidar samples per turn and beam (64 beams).
        lidar: write velodyne scans (needs the world's ``cast_rays``).
        on_frame: optional callable ``(done, total)``.

    Returns:
        ``{"root", "drive", "drive_dir", "frames", "size", "split_dir", "points_per_scan"}``.
    """
    from undeepvo.synth.render import render_views, to_uint8
    from undeepvo.synth.world import FRAME_RATE_HZ, build_world
    from undeepvo.synth.writer import CAMERA_CENTRES_X, synth_camera

    if not _DATE.match(date):
        raise ConfigError(f"date must look like YYYY_MM_DD, got {date!r}")
    if not isinstance(frames, (int, np.integer)) or frames < 2:
        raise ConfigError(f"frames must be an integer >= 2, got {frames!r}")
    root = Path(out_dir)
    folder = drive_folder(date, drive)
    drive_dir = root / folder
    camera = synth_camera(*size)
    cameras, T_cam0_velo = raw_calibration(camera, CAMERA_CENTRES_X)
    (root / date).mkdir(parents=True, exist_ok=True)
    write_cam_to_cam(root / date / "calib_cam_to_cam.txt", cameras)
    write_velo_to_cam(root / date / "calib_velo_to_cam.txt", T_cam0_velo)

    world, route = build_world(seed, sequence, frames)
    times = EPOCH_S + np.arange(frames) / FRAME_RATE_HZ
    image_dirs = [drive_dir / f"image_0{i}" / "data" for i in range(4)]
    velo_dir = drive_dir / "velodyne_points" / "data"
    depth_dir = drive_dir / "proj_depth" / "groundtruth" / "image_02"
    for d in [*image_dirs, velo_dir, depth_dir]:
        d.mkdir(parents=True, exist_ok=True)
        for old in d.iterdir():  # a shorter rerun leaves no stale frames
            if old.suffix in (".png", ".bin"):
                old.unlink()
    for d in image_dirs:
        write_raw_timestamps(d.parent / "timestamps.txt", times)
    if lidar:
        for suffix, offset in (("", 0.0), ("_start", -SCAN_HALF_PERIOD_S), ("_end", SCAN_HALF_PERIOD_S)):
            write_raw_timestamps(velo_dir.parent / f"timestamps{suffix}.txt", times + offset)
    pattern = hdl64_pattern(azimuth_steps)
    points_per_scan = []
    for k in range(frames):
        T0, time = route.T_world_cam0[k], k / FRAME_RATE_HZ  # the moving vehicles are where they are at time
        rgb, depth = render_views(world, frame_views(T0), camera, time=time)
        images = to_uint8(rgb)
        name = f"{frame_name(k)}.png"
        for i in range(4):
            write_image(image_dirs[i] / name, _grey(images[i]) if i < 2 else images[i], compress_level=1)
        write_depth_png(depth_dir / name, depth[2].numpy(), compress_level=1)
        if lidar:
            points = scan(world_caster(world, time), T0 @ T_RECT0_VELO, pattern)
            write_velodyne_bin(velo_dir / f"{frame_name(k)}.bin", points)
            points_per_scan.append(len(points))
        if on_frame:
            on_frame(k + 1, frames)

    split_dir = root / "splits" / f"synth_{int(drive):04d}"
    split_dir.mkdir(parents=True, exist_ok=True)
    lines = [f"{folder} {k} l" for k in range(frames)]
    (split_dir / "test_files.txt").write_text("\n".join(lines) + "\n")
    (split_dir / "train_files.txt").write_text("\n".join(lines[:-1]) + "\n")
    return {"root": str(root), "drive": folder, "drive_dir": str(drive_dir), "frames": int(frames),
            "size": [int(size[0]), int(size[1])], "split_dir": str(split_dir),
            "points_per_scan": float(np.mean(points_per_scan)) if points_per_scan else 0.0}
