"""A synthetic 64-beam spinning lidar like KITTI's Velodyne HDL-64E, cast into the synthetic world.

Scan pattern (:class:`ScanPattern`): 64 beams in two blocks like the HDL-64E's, the upper 32 from
+2.0 deg down to -8.33 deg (1/3 deg apart) and the lower 32 from -8.83 deg to -24.8 deg (about 1/2 deg
apart), each sampled at ``azimuth_steps`` angles over a full turn (2,000 by default: 0.18 deg, the
HDL-64E's step at 10 Hz).

Frames: the velodyne frame has x forward, y left, z up (metres), as KITTI's scans. Points are written
as float32 ``x, y, z, reflectance`` (KITTI's ``.bin``). The scan is an ideal one: every ray is cast at
the camera's frame time from the sensor's pose at that time (KITTI's own scans are not motion
compensated; their camera is triggered when the lidar faces forward, so the part in view is close to
this). Reflectance is not physical: ``exp(-range / 60 m)``, only so the column carries a value.

The caster is passed in (``cast(origins (n, 3), directions (n, 3)) -> (n,) distances``, +inf on a
miss), so the geometry here is testable on an analytic scene; :func:`world_caster` binds the
synthetic world's ``cast_rays``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

UPPER_BLOCK_DEG = (2.0, -8.33)
LOWER_BLOCK_DEG = (-8.83, -24.8)
BEAMS_PER_BLOCK = 32
DEFAULT_AZIMUTH_STEPS = 2000
MAX_RANGE_M = 120.0  # the HDL-64E's rated range
MIN_RANGE_M = 0.9  # closer returns are dropped (the sensor's blind zone, and the car itself)
REFLECTANCE_RANGE_M = 60.0


@dataclass(frozen=True)
class ScanPattern:
    """Beam elevations ``(64,)`` degrees (top first) and ``azimuth_steps`` over 360 deg."""

    elevations_deg: np.ndarray
    azimuth_steps: int = DEFAULT_AZIMUTH_STEPS

    @property
    def directions(self) -> np.ndarray:
        """``(beams * azimuth_steps, 3)`` unit ray directions in the velodyne frame, beam-major."""
        elevation = np.radians(self.elevations_deg)[:, None]
        # Azimuth 0 is straight ahead (+x), increasing towards +y (left), like the sensor's spin.
        azimuth = (2.0 * np.pi / self.azimuth_steps) * np.arange(self.azimuth_steps)[None, :]
        cos_e = np.cos(elevation)
        d = np.stack(np.broadcast_arrays(cos_e * np.cos(azimuth), cos_e * np.sin(azimuth), np.sin(elevation)), -1)
        return d.reshape(-1, 3)


def hdl64_pattern(azimuth_steps: int = DEFAULT_AZIMUTH_STEPS) -> ScanPattern:
    """The HDL-64E-like pattern of the module docstring."""
    if azimuth_steps < 4:
        raise ValueError(f"azimuth_steps must be >= 4, got {azimuth_steps}")
    elevations = np.concatenate([np.linspace(*UPPER_BLOCK_DEG, BEAMS_PER_BLOCK),
                                 np.linspace(*LOWER_BLOCK_DEG, BEAMS_PER_BLOCK)])
    return ScanPattern(elevations, int(azimuth_steps))


def scan(cast, T_world_velo: np.ndarray, pattern: ScanPattern, max_range: float = MAX_RANGE_M,
         min_range: float = MIN_RANGE_M) -> np.ndarray:
    """One scan: every beam of ``pattern`` cast from the sensor's pose.

    Args:
        cast: ``cast(origins (n, 3), directions (n, 3)) -> (n,)`` distances along unit directions in the
            world frame, +inf where nothing is hit.
        T_world_velo: ``(4, 4)`` sensor pose in the world.
        pattern: beam layout.
        max_range, min_range: returns outside ``[min_range, max_range]`` are dropped.

    Returns:
        ``(N, 4)`` float32 ``x, y, z, reflectance`` in the velodyne frame (beam-major order).
    """
    T = np.asarray(T_world_velo, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"T_world_velo must be (4, 4), got {T.shape}")
    directions = pattern.directions
    world_dirs = directions @ T[:3, :3].T
    origins = np.broadcast_to(T[:3, 3], world_dirs.shape)
    distance = np.asarray(cast(np.ascontiguousarray(origins), world_dirs), dtype=np.float64).reshape(-1)
    if distance.shape != (len(directions),):
        raise ValueError(f"cast returned {distance.shape} distances for {len(directions)} rays")
    hit = np.isfinite(distance) & (distance >= min_range) & (distance <= max_range)
    points = directions[hit] * distance[hit, None]
    reflectance = np.exp(-distance[hit] / REFLECTANCE_RANGE_M)
    return np.concatenate([points, reflectance[:, None]], 1).astype(np.float32)


def world_caster(world, time: float):
    """``cast`` for :func:`scan`: the synthetic world's ray caster at ``time`` (seconds), which sees the
    moving vehicles where the images of that frame show them."""
    from undeepvo.synth.render import cast_rays

    return lambda origins, directions: cast_rays(world, origins, directions, time)
