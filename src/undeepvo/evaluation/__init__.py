"""KITTI-standard evaluation in plain numpy, separate from training.

* :mod:`~undeepvo.evaluation.odometry`: the KITTI devkit's relative error (t_rel %, r_rel
  deg/100 m, pooled over 100..800 m segments), ATE with none / SE(3) / Sim(3) alignment,
  frame-to-frame RPE and the 5-frame snippet ATE of SfMLearner.
* :mod:`~undeepvo.evaluation.depth`: Abs Rel, Sq Rel, RMSE, RMSE log, delta < 1.25^k.
* :mod:`~undeepvo.evaluation.report`: text tables and JSON; :mod:`~undeepvo.evaluation.plots`: PNGs.
"""

from undeepvo.evaluation.depth import (
    depth_errors,
    evaluate_depth_arrays,
    evaluate_depth_files,
    evaluate_depth_image,
    load_depth_frames,
)
from undeepvo.evaluation.odometry import (
    ate,
    evaluate_odometry,
    load_odometry_inputs,
    mean_relative_error,
    read_trajectory,
    relative_errors,
    rpe,
    snippet_ate,
    trajectory_distances,
    umeyama_alignment,
)
from undeepvo.evaluation.report import format_depth_table, format_odometry_table, write_json

__all__ = [
    "ate",
    "depth_errors",
    "evaluate_depth_arrays",
    "evaluate_depth_files",
    "evaluate_depth_image",
    "evaluate_odometry",
    "format_depth_table",
    "format_odometry_table",
    "load_depth_frames",
    "load_odometry_inputs",
    "mean_relative_error",
    "read_trajectory",
    "relative_errors",
    "rpe",
    "snippet_ate",
    "trajectory_distances",
    "umeyama_alignment",
    "write_json",
]
