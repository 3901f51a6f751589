"""The drive: a route made of road pieces, a speed profile with stops, and camera poses on hills.

A route is planned as a chain of *stretches*, each with a driving profile (:data:`PROFILES`):

* ``urban`` (30 to 40 s): blocks of 40 to 90 m between junctions; at a junction the car turns by
  90 degrees (radius 9 to 12 m to the right, 13 to 20 m to the left, which crosses the oncoming
  lane) or goes straight across; a drive that starts in the city waits 2 to 4 s at a red light at
  its first junction; curved avenues (radius 30 to 150 m, 20 to 60 degrees) between junctions;
  6 to 11 m/s.
* ``suburban`` (30 to 40 s): gentle bends (radius 50 to 500 m), S-curves, lane changes, side
  roads, and at least one junction with a 90-degree corner; 10 to 17 m/s.
* ``highway`` (15 to 25 s): straights, very gentle bends (300 to 1200 m), S-curves, lane
  changes, open land; 22.5 to 27.5 m/s.

Stretch ``j`` of sequence ``name`` has profile ``(number + seed + j) mod 3``, ``number`` being the
sequence name read as an integer (or its CRC for other names), so any run of three consecutive
sequence numbers holds each profile once, for every seed: the default 9-sequence training split
always has three urban, three suburban and three highway sequences. Turn directions are drawn
to keep the heading near where it started, and a plan is kept only if the drive's net heading
change is small against its total turning, so left and right turns balance in every sequence.
Drives of 1000 frames or more (the held-out split) must also turn at least twice each way and
cover a kilometre, as the trajectory evaluation needs.

Curvature is continuous (raised-cosine ramps into every turn). The speed follows a smooth
desired speed, capped by a lateral-acceleration limit in curves, with braking (2.2 m/s^2) and
accelerating (1.5 m/s^2) limits, exact stops at red lights, and a 1 s smoothing in time so that
the acceleration is continuous. The camera rides :data:`CAMERA_HEIGHT_M` above the terrain,
pitched and rolled with the road's grade, the car's acceleration and its cornering, plus a small
suspension jitter that fades to nothing at standstill (a stopped car does not move at all).
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, field

import numpy as np

from undeepvo.synth.terrain import Terrain

FRAME_RATE_HZ = 10.0
CAMERA_HEIGHT_M = 1.65
PROFILES = ("urban", "suburban", "highway")
URBAN, SUBURBAN, HIGHWAY = 0, 1, 2
DS_M = 0.25  # arc-length sampling of the plan
LEAD_IN_M = 200.0  # straight road behind the start (oncoming cars come from there)
BRAKE_MPS2 = 2.2
ACCEL_MPS2 = 1.5
SMOOTHING_S = 1.0  # Hann window on s(t): continuous acceleration, exact standstill inside stops
_DT_FINE = 0.01
_ATTEMPTS = 48


@dataclass(frozen=True)
class _Spec:
    seconds: tuple  # duration range of a stretch
    speed: tuple  # desired speed range, m/s
    lateral_accel: float  # m/s^2 in curves
    mean_speed: float  # to turn a stretch's duration into a length
    open_road: bool  # a shoulder instead of a sidewalk


_SPECS = {
    URBAN: _Spec((30.0, 40.0), (6.0, 11.0), 2.6, 6.0, False),
    SUBURBAN: _Spec((30.0, 40.0), (10.0, 17.0), 2.3, 12.0, False),
    HIGHWAY: _Spec((15.0, 25.0), (22.5, 27.5), 1.8, 23.0, True),  # short: KITTI drives mostly in towns
}


def sequence_number(sequence: str) -> int:
    """The sequence name as a number (``"07"`` -> 7); a CRC of the name if it is not numeric."""
    text = str(sequence)
    return int(text) if text.isdigit() else zlib.crc32(text.encode("utf-8"))


def stretch_profile(seed: int, sequence: str, stretch: int) -> int:
    """Profile index (into :data:`PROFILES`) of stretch ``stretch`` of a sequence."""
    return (sequence_number(sequence) + int(seed) + int(stretch)) % len(PROFILES)


@dataclass
class _Plan:
    """Pieces of a route as they are drawn (lane-reference arc length ``s``, metres)."""

    turns: list = field(default_factory=list)  # (s0, ramp, flat, curvature)
    corners: list = field(default_factory=list)  # (s0, s1): a 90-degree turn at a junction
    junctions: list = field(default_factory=list)  # (s, cross_left, cross_right, profile); s at the junction centre
    lane_changes: list = field(default_factory=list)  # (s0, length, +1 to the outer lane / -1 back)
    stops: list = field(default_factory=list)  # (s, dwell_s, junction index)
    stretches: list = field(default_factory=list)  # (s0, profile)
    end: float = 0.0


@dataclass(frozen=True)
class RoutePlan:
    """A planned and timed route, and everything the world is built around.

    Arrays on the plan's arc-length grid ``s`` (``(K,)``, from ``-LEAD_IN_M``, step ``DS_M``):
    ``lane_xy`` ``(K, 2)`` / ``lane_heading`` / ``curvature``: the centre of the route's lane
    (the inner lane, right of the road's centreline); ``ego_xy`` / ``ego_heading``: where the
    car actually drives (lane changes and a slight weave added); ``profile`` (int).

    Attributes:
        frame_s: ``(N,)`` lane arc length of each frame. frame_speed: ``(N,)`` m/s.
        time_grid, time_s: ``(T,)`` a fine time grid and ``s(t)`` on it (for cars that follow).
        junctions: ``(s, cross_left, cross_right, profile)`` per junction; ``s`` on the lane.
        corners: ``(s0, s1)`` lane arc lengths of each 90-degree corner.
        stops: ``(s, t_start, t_end, junction)`` per stop, times in seconds.
        lane_offset: metres from the road centreline to the lane (right of it).
    """

    s: np.ndarray
    lane_xy: np.ndarray
    lane_heading: np.ndarray
    curvature: np.ndarray
    ego_xy: np.ndarray
    ego_heading: np.ndarray
    profile: np.ndarray
    frame_s: np.ndarray
    frame_speed: np.ndarray
    time_grid: np.ndarray
    time_s: np.ndarray
    junctions: list
    corners: list
    stops: list
    lane_offset: float

    def lane_point(self, s) -> tuple[np.ndarray, np.ndarray]:
        """``(xy (..., 2), heading (...))`` of the lane centre at arc lengths ``s``."""
        return _interp_xy(s, self.s, self.lane_xy), np.interp(s, self.s, self.lane_heading)

    def ego_point(self, s) -> tuple[np.ndarray, np.ndarray]:
        """``(xy (..., 2), heading (...))`` of the car at lane arc lengths ``s``."""
        return _interp_xy(s, self.s, self.ego_xy), np.interp(s, self.s, self.ego_heading)

    def ego_s_at(self, t) -> np.ndarray:
        """The car's lane arc length at times ``t`` (seconds)."""
        return np.interp(t, self.time_grid, self.time_s)


def _interp_xy(s, grid, xy) -> np.ndarray:
    s = np.asarray(s, dtype=np.float64)
    return np.stack([np.interp(s, grid, xy[:, 0]), np.interp(s, grid, xy[:, 1])], -1)


def smooth_signal(rng: np.random.Generator, min_period: float, max_period: float, terms: int = 4):
    """A random smooth function ``f(x)`` with ``|f| <= 1``: a sum of sines with periods in the range."""
    periods = np.exp(rng.uniform(np.log(min_period), np.log(max_period), terms))
    phases = rng.uniform(0, 2 * np.pi, terms)
    weights = rng.uniform(0.5, 1.0, terms)
    weights /= weights.sum()

    def f(x):
        x = np.asarray(x, dtype=np.float64)[..., None]
        return (weights * np.sin(2 * np.pi * x / periods + phases)).sum(-1)

    return f


# ---------------------------------------------------------------------------------------------
# Drawing the pieces
# ---------------------------------------------------------------------------------------------


class _Planner:
    """Draws pieces stretch by stretch, keeping the running heading near zero."""

    def __init__(self, rng: np.random.Generator, seed: int, sequence: str, half_width: float, stop_gap: float):
        self.rng = rng
        self.seed, self.sequence = seed, sequence
        self.half_width = half_width
        self.stop_gap = stop_gap  # extra distance to stop short of the line (a leading car waits there)
        self.plan = _Plan()
        self.s = 0.0
        self.heading = 0.0  # net heading change so far (radians)
        self.lane = 0  # 0 inner lane, 1 outer lane

    # -- helpers -------------------------------------------------------------------------------
    def _sign(self, balance: float = 0.8) -> int:
        """A turn direction (+1 left), towards the start heading with probability ``balance``."""
        if abs(self.heading) > np.deg2rad(5.0) and self.rng.random() < balance:
            return -int(np.sign(self.heading))
        return 1 if self.rng.random() < 0.5 else -1

    def _straight(self, length: float) -> None:
        self.s += length

    def _turn(self, angle: float, radius: float, ramp: float) -> None:
        """A turn by ``angle`` (signed, radians) at ``radius``, with raised-cosine ramps."""
        flat = max(abs(angle) * radius - ramp, 0.0)
        curvature = np.sign(angle) / radius
        if flat == 0.0:  # too short for its ramps: keep the angle, lower the peak curvature
            curvature = angle / ramp
        self.plan.turns.append((self.s, ramp, flat, curvature))
        self.s += 2 * ramp + flat
        self.heading += curvature * (flat + ramp)

    def _maybe_lane_change(self, p: float, length: float) -> None:
        if self.rng.random() < p:
            direction = -1 if self.lane else 1
            self.plan.lane_changes.append((self.s, length, direction))
            self.lane += direction

    def _junction(self, profile: int, corner_sign: int = 0, stop: bool = False, cross=(True, True)) -> None:
        """A junction at ``self.s``: its cross street, maybe a stop before it, maybe a corner after it.

        A corner's 90-degree turn starts ``radius`` (its tangent length) before the junction
        centre, so the straight before it must be at least that long (callers ensure it).
        """
        rh = self.half_width
        if corner_sign:
            right = corner_sign < 0
            radius = self.rng.uniform(9.0, 12.0) if right else self.rng.uniform(13.0, 20.0)
            ramp = 7.0  # curvature builds up over a few metres, as a driver turns the wheel
            start = self.s - radius - ramp  # tangent length of the turn, ramps included (approximately)
            self.s = start
            index = len(self.plan.junctions)
            self.plan.junctions.append((start + radius + ramp, True, True, profile))
            if stop:
                self.plan.stops.append((start - 2.0 - self.stop_gap, self.rng.uniform(2.0, 4.0), index))
            self._turn(corner_sign * np.pi / 2, radius, ramp)
            self.plan.corners.append((start, self.s))
            self._straight(radius + ramp)  # back to the junction's far side on the new street
        else:
            index = len(self.plan.junctions)
            self.plan.junctions.append((self.s, cross[0], cross[1], profile))
            if stop:
                self.plan.stops.append((self.s - rh - 3.0 - self.stop_gap, self.rng.uniform(2.0, 4.0), index))

    # -- stretches -----------------------------------------------------------------------------
    def stretch(self, profile: int, length: float) -> None:
        first = not self.plan.stretches
        self.plan.stretches.append((self.s, profile))
        end = self.s + length
        if profile == URBAN:
            # A drive that starts in the city waits at a red light early on (so any three
            # consecutive sequences hold at least one stop); later city stretches may.
            self._urban(end, must_stop=first or self.rng.random() < 0.3)
        elif profile == SUBURBAN:
            self._suburban(end)
        else:
            self._highway(end)

    def _urban(self, end: float, must_stop: bool) -> None:
        rng = self.rng
        stopped = not must_stop
        if self.lane:  # back to the inner lane before the city
            self._maybe_lane_change(1.0, 40.0)
            self._straight(45.0)
        avenue = False
        while self.s < end:
            avenue = not avenue and rng.random() < 0.35
            if avenue:  # a curved avenue between two junctions
                self._straight(rng.uniform(15.0, 30.0))
                radius = np.exp(rng.uniform(np.log(30.0), np.log(150.0)))
                self._turn(self._sign() * np.deg2rad(rng.uniform(20.0, 60.0)), radius, rng.uniform(10.0, 20.0))
                self._straight(rng.uniform(25.0, 40.0))
                continue
            self._straight(rng.uniform(40.0, 90.0))
            # A red light at the first junction (if this stretch must stop), rarely more.
            stop = not stopped or rng.random() < 0.05
            stopped = stopped or stop
            corner = self._sign(0.85) if rng.random() < 0.8 else 0
            self._junction(URBAN, corner, stop, cross=(True, rng.random() < 0.85))

    def _suburban(self, end: float) -> None:
        rng = self.rng
        start = self.s
        cornered = False
        while self.s < end:
            kind = rng.choice(5, p=[0.15, 0.4, 0.25, 0.1, 0.1])
            if not cornered and self.s > start + 0.25 * (end - start):
                kind = 3  # every suburban stretch turns at a junction at least once
            cornered = cornered or kind == 3
            if kind == 0:
                self._straight(rng.uniform(40.0, 160.0))
            elif kind == 1:  # a gentle bend
                radius = np.exp(rng.uniform(np.log(50.0), np.log(500.0)))
                angle = min(np.deg2rad(rng.uniform(10.0, 60.0)), 150.0 / radius)  # arcs up to 150 m
                self._maybe_lane_change(0.2, rng.uniform(50.0, 80.0))
                self._turn(self._sign() * angle, radius, rng.uniform(15.0, 35.0))
            elif kind == 2:  # an S-curve: two opposite bends
                radius = np.exp(rng.uniform(np.log(60.0), np.log(300.0)))
                angle = min(np.deg2rad(rng.uniform(8.0, 30.0)), 100.0 / radius)
                sign = self._sign()
                ramp = rng.uniform(12.0, 25.0)
                self._turn(sign * angle, radius, ramp)
                self._straight(rng.uniform(0.0, 20.0))
                self._turn(-sign * angle, radius, ramp)
            elif kind == 3:  # a junction with a 90-degree corner
                self._straight(rng.uniform(40.0, 80.0))
                if self.lane:
                    self._maybe_lane_change(1.0, 40.0)
                    self._straight(45.0)
                self._junction(SUBURBAN, self._sign(0.85), rng.random() < 0.15, cross=(True, True))
                self._straight(rng.uniform(30.0, 60.0))
            else:  # a side road; sometimes a stop
                self._straight(rng.uniform(30.0, 80.0))
                self._junction(SUBURBAN, 0, rng.random() < 0.1 and not self.lane,
                               cross=(rng.random() < 0.6, rng.random() < 0.6))
                self._straight(rng.uniform(20.0, 40.0))

    def _highway(self, end: float) -> None:
        rng = self.rng
        while self.s < end - 100.0:
            if rng.random() < 0.35:
                self._straight(min(rng.uniform(80.0, 250.0), end - self.s))
                continue
            # A bend no longer than what is left of the stretch (arcs of 1 km would be too long).
            radius = np.exp(rng.uniform(np.log(300.0), np.log(1200.0)))
            ramp = rng.uniform(30.0, 60.0)
            angle = np.clip(rng.uniform(5.0, 20.0), 3.0, np.rad2deg(max(end - self.s - ramp, 30.0) / radius))
            self._maybe_lane_change(0.5, rng.uniform(70.0, 120.0))
            sign = self._sign()
            self._turn(sign * np.deg2rad(angle), radius, ramp)
            if rng.random() < 0.25:  # an S-curve
                self._turn(-sign * np.deg2rad(rng.uniform(3.0, 12.0)), radius, ramp)


def _draw_plan(rng, seed: int, sequence: str, frames: int, half_width: float, stop_gap: float) -> _Plan:
    planner = _Planner(rng, seed, sequence, half_width, stop_gap)
    planner._straight(rng.uniform(20.0, 40.0))  # every route starts on a straight
    duration = frames / FRAME_RATE_HZ + 30.0  # seconds to plan for, with a margin
    stretch = 0
    while duration > 0:
        profile = stretch_profile(seed, sequence, stretch)
        seconds = rng.uniform(*_SPECS[profile].seconds)
        planner.stretch(profile, seconds * _SPECS[profile].mean_speed)
        duration -= seconds
        stretch += 1
    planner._straight(300.0)  # the road goes on after the last frame
    planner.plan.end = planner.s
    return planner.plan


# ---------------------------------------------------------------------------------------------
# Geometry and timing of a plan
# ---------------------------------------------------------------------------------------------


def _raised_cosine(u: np.ndarray) -> np.ndarray:
    """0 -> 1 smoothly for u in [0, 1]."""
    return 0.5 - 0.5 * np.cos(np.pi * np.clip(u, 0.0, 1.0))


def _curvature(plan: _Plan, s: np.ndarray) -> np.ndarray:
    kappa = np.zeros_like(s)
    for s0, ramp, flat, k in plan.turns:
        u = s - s0
        sel = (u >= 0) & (u <= 2 * ramp + flat)
        u = u[sel]
        kappa[sel] += k * (_raised_cosine(u / ramp) - _raised_cosine((u - ramp - flat) / ramp))
    return kappa


def _lateral(plan: _Plan, s: np.ndarray, lane_width: float) -> np.ndarray:
    """Offset of the car to the right of the lane reference from its lane changes."""
    offset = np.zeros_like(s)
    for s0, length, direction in plan.lane_changes:
        offset += direction * lane_width * _raised_cosine((s - s0) / length)
    return offset


def _integrate(s: np.ndarray, kappa: np.ndarray, heading0: float) -> tuple[np.ndarray, np.ndarray]:
    """Heading and position along a curvature profile (trapezoid / midpoint rule)."""
    ds = np.diff(s)
    heading = heading0 + np.concatenate([[0.0], np.cumsum(0.5 * (kappa[1:] + kappa[:-1]) * ds)])
    mid = 0.5 * (heading[1:] + heading[:-1])
    steps = np.stack([np.cos(mid), np.sin(mid)], 1) * ds[:, None]
    xy = np.concatenate([np.zeros((1, 2)), np.cumsum(steps, 0)])
    return xy - xy[np.searchsorted(s, 0.0)], heading


def _speed_limit(s: np.ndarray, kappa: np.ndarray, profile: np.ndarray, desired: np.ndarray, stops) -> np.ndarray:
    """Speed (m/s) along the plan: desired, capped in curves, 0 at stops, with accel/brake limits."""
    lateral = np.array([_SPECS[p].lateral_accel for p in range(len(PROFILES))])[profile]
    v2 = np.minimum(desired**2, lateral / np.maximum(np.abs(kappa), 1e-9))
    for s_stop, _, _ in stops:
        v2[np.searchsorted(s, s_stop)] = 0.0
    # Braking before (reverse running minimum) and accelerating after (running minimum), in v^2.
    v2 = np.minimum.accumulate((v2 + 2 * BRAKE_MPS2 * s)[::-1])[::-1] - 2 * BRAKE_MPS2 * s
    v2 = np.minimum.accumulate(v2 - 2 * ACCEL_MPS2 * s) + 2 * ACCEL_MPS2 * s
    return np.sqrt(np.maximum(v2, 0.0))


def _timing(s: np.ndarray, v: np.ndarray, stops) -> tuple[np.ndarray, np.ndarray, list]:
    """``s(t)`` on a fine time grid from the speed along ``s``, with the stops' dwell times.

    Returns:
        ``(t (T,), s_of_t (T,), stop_times)`` with ``t`` from the lead-in's start; ``t = 0`` at
        ``s = 0``. ``stop_times``: ``(t_start, t_end)`` of each stop.
    """
    dt = 2 * np.diff(s) / np.maximum(v[1:] + v[:-1], 1e-9)
    t_of_s = np.concatenate([[0.0], np.cumsum(dt)])
    stop_idx = [int(np.searchsorted(s, s_stop)) for s_stop, _, _ in stops]
    dwell = np.zeros_like(s)
    for i, (_, seconds, _) in zip(stop_idx, stops):
        dwell[i] += seconds
    # The dwell happens at the stop sample: s stays put from t_of_s[i] to t_of_s[i] + dwell.
    arrive = t_of_s + np.concatenate([[0.0], np.cumsum(dwell)[:-1]])
    leave = arrive + dwell
    t_knots = np.stack([arrive, leave], 1).reshape(-1)
    s_knots = np.repeat(s, 2)
    t_knots -= np.interp(0.0, s, arrive)
    stop_times = [(float(arrive[i] - np.interp(0.0, s, arrive)), float(leave[i] - np.interp(0.0, s, arrive)))
                  for i in stop_idx]
    grid = np.arange(t_knots[0], t_knots[-1], _DT_FINE)
    raw = np.interp(grid, t_knots, s_knots)
    # Smooth s(t) with a Hann window: non-negative weights keep it monotone, and inside a stop
    # longer than the window every output is the same sum of the same numbers: exactly still.
    half = int(round(SMOOTHING_S / _DT_FINE / 2))
    window = np.hanning(2 * half + 3)[1:-1]
    window /= window.sum()
    padded = np.concatenate([np.full(half, raw[0]), raw, np.full(half, raw[-1])])
    smooth = np.convolve(padded, window, mode="valid")
    # Before the smoothing reaches the lead-in's start the raw value is exact enough.
    return grid, smooth, stop_times


# ---------------------------------------------------------------------------------------------
# Camera poses
# ---------------------------------------------------------------------------------------------


def camera_rotation(heading: np.ndarray, pitch: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """``(N, 3, 3)`` ``R_world_cam`` for a camera looking along ``heading`` (yaw from east).

    Pitch rotates about the camera x axis (positive looks up), roll about its z axis
    (positive: the right side goes down).
    """
    ch, sh = np.cos(heading), np.sin(heading)
    zeros, ones = np.zeros_like(heading), np.ones_like(heading)
    # Columns: camera x (right), y (down), z (forward) expressed in W.
    base = np.stack(
        [np.stack([sh, -ch, zeros], -1), np.stack([zeros, zeros, -ones], -1), np.stack([ch, sh, zeros], -1)], -1
    )
    cp, sp = np.cos(pitch), np.sin(pitch)
    cr, sr = np.cos(roll), np.sin(roll)
    Rx = np.zeros((len(pitch), 3, 3))
    Rx[:, 0, 0] = 1
    Rx[:, 1, 1], Rx[:, 1, 2], Rx[:, 2, 1], Rx[:, 2, 2] = cp, -sp, sp, cp
    Rz = np.zeros((len(roll), 3, 3))
    Rz[:, 2, 2] = 1
    Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1] = cr, -sr, sr, cr
    return base @ Rx @ Rz


@dataclass(frozen=True)
class Route:
    """The camera trajectory, sampled at :data:`FRAME_RATE_HZ`.

    Attributes:
        T_world_cam0: ``(N, 4, 4)`` float64 pose of cam0 (the rectified reference camera) in ``W``.
        speed_mps: ``(N,)`` forward speed at each frame.
        heading: ``(N,)`` yaw in radians (0 = east, counter-clockwise), unwrapped.
        profile: ``(N,)`` int index into :data:`PROFILES` of each frame's stretch.
    """

    T_world_cam0: np.ndarray
    speed_mps: np.ndarray
    heading: np.ndarray
    profile: np.ndarray

    def __len__(self) -> int:
        return len(self.T_world_cam0)

    @property
    def time_s(self) -> np.ndarray:
        """``(N,)`` time of each frame in seconds (frame ``k`` at ``k / FRAME_RATE_HZ``)."""
        return np.arange(len(self)) / FRAME_RATE_HZ

    def kitti_poses(self) -> np.ndarray:
        """``(N, 4, 4)`` ``T_w_cam0`` in KITTI's convention: frame-0 coordinates, first pose identity."""
        T0_inv = np.linalg.inv(self.T_world_cam0[0])
        poses = T0_inv @ self.T_world_cam0
        poses[0] = np.eye(4)  # exact, not 1e-16 off
        return poses


def _frame_poses(plan: RoutePlan, terrain: Terrain, rng: np.random.Generator) -> Route:
    frames = len(plan.frame_s)
    t = np.arange(frames) / FRAME_RATE_HZ
    xy, heading = plan.ego_point(plan.frame_s)
    v = plan.frame_speed
    kappa = np.interp(plan.frame_s, plan.s, plan.curvature)
    accel = np.gradient(v, 1.0 / FRAME_RATE_HZ) if frames > 1 else np.zeros(1)
    grad = terrain.gradient(xy)
    forward = np.stack([np.cos(heading), np.sin(heading)], 1)
    right = np.stack([np.sin(heading), -np.cos(heading)], 1)
    grade_along, grade_right = (grad * forward).sum(1), (grad * right).sum(1)
    # Suspension and steering jitter grow with speed and vanish at standstill (no engine shake).
    shake = np.clip(v / 6.0, 0.0, 1.0)
    pitch = (np.arctan(grade_along)
             + np.deg2rad(0.6 * shake * smooth_signal(rng, 0.5, 3.0)(t) - 0.25 * np.clip(accel, -3, 3)))
    roll = (-np.arctan(grade_right)
            + np.deg2rad(0.2 * shake * smooth_signal(rng, 0.6, 4.0)(t) + 0.25 * np.clip(v**2 * kappa, -3, 3)))
    yaw_jitter = np.deg2rad(0.22 * shake * smooth_signal(rng, 0.6, 3.0)(t))
    height = CAMERA_HEIGHT_M + 0.012 * shake * smooth_signal(rng, 0.5, 3.0)(t)
    T = np.tile(np.eye(4), (frames, 1, 1))
    T[:, :3, :3] = camera_rotation(heading + yaw_jitter, pitch, roll)
    T[:, 0, 3], T[:, 1, 3] = xy[:, 0], xy[:, 1]
    T[:, 2, 3] = terrain.height(xy) + height
    profile = np.interp(plan.frame_s, plan.s, plan.profile).round().astype(int)
    return Route(T_world_cam0=T, speed_mps=v, heading=heading, profile=profile)


def _time_plan(plan: _Plan, rng: np.random.Generator, frames: int, half_width: float,
               heading0: float) -> RoutePlan | None:
    """Geometry and timing of a drawn plan; None if it is too short for ``frames``."""
    s = np.arange(-LEAD_IN_M, plan.end + DS_M / 2, DS_M)
    kappa = _curvature(plan, s)
    lane_xy, lane_heading = _integrate(s, kappa, heading0)
    profile = np.full(len(s), plan.stretches[0][1], dtype=np.int64)  # the lead-in belongs to the first
    for s0, p in plan.stretches:
        profile[s >= s0] = p
    spec_lo = np.array([_SPECS[p].speed[0] for p in range(len(PROFILES))])[profile]
    spec_hi = np.array([_SPECS[p].speed[1] for p in range(len(PROFILES))])[profile]
    wish = smooth_signal(rng, 150.0, 600.0)(s)
    desired = spec_lo + (spec_hi - spec_lo) * 0.5 * (1.0 + wish)
    v = _speed_limit(s, kappa, profile, desired, plan.stops)
    grid, s_of_t, stop_times = _timing(s, v, plan.stops)
    frame_t = np.arange(frames) / FRAME_RATE_HZ
    frame_s = np.interp(frame_t, grid, s_of_t)
    if frame_t[-1] > grid[-1] or frame_s[-1] > plan.end - 250.0:
        return None
    frame_speed = np.interp(frame_t, grid[1:-1], (s_of_t[2:] - s_of_t[:-2]) / (2 * _DT_FINE))

    # The car: lane changes to the outer lane (half the road's half width away) and a weave.
    lateral = _lateral(plan, s, half_width / 2) + 0.22 * smooth_signal(rng, 20.0, 70.0)(s)
    slope = np.gradient(lateral, DS_M)
    right = np.stack([np.sin(lane_heading), -np.cos(lane_heading)], 1)
    ego_xy = lane_xy + lateral[:, None] * right
    ego_heading = lane_heading - np.arctan(slope)
    stops = [(s_stop, t0, t1, j) for (s_stop, _, j), (t0, t1) in zip(plan.stops, stop_times)]
    return RoutePlan(s=s, lane_xy=lane_xy, lane_heading=lane_heading, curvature=kappa, ego_xy=ego_xy,
                     ego_heading=ego_heading, profile=profile, frame_s=frame_s, frame_speed=frame_speed,
                     time_grid=grid, time_s=s_of_t, junctions=plan.junctions, corners=plan.corners, stops=stops,
                     lane_offset=half_width / 4.0)


def plan_route(rng_for_attempt, seed: int, sequence: str, frames: int, half_width: float,
               stop_gap: float = 0.0) -> RoutePlan:
    """Draw plans until one drives ``frames`` frames with balanced left and right turns.

    Args:
        rng_for_attempt: callable ``attempt -> np.random.Generator`` (independent streams).
        half_width: the roads' half width (the lanes are at a quarter and three quarters of it).
        stop_gap: extra distance to stop short of the stop line (a car ahead waits there).

    Returns:
        The first plan whose net heading change over the drive is within 5 % of its total
        turning (plus 2 degrees); the most balanced one if none of :data:`_ATTEMPTS` is.
    """
    best, best_score = None, np.inf
    turns_needed = frames // 500  # long drives (held-out sequences) turn both ways several times
    for attempt in range(_ATTEMPTS):
        rng = rng_for_attempt(attempt)
        heading0 = rng.uniform(0.0, 2 * np.pi)
        plan = _draw_plan(rng, seed, sequence, frames, half_width, stop_gap)
        timed = _time_plan(plan, rng, frames, half_width, heading0)
        if timed is None:
            continue
        heading = np.interp(timed.frame_s, timed.s, timed.ego_heading)
        turning = np.abs(np.diff(heading)).sum()
        net = abs(heading[-1] - heading[0])
        score = net - 0.05 * turning - np.deg2rad(2.0)
        if turns_needed:
            # Held-out drives (1000 frames by default) must exercise the trajectory evaluation:
            # several turns each way, and at least a kilometre (KITTI averages ~1 m per frame).
            turns = _turns_deg(heading)
            missing = max(turns_needed - sum(t > 0 for t in turns), 0) + max(turns_needed - sum(t < 0 for t in turns), 0)
            short = max(0.0, 1.0 - (timed.frame_s[-1] - timed.frame_s[0]) / frames)
            score = max(score, 0.0) + missing + 10.0 * short
        if score <= 0:
            return timed
        if score < best_score:
            best, best_score = timed, score
    if best is None:
        raise RuntimeError(f"no route plan drives {frames} frames")
    return best


def _turns_deg(heading: np.ndarray, min_turn_deg: float = 25.0) -> list:
    """Heading changes (degrees, + = left) of the turns of a drive, as the trajectory evaluation
    finds them (:func:`undeepvo.evaluation.turns.find_turns`, which counts turns of 20 degrees or
    more: the default 25 leaves a margin for the camera's jitter)."""
    from undeepvo.evaluation.turns import find_turns

    zeros = np.zeros_like(heading)
    R = camera_rotation(heading, zeros, zeros)
    poses = np.tile(np.eye(4), (len(heading), 1, 1))
    poses[:, :3, :3] = R[0].T @ R  # frame-0 camera coordinates, as in a KITTI pose file
    return [float(np.degrees(heading[b] - heading[a])) for a, b in find_turns(poses, min_turn_deg)]


def route_from_plan(plan: RoutePlan, terrain: Terrain, rng: np.random.Generator) -> Route:
    """Camera poses of a timed plan on ``terrain`` (``rng``: the jitter's stream)."""
    return _frame_poses(plan, terrain, rng)
