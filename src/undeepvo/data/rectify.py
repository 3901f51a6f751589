"""Rectify a stereo rig of one's own into a KITTI odometry-layout sequence (``undeepvo prepare``).

The losses assume a rectified pair: the same intrinsics, parallel optical axes, and the right camera
on the left one's x axis, so that a point's match lies on the same image row. Unrectified frames and a
calibration (lens distortion ``D``, intrinsics ``K``, the right camera's pose ``R, T`` relative to the
left one) become such a pair with OpenCV's ``stereoRectify`` (the rectifying rotations ``R1, R2`` and
projections ``P1, P2``) and ``initUndistortRectifyMap`` + ``remap`` (the images).

Calibration sources (:func:`read_stereo_calibration`):

* KITTI raw ``calib_cam_to_cam.txt``: ``S_0i``, ``K_0i``, ``D_0i``, ``R_0i``, ``T_0i`` of the two
  cameras (each pose is cam0 -> camera i, so ``R = R_r R_l^T``, ``T = T_r - R T_l``);
* an OpenCV stereo YAML/XML (``cv::FileStorage``, as OpenCV's ``stereo_calib`` sample writes it):
  ``K1``/``M1``, ``D1``, ``K2``/``M2``, ``D2``, ``R``, ``T`` and optionally ``image_width`` /
  ``image_height`` (or ``image_size``). ``T`` must be in metres.

Conventions: ``x_right = R x_left + T`` (OpenCV's and KITTI's); the rectified left camera is the
sequence's cam0, so ``calib.txt`` holds ``P0 = P2 = P1_rect`` and ``P1 = P3 = P2_rect``, and the
baseline is ``-P2_rect[0, 3] / P2_rect[0, 0]``.

Needs ``opencv-python-headless`` (``pip install undeepvo[rectify]``), imported on first use.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from undeepvo.data.kitti import list_images, read_image, write_calib, write_image, write_times
from undeepvo.data.kitti_raw import read_cam_to_cam, read_raw_timestamps_ns
from undeepvo.errors import ConfigError, DataError

OPENCV_HINT = "pip install 'undeepvo[rectify]' (opencv-python-headless)"
MAX_BASELINE_M = 10.0  # a larger |T| is almost surely in millimetres
OPENCV_SUFFIXES = (".yaml", ".yml", ".xml")


def _cv2():
    try:
        import cv2
    except ImportError:
        raise ConfigError(f"rectification needs OpenCV: {OPENCV_HINT}") from None
    return cv2


@dataclass(frozen=True)
class StereoCalibration:
    """An unrectified stereo rig: ``K1, K2`` ``(3, 3)``, distortion ``D1, D2`` ``(n,)`` (OpenCV order),
    ``R`` ``(3, 3)`` and ``T`` ``(3,)`` metres with ``x_right = R x_left + T``, ``size`` (width, height)."""

    K1: np.ndarray
    D1: np.ndarray
    K2: np.ndarray
    D2: np.ndarray
    R: np.ndarray
    T: np.ndarray
    size: tuple[int, int]
    source: str = ""

    def __post_init__(self):
        for name, shape in (("K1", (3, 3)), ("K2", (3, 3)), ("R", (3, 3)), ("T", (3,))):
            if np.shape(getattr(self, name)) != shape:
                raise DataError(f"{self.source}: {name} must be {shape}, got {np.shape(getattr(self, name))}")
        if not np.allclose(self.R @ self.R.T, np.eye(3), atol=1e-4):
            raise DataError(f"{self.source}: R is not a rotation matrix")
        baseline = float(np.linalg.norm(self.T))
        if not 0 < baseline <= MAX_BASELINE_M:
            raise DataError(f"{self.source}: |T| = {baseline:g} is not a baseline in metres (0, {MAX_BASELINE_M:g}]; "
                            "millimetres must be converted")

    @property
    def baseline(self) -> float:
        """``|T|``, metres."""
        return float(np.linalg.norm(self.T))


def stereo_from_kitti(path, left: int = 0, right: int = 1) -> StereoCalibration:
    """The unrectified pair ``(left, right)`` of a KITTI raw ``calib_cam_to_cam.txt``."""
    cameras = read_cam_to_cam(path)
    for index in (left, right):
        if index not in cameras:
            raise DataError(f"{path}: no calibration for camera {index:02d}")
        cameras[index].require("S", "K", "D", "R", "T")
    a, b = cameras[left], cameras[right]
    if not np.allclose(a.S, b.S):
        raise DataError(f"{path}: cameras {left:02d} and {right:02d} have different image sizes (S_0i)")
    R = b.R @ a.R.T  # cam_left -> cam0 -> cam_right
    T = b.T - R @ a.T
    return StereoCalibration(a.K, a.D, b.K, b.D, R, T, (int(a.S[0]), int(a.S[1])), str(path))


def stereo_from_opencv(path) -> StereoCalibration:
    """An OpenCV stereo calibration file (YAML or XML); see the module docstring for the keys."""
    cv2 = _cv2()
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: calibration file not found")
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    if not storage.isOpened():
        raise DataError(f"{path}: not an OpenCV YAML/XML file")

    def matrix(*names):
        for name in names:
            node = storage.getNode(name)
            if not node.empty():
                value = node.mat()
                if value is None:
                    value = np.array([node.at(i).real() for i in range(node.size())]) if node.isSeq() else None
                if value is None:
                    raise DataError(f"{path}: key {name} is not a matrix")
                return np.asarray(value, dtype=np.float64)
        raise DataError(f"{path}: no {' / '.join(names)} entry")

    def size():
        w, h = storage.getNode("image_width"), storage.getNode("image_height")
        if not w.empty() and not h.empty():
            return int(w.real()), int(h.real())
        for name in ("image_size", "imageSize", "size"):
            node = storage.getNode(name)
            if not node.empty():
                values = node.mat() if node.isMap() else [node.at(i).real() for i in range(node.size())]
                values = np.asarray(values).reshape(-1)
                return int(values[0]), int(values[1])
        return None

    K1, D1 = matrix("K1", "M1", "cameraMatrix1"), matrix("D1", "distCoeffs1")
    K2, D2 = matrix("K2", "M2", "cameraMatrix2"), matrix("D2", "distCoeffs2")
    R, T = matrix("R"), matrix("T").reshape(-1)
    if R.size == 3:  # a Rodrigues vector
        R = cv2.Rodrigues(R.reshape(3, 1))[0]
    image_size = size()
    storage.release()
    return StereoCalibration(K1, D1.reshape(-1), K2, D2.reshape(-1), R, T, image_size or (0, 0), str(path))


def read_stereo_calibration(path, left: int = 0, right: int = 1) -> StereoCalibration:
    """A KITTI ``calib_cam_to_cam.txt`` (cameras ``left``, ``right``) or an OpenCV YAML/XML, by suffix."""
    path = Path(path)
    return stereo_from_opencv(path) if path.suffix.lower() in OPENCV_SUFFIXES else stereo_from_kitti(path, left, right)


@dataclass(frozen=True)
class Rectification:
    """The result of ``stereoRectify``: ``R1, R2`` ``(3, 3)``, ``P1, P2`` ``(3, 4)`` for images of ``size``."""

    calibration: StereoCalibration
    R1: np.ndarray
    R2: np.ndarray
    P1: np.ndarray
    P2: np.ndarray
    size: tuple[int, int]

    @property
    def baseline(self) -> float:
        """Metres between the rectified optical centres, from the projections: ``-P2[0, 3] / P2[0, 0]``."""
        return float(-self.P2[0, 3] / self.P2[0, 0])

    def kitti_projections(self) -> dict:
        """``calib.txt``'s ``{"P0".."P3"}``: the rectified left camera is cam0 and cam2, the right one cam1 and cam3."""
        return {"P0": self.P1, "P1": self.P2, "P2": self.P1, "P3": self.P2}

    def maps(self):
        """OpenCV remap tables ``((left_x, left_y), (right_x, right_y))``, float32 ``(H, W)`` each."""
        cv2 = _cv2()
        c = self.calibration
        left = cv2.initUndistortRectifyMap(c.K1, c.D1, self.R1, self.P1, self.size, cv2.CV_32FC1)
        right = cv2.initUndistortRectifyMap(c.K2, c.D2, self.R2, self.P2, self.size, cv2.CV_32FC1)
        return left, right


def compute_rectification(calibration: StereoCalibration, size: tuple[int, int] | None = None,
                          alpha: float = 0.0) -> Rectification:
    """Rectify a horizontal rig with ``cv2.stereoRectify`` (``CALIB_ZERO_DISPARITY``: equal principal points).

    Args:
        size: ``(width, height)`` of the rectified images (default: the input size).
        alpha: 0 keeps only valid pixels (zoomed in, like KITTI's rectified product), 1 keeps every
            input pixel (black borders).

    Raises:
        DataError: the rig is not horizontal (the right camera is not beside the left one after
            rectification).
    """
    cv2 = _cv2()
    c = calibration
    if c.size[0] <= 0 or c.size[1] <= 0:
        raise DataError(f"{c.source}: no image size in the calibration (give it, or rectify with the images' size)")
    if not 0.0 <= alpha <= 1.0:
        raise ConfigError(f"alpha must be in [0, 1], got {alpha}")
    out_size = tuple(int(v) for v in (size or c.size))
    right_centre = -c.R.T @ c.T  # in the left camera's frame
    if right_centre[0] <= abs(right_centre[1]):
        raise DataError(f"{c.source}: the right camera is not to the right of the left one (centre at "
                        f"{np.round(right_centre, 3).tolist()} m: a vertical or swapped rig); "
                        "give the cameras as (left, right)")
    R1, R2, P1, P2, *_ = cv2.stereoRectify(c.K1, c.D1, c.K2, c.D2, tuple(c.size), c.R, c.T.reshape(3, 1),
                                           flags=cv2.CALIB_ZERO_DISPARITY, alpha=alpha, newImageSize=out_size)
    if not (np.all(np.isfinite(P1)) and np.all(np.isfinite(P2)) and P2[0, 3] < 0):
        raise DataError(f"{c.source}: cv2.stereoRectify failed (projections {P2.tolist()})")
    return Rectification(c, R1, R2, P1, P2, out_size)


def remap_pair(rect: Rectification, left: np.ndarray, right: np.ndarray, maps=None) -> tuple[np.ndarray, np.ndarray]:
    """Rectify one pair of ``(H, W)`` or ``(H, W, 3)`` uint8 images (bilinear; outside the input: 0)."""
    cv2 = _cv2()
    for name, image in (("left", left), ("right", right)):
        if image.shape[1::-1] != tuple(rect.calibration.size):
            raise DataError(f"{name} image is {image.shape[1]}x{image.shape[0]}, the calibration's "
                            f"{rect.calibration.size[0]}x{rect.calibration.size[1]}")
    (lx, ly), (rx, ry) = maps or rect.maps()
    return (cv2.remap(left, lx, ly, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT),
            cv2.remap(right, rx, ry, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT))


def vertical_offsets(left: np.ndarray, right: np.ndarray, features: int = 3000, ratio: float = 0.75,
                     patch: int = 7, search: int = 3, min_score: float = 0.8) -> np.ndarray:
    """Signed vertical offsets ``v_left - v_right`` (pixels) of ORB matches that pass Lowe's ratio test.

    ORB keypoints sit on a pixel grid (coarser on its pyramid levels), and a median of such offsets
    is 0 or 1, not a sub-pixel figure. So each match is refined: the left keypoint's
    ``(2 patch + 1)^2`` patch is searched for by normalised cross-correlation within ``search`` pixels of
    the right keypoint, and the peak located to sub-pixel precision with a parabola per axis. Matches
    whose correlation peak is below ``min_score`` or on the search border are dropped.

    Args:
        left, right: ``(H, W)`` or ``(H, W, 3)`` uint8 of one size.
        features: ORB keypoints per image. ratio: best / second-best Hamming distance must be below it.

    Returns:
        ``(M,)`` float64; on a rectified pair ``median(|offsets|)`` is a fraction of a pixel.
    """
    cv2 = _cv2()
    grey = [im if im.ndim == 2 else cv2.cvtColor(im, cv2.COLOR_RGB2GRAY) for im in (left, right)]
    orb = cv2.ORB_create(nfeatures=features)
    (kp1, des1), (kp2, des2) = (orb.detectAndCompute(g, None) for g in grey)
    if des1 is None or des2 is None:
        return np.zeros(0)
    matches = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(des1, des2, k=2)
    good = [m[0] for m in matches if len(m) == 2 and m[0].distance < ratio * m[1].distance]
    lf, rf = (g.astype(np.float32) for g in grey)
    height, width = lf.shape
    margin = patch + search
    offsets = []
    for m in good:
        (u1, v1), (u2, v2) = (np.round(kp1[m.queryIdx].pt).astype(int), np.round(kp2[m.trainIdx].pt).astype(int))
        if not (margin <= min(u1, u2) and max(u1, u2) < width - margin and margin <= min(v1, v2)
                and max(v1, v2) < height - margin):
            continue
        template = lf[v1 - patch : v1 + patch + 1, u1 - patch : u1 + patch + 1]
        score = cv2.matchTemplate(rf[v2 - margin : v2 + margin + 1, u2 - margin : u2 + margin + 1], template,
                                  cv2.TM_CCOEFF_NORMED)
        j, i = np.unravel_index(int(np.argmax(score)), score.shape)
        if score[j, i] < min_score or not (0 < j < score.shape[0] - 1 and 0 < i < score.shape[1] - 1):
            continue
        offsets.append(v1 - (v2 - search + j + _parabola_peak(score[j - 1, i], score[j, i], score[j + 1, i])))
    return np.array(offsets, dtype=np.float64)


def _parabola_peak(before: float, peak: float, after: float) -> float:
    """Sub-sample position (in ``(-0.5, 0.5)``) of the maximum of a parabola through three samples."""
    curvature = before - 2.0 * peak + after
    return 0.0 if curvature >= 0 else 0.5 * (before - after) / curvature


def _frame_times(left_dir: Path, files: list[Path]) -> np.ndarray | None:
    """Seconds from the first frame, from a KITTI raw ``timestamps.txt`` beside or above the folder."""
    for path in (left_dir / "timestamps.txt", left_dir.parent / "timestamps.txt"):
        if path.is_file():
            stamps = read_raw_timestamps_ns(path)
            index = [int(p.stem) if p.stem.isdigit() else i for i, p in enumerate(files)]
            if max(index) >= len(stamps):
                raise DataError(f"{path}: {len(stamps)} timestamps, but frame {max(index)} is needed")
            return (stamps[index] - stamps[index[0]]) / 1e9
    return None


def prepare_sequence(left_dir, right_dir, calibration, out_root, sequence: str = "00", *, left: int = 0,
                     right: int = 1, size: tuple[int, int] | None = None, alpha: float = 0.0,
                     cameras: str = "auto", fps: float = 10.0, check_frames: int = 5, on_frame=None) -> dict:
    """Rectify two folders of unrectified frames into ``out_root/sequences/NN`` (KITTI odometry layout).

    Writes ``image_0`` / ``image_1`` (grey input) or ``image_2`` / ``image_3`` (colour input; ``cameras``
    ``"grey"`` or ``"colour"`` forces one), ``calib.txt`` (see the module docstring) and ``times.txt``
    (from a KITTI raw ``timestamps.txt`` beside the left folder, else ``1 / fps`` steps).

    Args:
        left_dir, right_dir: folders of images with the same file names.
        calibration: a :class:`StereoCalibration` or a path for :func:`read_stereo_calibration`.
        left, right: camera indices in a KITTI ``calib_cam_to_cam.txt`` (0, 1 grey; 2, 3 colour).
        size, alpha: see :func:`compute_rectification`.
        check_frames: measure the ORB vertical offsets before and after on this many evenly spread
            frames (0: skip).

    Returns:
        ``{"sequence_dir", "frames", "size", "baseline_m", "calib_baseline_m", "image_dirs",
        "vertical_offset_px": {"before", "after"} (medians of |v_l - v_r|, or None), "matches"}``.
    """
    if cameras not in ("auto", "grey", "colour"):
        raise ConfigError(f"cameras must be auto, grey or colour, got {cameras!r}")
    calib = (calibration if isinstance(calibration, StereoCalibration)
             else read_stereo_calibration(calibration, left, right))
    left_dir, right_dir = Path(left_dir), Path(right_dir)
    left_files, right_files = list_images(left_dir), list_images(right_dir)
    if [p.name for p in left_files] != [p.name for p in right_files]:
        missing = sorted({p.name for p in left_files} ^ {p.name for p in right_files})
        raise DataError(f"{right_dir}: file names differ from {left_dir} (first difference: {missing[:1] or 'order'})")
    first = read_image(left_files[0])
    if calib.size == (0, 0):
        calib = StereoCalibration(**{**calib.__dict__, "size": (first.shape[1], first.shape[0])})
    grey = cameras == "grey" or (cameras == "auto" and _is_grey(left_files[0]))
    rect = compute_rectification(calib, size, alpha)
    maps = rect.maps()
    seq_dir = Path(out_root) / "sequences" / sequence
    names = ("image_0", "image_1") if grey else ("image_2", "image_3")
    out_dirs = [seq_dir / n for n in names]
    for d in out_dirs:
        d.mkdir(parents=True, exist_ok=True)
    spread = np.linspace(0, len(left_files) - 1, min(max(check_frames, 0), len(left_files)))
    checked = set(spread.round().astype(int).tolist())
    before, after = [], []
    for k, (lp, rp) in enumerate(zip(left_files, right_files)):
        pair = read_image(lp, grayscale=grey), read_image(rp, grayscale=grey)
        rectified = remap_pair(rect, *pair, maps=maps)
        for d, image in zip(out_dirs, rectified):
            write_image(d / f"{k:06d}.png", image)
        if k in checked:
            before.append(vertical_offsets(*pair))
            after.append(vertical_offsets(*rectified))
        if on_frame:
            on_frame(k + 1, len(left_files))
    write_calib(seq_dir / "calib.txt", rect.kitti_projections())
    times = _frame_times(left_dir, left_files)
    write_times(seq_dir / "times.txt", times if times is not None else np.arange(len(left_files)) / fps)

    def median_abs(parts):
        values = np.concatenate(parts) if parts else np.zeros(0)
        return float(np.median(np.abs(values))) if values.size else None

    return {
        "sequence_dir": str(seq_dir),
        "frames": len(left_files),
        "size": list(rect.size),
        "baseline_m": rect.baseline,
        "calib_baseline_m": calib.baseline,
        "image_dirs": [str(d) for d in out_dirs],
        "vertical_offset_px": {"before": median_abs(before), "after": median_abs(after)},
        "matches": {"before": int(sum(len(b) for b in before)), "after": int(sum(len(a) for a in after))},
    }


def _is_grey(path: Path) -> bool:
    from PIL import Image

    with Image.open(path) as im:
        return im.mode in ("L", "I;16", "I", "1")
