"""A synthetic stereo driving world written in the KITTI odometry layout, with exact ground truth.

KITTI itself cannot be downloaded here, so training, tests and the demo run on this world:

* :mod:`undeepvo.synth.world`: the procedural scene (Manhattan street grid, buildings, walls,
  parked cars, poles, trees, fixed sun and sky) and a car-like route through it.
* :mod:`undeepvo.synth.render`: a vectorised ray caster giving exact z-depth and textures that
  are attached to world-space surfaces, band-limited by the pixel footprint and lit by a fixed
  Lambertian sun, so brightness constancy holds between views.
* :mod:`undeepvo.synth.writer`: :func:`synthesize`, which writes images, depth, calibration,
  timestamps, poses and a ``synth.json`` manifest.

The dataset defaults below are plain constants; everything else is imported on first use, so
that ``import undeepvo.synth`` (e.g. by the CLI's argument parser) does not pull in torch.
"""

import importlib

DEFAULT_TRAIN_SEQUENCES = ("00", "01", "02", "03", "04", "05", "06", "07", "08")
DEFAULT_TEST_SEQUENCES = ("09", "10")  # held out, like KITTI's odometry evaluation sequences
DEFAULT_FRAMES = 200  # per sequence, at 10 Hz
DEFAULT_SIZE = (416, 128)  # (width, height)

_LAZY = {
    "render_frame": "render",
    "render_stereo": "render",
    "render_views": "render",
    "stereo_poses": "render",
    "CAMERA_HEIGHT_M": "world",
    "FRAME_RATE_HZ": "world",
    "Route": "world",
    "World": "world",
    "build_route": "world",
    "build_world": "world",
    "BASELINE_M": "writer",
    "LEFT_COLOUR_OFFSET_M": "writer",
    "MANIFEST_NAME": "writer",
    "projection_matrices": "writer",
    "read_manifest": "writer",
    "synth_camera": "writer",
    "synthesize": "writer",
}

__all__ = ["DEFAULT_FRAMES", "DEFAULT_SIZE", "DEFAULT_TEST_SEQUENCES", "DEFAULT_TRAIN_SEQUENCES", *_LAZY]


def __getattr__(name: str):
    if name in _LAZY:
        value = getattr(importlib.import_module(f"undeepvo.synth.{_LAZY[name]}"), name)
        globals()[name] = value  # later lookups skip this hook
        return value
    raise AttributeError(f"module 'undeepvo.synth' has no attribute {name!r}")


def __dir__():
    return sorted(__all__)
