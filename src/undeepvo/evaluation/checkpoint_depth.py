"""Depth of a checkpoint scored on a folder of GT depth maps (``undeepvo eval depth --checkpoint``).

Images and intrinsics default to the KITTI layout around the GT folder: ``sequences/NN/depth_2``
pairs with ``sequences/NN/image_2`` and ``sequences/NN/calib.txt`` (row ``P2``). The calib may
also be a raw drive's ``calib_cam_to_cam.txt`` (row ``P_rect_02``). Each prediction is made at the
network size, metric for the image's camera, and brought to its GT's size.
"""

from __future__ import annotations

from pathlib import Path

from undeepvo.data.kitti import read_image
from undeepvo.errors import ConfigError, DataError
from undeepvo.evaluation.depth import evaluate_depth_predictions, load_depth_frames
from undeepvo.data.kitti_raw import read_camera_calib
from undeepvo.inference.engine import InferenceEngine, images_to_tensor


def evaluate_checkpoint_depth(checkpoint, gt_dir, images_dir=None, calib_path=None, camera_index=None, **options) -> dict:
    """Predict depth for every GT frame of ``gt_dir`` with ``checkpoint`` and score it.

    Args:
        images_dir: the images (default: ``image_N`` beside ``depth_N``). calib_path: KITTI
            ``calib.txt`` or raw ``calib_cam_to_cam.txt`` (default: ``calib.txt`` beside the GT folder).
        camera_index: the camera whose projection row gives the intrinsics (default: ``N`` of
            ``depth_N``, else 2). options: of
            :func:`~undeepvo.evaluation.depth.evaluate_depth_arrays` (crop, median scaling, caps).

    Returns the result of :func:`~undeepvo.evaluation.depth.evaluate_depth_arrays` plus
    ``"predictions"``: which checkpoint (and step) made them.
    """
    gt_dir = Path(gt_dir)
    if camera_index is None:
        camera_index = int(gt_dir.name.split("_")[-1]) if gt_dir.name.startswith("depth_") else 2
    cam_index = str(camera_index)
    images_dir = Path(images_dir) if images_dir else gt_dir.parent / f"image_{cam_index}"
    calib_path = Path(calib_path) if calib_path else gt_dir.parent / "calib.txt"
    if not images_dir.is_dir():
        raise ConfigError(f"{images_dir}: image folder not found (give --images)")
    if not calib_path.is_file():
        raise ConfigError(f"{calib_path}: calib file not found (give --calib)")
    gt_frames = load_depth_frames(gt_dir)
    engine = InferenceEngine.from_checkpoint(checkpoint)
    calib, _ = read_camera_calib(calib_path, int(cam_index))
    gts, preds = [], []
    for i, name in enumerate(gt_frames.names):
        matches = sorted(images_dir.glob(f"{name}.*"))
        if not matches:
            raise DataError(f"{images_dir}: no image for GT frame {name}")
        image = read_image(matches[0])
        camera = calib.camera(int(cam_index), image.shape[1], image.shape[0])
        preds.append(engine.sequence_depths(images_to_tensor([image], engine.size), camera)[0])
        gts.append(gt_frames[i])
    result = evaluate_depth_predictions(gts, preds, names=gt_frames.names, **options)
    result["predictions"] = f"computed from {checkpoint} (step {engine.checkpoint_step})"
    return result
