"""Other vehicles that move: a car ahead, oncoming cars, and cross traffic at red lights.

Every vehicle follows a lane and has a precomputed trajectory on a time grid; at time ``t`` the
world asks :meth:`Traffic.primitives` for their boxes (linear interpolation between grid
points, wheels on the terrain). All of it is a pure function of ``t``, so depth and the
moving-object masks stay exact in every view of every frame.

* The car ahead drives the ego car's own path ``lead_s`` seconds ahead of it plus a gap, so it
  never collides with it and waits at the same red lights (the ego car stops that much earlier).
* Oncoming cars drive the opposite inner lane of the route's road (the ego car only ever moves
  right of its lane, never into theirs), slowing for curves; they meet the ego car at random times.
* Cross traffic drives through a junction while the ego car waits at its red light.

Vehicles that would come within a car of the ego car or of each other at any frame are
dropped, so none ever pass through another.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from undeepvo.synth.primitives import CarShape, Collector, Primitives, add_car, box_corners, car_shape
from undeepvo.synth.route import FRAME_RATE_HZ, RoutePlan
from undeepvo.synth.terrain import Terrain

TRAFFIC_DT_S = 0.05
EGO_LENGTH_M, EGO_WIDTH_M = 4.6, 1.8
EGO_CENTRE_BEHIND_CAMERA_M = 1.2  # the camera sits on the roof, ahead of the car's centre


@dataclass(frozen=True)
class Vehicle:
    """One moving car: its shape and its trajectory on the grid ``t0 + k * TRAFFIC_DT_S``.

    Attributes:
        xy: ``(T, 2)`` centre positions. heading: ``(T,)`` unwrapped yaw. present: ``(T,)`` bool
        (the car exists in the world only where both neighbouring grid points are present).
    """

    shape: CarShape
    t0: float
    xy: np.ndarray
    heading: np.ndarray
    present: np.ndarray
    kind: str

    def state(self, t: float):
        """``(xy (2,), heading)`` at time ``t``, or None if the car is not there then."""
        u = (t - self.t0) / TRAFFIC_DT_S
        k = int(np.floor(u))
        if k < 0 or k + 1 >= len(self.xy) or not (self.present[k] and self.present[k + 1]):
            return None
        w = u - k
        return (1 - w) * self.xy[k] + w * self.xy[k + 1], (1 - w) * self.heading[k] + w * self.heading[k + 1]


@dataclass(frozen=True, eq=False)
class Traffic:
    """All moving vehicles of a world."""

    vehicles: tuple

    @classmethod
    def none(cls) -> "Traffic":
        return cls(())

    def __len__(self) -> int:
        return len(self.vehicles)

    def states(self, t: float) -> list:
        """``[(vehicle, xy, heading)]`` of the vehicles present at time ``t``."""
        out = []
        for v in self.vehicles:
            s = v.state(t)
            if s is not None:
                out.append((v, *s))
        return out

    def primitives(self, t: float, terrain: Terrain) -> Primitives:
        """Boxes of every vehicle present at time ``t`` (seconds), wheels on the terrain."""
        states = self.states(t)
        if not states:
            return Primitives.empty()
        c = Collector()
        for vehicle, xy, heading in states:
            corners = box_corners(xy, heading, vehicle.shape.length / 2, vehicle.shape.width / 2)
            ground = float(terrain.height(np.vstack([corners, xy[None]])).min()) - 0.02
            add_car(c, vehicle.shape, xy, float(heading), ground)
        return c.build()


def _circles(xy: np.ndarray, heading: np.ndarray, length: float, width: float):
    """Three circles ``(T, 3, 2)`` and their radius covering a car's footprint plus a margin."""
    forward = np.stack([np.cos(heading), np.sin(heading)], -1)
    offsets = np.array([-1.0, 0.0, 1.0]) * max(length / 2 - width / 2, 0.0)
    return xy[:, None] + offsets[None, :, None] * forward[:, None], width / 2 + 0.35


def _clear(a, b) -> bool:
    """Whether two trajectories of circles (``(T, 3, 2)``, radius; NaN where absent) never touch."""
    (ca, ra), (cb, rb) = a, b
    d = np.linalg.norm(ca[:, :, None] - cb[:, None, :], axis=-1)
    d = np.where(np.isnan(d), np.inf, d)
    return bool(d.min() > ra + rb) if d.size else True


def _sample_at_frames(vehicle: Vehicle, frame_t: np.ndarray):
    xy = np.full((len(frame_t), 2), np.nan)
    heading = np.zeros(len(frame_t))
    for i, t in enumerate(frame_t):
        s = vehicle.state(float(t))
        if s is not None:
            xy[i], heading[i] = s
    return _circles(xy, heading, vehicle.shape.length, vehicle.shape.width)


def _offset_lane(plan: RoutePlan, offset_left: float) -> tuple[np.ndarray, np.ndarray]:
    left = np.stack([-np.sin(plan.lane_heading), np.cos(plan.lane_heading)], 1)
    return plan.lane_xy + offset_left * left, plan.lane_heading


def _drive_lane(s_grid, kappa, s_start: float, t_grid: np.ndarray, t_start: float, speed: float,
                direction: int, lateral_accel: float = 2.5) -> np.ndarray:
    """Arc lengths ``(T,)`` of a car driving a lane at ``speed`` (slower in curves) in ``direction``.

    The car is at ``s_start`` at time ``t_start``; it is integrated forward and backward in time.
    """
    def v_at(s):
        k = abs(np.interp(s, s_grid, kappa))
        return min(speed, np.sqrt(lateral_accel / max(k, 1e-9)))

    s = np.empty(len(t_grid))
    k0 = int(np.clip(np.searchsorted(t_grid, t_start), 0, len(t_grid) - 1))
    s[k0] = s_start
    for k in range(k0 + 1, len(t_grid)):
        s[k] = s[k - 1] + direction * v_at(s[k - 1]) * TRAFFIC_DT_S
    for k in range(k0 - 1, -1, -1):
        s[k] = s[k + 1] - direction * v_at(s[k + 1]) * TRAFFIC_DT_S
    return s


def build_traffic(plan: RoutePlan, cross_streets: list, rng: np.random.Generator, frames: int,
                  leader: tuple | None) -> Traffic:
    """The moving vehicles of one sequence.

    Args:
        plan: the timed route.
        cross_streets: ``(centre (2,), direction (2,), t_start, t_end)`` per red light with a
            through street: the street's centre and direction at the junction, and when the ego
            car waits there.
        rng: the traffic's random stream.
        frames: number of frames (vehicles are checked at every frame time).
        leader: ``(lead_s, gap_m)`` for a car ahead, or None.
    """
    duration = frames / FRAME_RATE_HZ
    t_grid = np.arange(-1.0, duration + 1.0 + TRAFFIC_DT_S / 2, TRAFFIC_DT_S)
    frame_t = np.arange(frames) / FRAME_RATE_HZ
    # The ego car as circles, its centre a little behind the camera.
    ego_s = plan.ego_s_at(frame_t)
    cam_xy, cam_heading = plan.ego_point(ego_s)
    forward = np.stack([np.cos(cam_heading), np.sin(cam_heading)], 1)
    occupied = [_circles(cam_xy - EGO_CENTRE_BEHIND_CAMERA_M * forward, cam_heading, EGO_LENGTH_M, EGO_WIDTH_M)]
    vehicles = []

    def admit(vehicle: Vehicle) -> None:
        circles = _sample_at_frames(vehicle, frame_t)
        if all(_clear(circles, other) for other in occupied):
            occupied.append(circles)
            vehicles.append(vehicle)

    if leader is not None:
        lead_s, gap = leader
        s = plan.ego_s_at(t_grid + lead_s) + gap + EGO_CENTRE_BEHIND_CAMERA_M
        xy, heading = plan.ego_point(s)
        admit(Vehicle(car_shape(rng), float(t_grid[0]), xy, heading, np.ones(len(t_grid), bool), "ahead"))

    rh4 = plan.lane_offset
    for centre, direction, t_start, t_end in cross_streets:
        for t_cross in np.sort(rng.uniform(t_start + 0.5, max(t_end - 0.5, t_start + 0.6), rng.integers(1, 3))):
            u = np.asarray(direction, dtype=np.float64) * (1 if rng.random() < 0.5 else -1)
            x = rng.uniform(8.0, 12.0) * (t_grid - t_cross)  # passes the junction centre at t_cross
            xy = np.asarray(centre) + x[:, None] * u + rh4 * np.array([u[1], -u[0]])  # in its right lane
            heading = np.full(len(t_grid), np.arctan2(u[1], u[0]))
            admit(Vehicle(car_shape(rng), float(t_grid[0]), xy, heading, np.abs(x) <= 150.0, "crossing"))

    lane_xy, lane_heading = _offset_lane(plan, 2.0 * rh4)
    n_oncoming = max(1, int(round(duration / 10.0 * rng.uniform(0.7, 1.3))))
    for t_meet in np.sort(rng.uniform(0.0, duration, n_oncoming)):
        s_meet = float(plan.ego_s_at(t_meet)) + rng.uniform(-5.0, 5.0)
        s = _drive_lane(plan.s, plan.curvature, s_meet, t_grid, t_meet, rng.uniform(7.0, 14.0), -1)
        inside = (s > plan.s[0] + 5.0) & (s < plan.s[-1] - 5.0)
        xy = np.stack([np.interp(s, plan.s, lane_xy[:, 0]), np.interp(s, plan.s, lane_xy[:, 1])], 1)
        heading = np.interp(s, plan.s, lane_heading) + np.pi
        admit(Vehicle(car_shape(rng), float(t_grid[0]), xy, heading, inside, "oncoming"))
    return Traffic(tuple(vehicles))
