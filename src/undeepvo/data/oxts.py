"""Ground-truth camera trajectories of KITTI raw drives, from their oxts GPS/IMU files.

Layout (see :mod:`undeepvo.data.kitti_raw`)::

    root/DATE/calib_imu_to_velo.txt                          R, T: IMU -> velodyne
    root/DATE/DATE_drive_NNNN_sync/oxts/data/0000000000.txt  one line of 30 numbers a frame
    root/DATE/DATE_drive_NNNN_sync/oxts/dataformat.txt       what the 30 numbers are (:data:`OXTS_FIELDS`)

The chain is the official devkit's (``convertOxtsToPose.m``) as pykitti implements it:

1. IMU pose in a local East-North-Up world: a Mercator projection whose scale
   ``cos(lat0)`` comes from the first frame's latitude, ``tx = s r lon``, ``ty = s r ln tan(pi/4 + lat/2)``
   (angles in radians, ``r`` = 6378137 m), ``tz = alt``; rotation ``Rz(yaw) Ry(pitch) Rx(roll)``;
   the first frame's position is the origin. The IMU frame is x forward, y left, z up.
2. ``T_cam_imu = T_cam_rect0 @ R_rect_00 @ T_cam0_velo @ T_velo_imu``, where ``T_cam_rect0`` is the
   translation ``(P_rect_0i[0, 3] / P_rect_0i[0, 0], 0, 0)`` of the rectified camera ``i`` from
   rectified cam0 (pykitti's ``T_camN_velo``; the exact offset ``inv(K) @ P_rect_0i[:, 3]`` also has
   y and z parts, a few millimetres on the 2011 rigs, which pykitti and the devkit leave out).
3. ``poses[k] = inv(T_w_cam(0)) @ T_w_cam(k)`` with ``T_w_cam = T_w_imu @ inv(T_cam_imu)``: the
   trajectory of the rectified camera in its first frame's coordinates (x right, y down, z forward),
   as in a KITTI odometry pose file. Any choice of world (the devkit makes frame 0's whole IMU pose
   the origin, pykitti only its position) cancels in this product.

So a right bend is a positive yaw about the camera's y axis (down): the forward axis z turns
towards +x. The oxts yaw (counter-clockwise from east) falls in a right bend.

Every reader raises :class:`~undeepvo.errors.DataError` naming the file (and the line) on bad input.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from undeepvo.data.kitti import _parse_floats, _read_lines, list_images, write_poses
from undeepvo.data.kitti_raw import RAW_CAMERAS, RawCalib, drive_name, read_raw_calib, read_velo_to_cam
from undeepvo.errors import DataError, where
from undeepvo.geometry.pose import euler_to_matrix

# The 30 numbers of an oxts line, in the order of dataformat.txt.
OXTS_FIELDS = (
    "lat", "lon", "alt", "roll", "pitch", "yaw",
    "vn", "ve", "vf", "vl", "vu",
    "ax", "ay", "az", "af", "al", "au",
    "wx", "wy", "wz", "wf", "wl", "wu",
    "pos_accuracy", "vel_accuracy", "navstat", "numsats", "posmode", "velmode", "orimode",
)
LAT, LON, ALT, ROLL, PITCH, YAW = range(6)
EARTH_RADIUS_M = 6378137.0  # the devkit's sphere (WGS84 equatorial radius)
CALIB_FILES = ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt", "calib_imu_to_velo.txt")


# ---------------------------------------------------------------------------------------------
# Reading
# ---------------------------------------------------------------------------------------------


def read_oxts_file(path) -> np.ndarray:
    """Read one oxts frame file (a single line of :data:`OXTS_FIELDS`).

    Returns:
        ``(30,)`` float64; latitude and longitude in degrees, angles in radians.
    """
    lines = [(lineno, line) for lineno, line in enumerate(_read_lines(path), 1) if line.strip()]
    if len(lines) != 1:
        raise DataError(f"{path}: expected one line of {len(OXTS_FIELDS)} numbers, found {len(lines)} lines")
    lineno, text = lines[0]
    values = _parse_floats(text, path, lineno, len(OXTS_FIELDS))
    if not (abs(values[LAT]) < 90.0 and abs(values[LON]) <= 180.0):
        raise DataError(f"{where(path, lineno)}: latitude {values[LAT]} / longitude {values[LON]} "
                        "out of range (degrees, |lat| < 90, |lon| <= 180)")
    return values


def oxts_files(drive_dir) -> list[Path]:
    """The sorted ``oxts/data/*.txt`` of a raw drive folder (raises if none)."""
    folder = Path(drive_dir) / "oxts" / "data"
    if not folder.is_dir():
        raise DataError(f"{folder}: oxts folder not found (the drive's GPS/IMU files, oxts/data/*.txt)")
    files = sorted(folder.glob("*.txt"))
    if not files:
        raise DataError(f"{folder}: no oxts files (*.txt)")
    return files


def read_oxts(drive_dir) -> np.ndarray:
    """Read every frame of a drive's ``oxts/data/*.txt``, in file-name order.

    Returns:
        ``(N, 30)`` float64, one row of :data:`OXTS_FIELDS` a frame.
    """
    return np.stack([read_oxts_file(path) for path in oxts_files(drive_dir)])


# ---------------------------------------------------------------------------------------------
# The chain: oxts -> IMU poses -> camera poses
# ---------------------------------------------------------------------------------------------


def _check_oxts(oxts) -> np.ndarray:
    oxts = np.asarray(oxts, dtype=np.float64)
    if oxts.ndim != 2 or oxts.shape[1] < 6 or len(oxts) == 0:
        raise ValueError(f"oxts must be (N, 30) (at least lat, lon, alt, roll, pitch, yaw) with N >= 1, "
                         f"got {oxts.shape}")
    return oxts


def mercator_positions(oxts, scale: float | None = None) -> np.ndarray:
    """Mercator positions of the oxts unit (the devkit's ``latlonToMercator`` plus altitude).

    Args:
        oxts: ``(N, 30)`` (only lat, lon, alt are used; ``(N, 6)`` works too).
        scale: the Mercator scale; default ``cos(lat0)`` of the first frame, as the devkit does,
            so that metres are true metres near the drive.

    Returns:
        ``(N, 3)`` float64 ``(east, north, up)`` metres (not shifted to the first frame).
    """
    oxts = _check_oxts(oxts)
    if scale is None:
        scale = np.cos(np.radians(oxts[0, LAT]))
    lat, lon = oxts[:, LAT], oxts[:, LON]
    # pykitti's order of operations: positions are ~1e6 m, so another order differs by ~1e-10 m.
    east = scale * lon * np.pi * EARTH_RADIUS_M / 180.0
    north = scale * EARTH_RADIUS_M * np.log(np.tan((90.0 + lat) * np.pi / 360.0))
    return np.stack([east, north, oxts[:, ALT]], axis=1)


def imu_poses(oxts) -> np.ndarray:
    """``T_w_imu`` of every frame: the world is East-North-Up with the first frame's position as its
    origin (pykitti's ``load_oxts_packets_and_poses``).

    Args:
        oxts: ``(N, 30)`` rows of :data:`OXTS_FIELDS`.

    Returns:
        ``(N, 4, 4)`` float64; IMU frame x forward, y left, z up.
    """
    oxts = _check_oxts(oxts)
    positions = mercator_positions(oxts)
    # euler_to_matrix's (rx, ry, rz) -> Rz Ry Rx is the devkit's Rz(yaw) Ry(pitch) Rx(roll).
    angles = torch.from_numpy(np.ascontiguousarray(oxts[:, [ROLL, PITCH, YAW]]))
    T_w_imu = np.tile(np.eye(4), (len(oxts), 1, 1))
    T_w_imu[:, :3, :3] = euler_to_matrix(angles).numpy()
    T_w_imu[:, :3, 3] = positions - positions[0]
    return T_w_imu


def imu_to_camera(calib: RawCalib, T_velo_imu: np.ndarray, cam: int = 2) -> np.ndarray:
    """``T_cam_imu`` ``(4, 4)``: IMU -> rectified camera ``cam`` (pykitti's ``T_camN_imu``).

    Args:
        calib: the date's calibration with its velodyne -> cam0 transform (:func:`read_raw_calib`).
        T_velo_imu: ``(4, 4)`` from ``calib_imu_to_velo.txt``.
        cam: 0..3; 2 is the left colour camera.
    """
    if cam not in RAW_CAMERAS:
        raise ValueError(f"cam must be one of {RAW_CAMERAS}, got {cam!r}")
    T_velo_imu = np.asarray(T_velo_imu, dtype=np.float64)
    if T_velo_imu.shape != (4, 4):
        raise ValueError(f"T_velo_imu must be (4, 4), got {T_velo_imu.shape}")
    camera = calib.camera(cam)
    camera.require("P_rect")
    T_cam_rect0 = np.eye(4)
    T_cam_rect0[0, 3] = camera.P_rect[0, 3] / camera.P_rect[0, 0]
    return T_cam_rect0 @ calib.T_rect0_velo() @ T_velo_imu


def camera_trajectory(T_w_imu: np.ndarray, T_cam_imu: np.ndarray) -> np.ndarray:
    """The camera's poses in its first frame's coordinates.

    Args:
        T_w_imu: ``(N, 4, 4)`` IMU poses in any fixed world.
        T_cam_imu: ``(4, 4)`` IMU -> camera.

    Returns:
        ``(N, 4, 4)`` ``T_cam0_camk`` (the first is the identity): a KITTI odometry trajectory.
    """
    T_w_imu = np.asarray(T_w_imu, dtype=np.float64)
    T_cam_imu = np.asarray(T_cam_imu, dtype=np.float64)
    if T_w_imu.ndim != 3 or T_w_imu.shape[1:] != (4, 4) or len(T_w_imu) == 0:
        raise ValueError(f"T_w_imu must be (N, 4, 4) with N >= 1, got {T_w_imu.shape}")
    if T_cam_imu.shape != (4, 4):
        raise ValueError(f"T_cam_imu must be (4, 4), got {T_cam_imu.shape}")
    T_w_cam = T_w_imu @ np.linalg.inv(T_cam_imu)
    poses = np.linalg.inv(T_w_cam[0]) @ T_w_cam
    poses[0] = np.eye(4)  # exactly, not to rounding (~1e-17): pose files start with the identity
    return poses


# ---------------------------------------------------------------------------------------------
# A whole drive
# ---------------------------------------------------------------------------------------------


def _check_calib_files(date_dir: Path) -> None:
    for name in CALIB_FILES:
        if not (date_dir / name).is_file():
            raise DataError(f"{date_dir / name}: calibration file not found (the oxts -> camera chain needs "
                            f"{', '.join(CALIB_FILES)} in {date_dir})")


def _check_frames(oxts: list[Path], images: list[Path]) -> None:
    """The oxts files and the images are the same frames (same count, same names)."""
    if [p.stem for p in oxts] == [p.stem for p in images]:
        return
    detail = f"{len(oxts)} oxts files, {len(images)} images"
    if len(oxts) == len(images):
        first = next(i for i, (a, b) in enumerate(zip(oxts, images)) if a.stem != b.stem)
        detail += f"; frame {first} is {oxts[first].name} and {images[first].name}"
    raise DataError(f"{oxts[0].parent} and {images[0].parent} hold different frames ({detail})")


def drive_ground_truth(raw_root, drive: str, cam: int = 2) -> np.ndarray:
    """The ground-truth trajectory of rectified camera ``cam`` of a raw drive, from its oxts.

    Args:
        raw_root: the KITTI raw root (holds the DATE folders).
        drive: ``"DATE_drive_NNNN_sync"`` or ``"DATE/DATE_drive_NNNN_sync"``.
        cam: 0..3 (2: left colour); its ``image_0{cam}/data`` must hold the oxts frames.

    Returns:
        ``(N, 4, 4)`` float64 ``T_cam0_camk``, first the identity (see the module docstring).

    Raises:
        DataError: the drive, its oxts folder or a calibration file is missing, an oxts file is
            malformed, or the oxts frames are not the images' frames.
    """
    if cam not in RAW_CAMERAS:
        raise ValueError(f"cam must be one of {RAW_CAMERAS}, got {cam!r}")
    folder = drive_name(drive)
    drive_dir = Path(raw_root) / folder
    if not drive_dir.is_dir():
        raise DataError(f"{drive_dir}: raw drive folder not found (a drive is DATE_drive_NNNN_sync or "
                        "DATE/DATE_drive_NNNN_sync under the raw root)")
    date_dir = drive_dir.parent
    _check_calib_files(date_dir)
    _check_frames(oxts_files(drive_dir), list_images(drive_dir / f"image_0{cam}" / "data"))
    oxts = read_oxts(drive_dir)
    T_velo_imu = read_velo_to_cam(date_dir / "calib_imu_to_velo.txt")  # the same R, T format
    return camera_trajectory(imu_poses(oxts), imu_to_camera(read_raw_calib(date_dir), T_velo_imu, cam))


def export_drive_ground_truth(raw_root, drive: str, out, cam: int = 2) -> np.ndarray:
    """Write :func:`drive_ground_truth` as a KITTI pose file (one 3x4 row a frame, atomically).

    Returns:
        The ``(N, 4, 4)`` poses written.
    """
    poses = drive_ground_truth(raw_root, drive, cam)
    write_poses(out, poses)
    return poses
