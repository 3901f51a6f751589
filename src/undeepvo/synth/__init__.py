"""A synthetic stereo driving world written in the KITTI odometry layout, with exact ground truth.

KITTI itself cannot be downloaded here, so training, tests and the demo run on this world:

* :mod:`undeepvo.synth.route`: the drive, planned like KITTI moves: city blocks with 90-degree
  corners and red lights, suburban bends and S-curves, highway stretches, lane changes, a speed
  profile with stops and smooth accelerations, and the camera riding the terrain.
* :mod:`undeepvo.synth.world`: the scene built around the route: roads and side streets,
  buildings, walls, trees, poles and parked cars lining them (oriented along curved roads),
  rolling terrain (:mod:`~undeepvo.synth.terrain`), and in every other sequence moving traffic
  (:mod:`~undeepvo.synth.traffic`).
* :mod:`undeepvo.synth.render`: a vectorised ray caster giving exact z-depth, a mask of moving
  objects, and textures attached to surfaces, band-limited by the pixel footprint and lit by a
  fixed Lambertian sun, so brightness constancy holds between views; :func:`cast_rays` for any
  rays (a lidar).
* :mod:`undeepvo.synth.writer`: :func:`synthesize`, which writes images, depth, moving-object
  masks, calibration, timestamps, poses and a ``synth.json`` manifest.

The dataset defaults below are plain constants; everything else is imported on first use, so
that ``import undeepvo.synth`` (e.g. by the CLI's argument parser) does not pull in torch.
"""

import importlib

from undeepvo.config import DEFAULT_SIZE  # noqa: F401  (re-exported: the world's image size is the network's)

DEFAULT_TRAIN_SEQUENCES = ("00", "01", "02", "03", "04", "05", "06", "07", "08")
DEFAULT_TEST_SEQUENCES = ("09", "10")  # held out, like KITTI's odometry evaluation sequences
DEFAULT_FRAMES = 200  # per sequence, at 10 Hz

_LAZY = {
    "cast_rays": "render",
    "render_frame": "render",
    "render_stereo": "render",
    "render_views": "render",
    "render_views_with_mask": "render",
    "stereo_poses": "render",
    "CAMERA_HEIGHT_M": "world",
    "FRAME_RATE_HZ": "world",
    "Route": "world",
    "World": "world",
    "build_route": "world",
    "build_world": "world",
    "has_traffic": "world",
    "PROFILES": "route",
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
