"""The procedural driving world: a Manhattan street grid, what stands along its streets, and a
car-like route through it.

Everything here is plain numpy and deterministic: the same ``(seed, sequence)`` always yields the
same world and route, and different sequences get independent random streams.

World frame ``W`` (internal to :mod:`undeepvo.synth`): x east, y north, z up; the ground is the
plane ``z = 0``; metres. Camera poses ``T_world_cam`` follow the package camera convention
(x right, y down, z forward), so ``T_world_cam[:3, 2]`` is the viewing direction in ``W``.

Streets run along the lines ``x = x_lines[i]`` (northbound/southbound) and ``y = y_lines[j]``
(eastbound/westbound). The car drives in the right-hand lane and turns by 90 degrees at
intersections along circular arcs, so the whole scene is made of axis-aligned boxes, vertical
cylinders and spheres, which the renderer intersects in closed form.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass
from enum import IntEnum

import numpy as np

FRAME_RATE_HZ = 10.0
CAMERA_HEIGHT_M = 1.65
MIN_SPEED_MPS = 5.2  # 0.52 m per frame at 10 Hz: a little inside the 0.5 .. 1.5 m the route promises
MAX_SPEED_MPS = 14.6
# Objects are generated for every block within this distance of the route, so anything the
# renderer could show (it culls at ~110 m) exists.
POPULATE_RADIUS_M = 140.0


class Material(IntEnum):
    """Surface kinds; each has its own procedural shader in :mod:`undeepvo.synth.render`."""

    GROUND = 0  # road, sidewalk or lot, chosen by position; only the ground plane uses it
    BRICK = 1
    PLASTER = 2
    PANEL = 3
    STONE_WALL = 4
    CAR_PAINT = 5
    CAR_CABIN = 6
    TYRE = 7
    METAL = 8
    BARK = 9
    FOLIAGE = 10


# One appearance row per primitive: material, two RGB albedos, four material parameters, a
# texture seed in [0, 1) that decorrelates the noise of otherwise identical objects.
APPEARANCE_WIDTH = 12
APP_MATERIAL, APP_COLOR_A, APP_COLOR_B, APP_PARAMS, APP_SEED = 0, slice(1, 4), slice(4, 7), slice(7, 11), 11


@dataclass(frozen=True)
class Primitives:
    """All solid objects of a world, in world coordinates.

    Attributes:
        boxes: ``(Nb, 6)`` axis-aligned boxes ``(xmin, ymin, zmin, xmax, ymax, zmax)``.
        cylinders: ``(Nc, 5)`` vertical cylinders ``(x, y, radius, zmin, zmax)``. They stand on the
            ground and reach above the camera, so their caps are never the first surface a camera
            ray meets and the renderer ignores them.
        spheres: ``(Ns, 4)`` ``(x, y, z, radius)``.
        appearance: ``(Nb + Nc + Ns, APPEARANCE_WIDTH)`` rows in that order (boxes, cylinders,
            spheres); see ``APP_*`` for the columns.
    """

    boxes: np.ndarray
    cylinders: np.ndarray
    spheres: np.ndarray
    appearance: np.ndarray

    def __post_init__(self):
        n = len(self.boxes) + len(self.cylinders) + len(self.spheres)
        if self.boxes.shape[1:] != (6,) or self.cylinders.shape[1:] != (5,) or self.spheres.shape[1:] != (4,):
            raise ValueError("boxes, cylinders, spheres must be (N, 6), (N, 5), (N, 4)")
        if self.appearance.shape != (n, APPEARANCE_WIDTH):
            raise ValueError(f"appearance must be ({n}, {APPEARANCE_WIDTH}), got {self.appearance.shape}")

    def __len__(self) -> int:
        return len(self.appearance)

    def bounds(self) -> np.ndarray:
        """``(N, 6)`` axis-aligned bounds of every primitive, in appearance order."""
        c, s = self.cylinders, self.spheres
        x, y, r = c[:, 0], c[:, 1], c[:, 2]
        cyl = np.stack([x - r, y - r, c[:, 3], x + r, y + r, c[:, 4]], 1)
        sph = np.concatenate([s[:, :3] - s[:, 3:], s[:, :3] + s[:, 3:]], 1)
        return np.concatenate([self.boxes, cyl.reshape(-1, 6), sph.reshape(-1, 6)], 0)


@dataclass(frozen=True)
class StreetGrid:
    """The street network: centre lines and the cross-section shared by every street.

    Attributes:
        x_lines: ``(Nx,)`` sorted x of the north-south streets.
        y_lines: ``(Ny,)`` sorted y of the east-west streets.
        road_half_width: metres from a street's centre line to the curb.
        sidewalk_width: metres from the curb to the lots.
        lane_offset: metres from the centre line to the centre of the driving lane.
    """

    x_lines: np.ndarray
    y_lines: np.ndarray
    road_half_width: float
    sidewalk_width: float
    lane_offset: float

    @property
    def lot_inset(self) -> float:
        """Distance from a street's centre line to where its lots begin."""
        return self.road_half_width + self.sidewalk_width


@dataclass(frozen=True)
class Sky:
    """Colours of the sky at infinity; its radiance depends only on the ray direction."""

    zenith: tuple
    horizon: tuple
    cloud: tuple
    cloud_cover: float  # 0 (clear) .. 1 (overcast)
    cloud_scale: float  # cloud features per unit of the tangent-plane coordinate


@dataclass(frozen=True, eq=False)  # identity semantics: hashable, so renderers can cache per world
class World:
    """A complete static scene: street grid, objects, fixed lighting and sky.

    Attributes:
        grid: the street network (also drives the ground's road/sidewalk/lot textures).
        primitives: every solid object.
        sun_direction: ``(3,)`` unit vector towards the sun in ``W``.
        ambient, diffuse: Lambertian lighting, radiance = albedo * (ambient + diffuse * max(0, n.l)).
        sky: sky colours.
        ground_colors: ``(5, 3)`` asphalt, sidewalk, grass, dirt, lane-marking albedos.
        texture_seed: offset in [0, 1) into the shared noise tables for world-wide surfaces.
    """

    grid: StreetGrid
    primitives: Primitives
    sun_direction: np.ndarray
    ambient: float
    diffuse: float
    sky: Sky
    ground_colors: np.ndarray
    texture_seed: float


@dataclass(frozen=True)
class Route:
    """The camera trajectory, sampled at :data:`FRAME_RATE_HZ`.

    Attributes:
        T_world_cam0: ``(N, 4, 4)`` float64 pose of cam0 (the rectified reference camera) in ``W``.
        speed_mps: ``(N,)`` forward speed at each frame.
        heading: ``(N,)`` yaw in radians (0 = east, counter-clockwise), unwrapped.
    """

    T_world_cam0: np.ndarray
    speed_mps: np.ndarray
    heading: np.ndarray

    def __len__(self) -> int:
        return len(self.T_world_cam0)

    def kitti_poses(self) -> np.ndarray:
        """``(N, 4, 4)`` ``T_w_cam0`` in KITTI's convention: frame-0 coordinates, first pose identity."""
        T0_inv = np.linalg.inv(self.T_world_cam0[0])
        poses = T0_inv @ self.T_world_cam0
        poses[0] = np.eye(4)  # exact, not 1e-16 off
        return poses


# ---------------------------------------------------------------------------------------------
# Random streams
# ---------------------------------------------------------------------------------------------

_STREAM_GRID, _STREAM_ROUTE, _STREAM_LOOK, _STREAM_BLOCKS, _STREAM_EXPOSURE = 1, 2, 3, 4, 5


def _rng(seed: int, sequence: str, *stream: int) -> np.random.Generator:
    """Independent generator per ``(seed, sequence, stream...)``; stable across Python runs."""
    if seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed}")
    name_key = zlib.crc32(str(sequence).encode("utf-8"))
    return np.random.default_rng(np.random.SeedSequence([int(seed), name_key, *[int(s) for s in stream]]))


def _smooth_signal(rng: np.random.Generator, min_period: float, max_period: float, terms: int = 4):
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
# Street grid and route
# ---------------------------------------------------------------------------------------------


def make_street_grid(rng: np.random.Generator, extent_m: float) -> StreetGrid:
    """Street lines every 60 to 110 m covering ``[-extent_m, extent_m]`` in x and y.

    The street ``x = 0`` always exists (routes start on it).
    """

    def lines():
        pos = [0.0]
        while pos[-1] < extent_m:
            pos.append(pos[-1] + rng.uniform(60.0, 110.0))
        neg = [0.0]
        while neg[-1] > -extent_m:
            neg.append(neg[-1] - rng.uniform(60.0, 110.0))
        return np.array(sorted(neg[1:] + pos))

    x_lines = lines()
    y_lines = lines() + rng.uniform(-30.0, 30.0)  # so the start is not always mid-block
    road_half_width = float(rng.uniform(5.8, 7.0))
    return StreetGrid(
        x_lines=x_lines,
        y_lines=y_lines,
        road_half_width=road_half_width,
        sidewalk_width=float(rng.uniform(2.5, 4.0)),
        lane_offset=float(rng.uniform(1.6, 2.0)),
    )


def _turn_corners(grid: StreetGrid, rng: np.random.Generator, length_m: float) -> np.ndarray:
    """Walk the grid from ``(0, y)`` heading north; return the polyline of street centre points.

    At each intersection the car turns with probability 0.55, never three times in a row in the
    same direction (that would circle a block), so long routes mix left and right turns.

    Returns:
        ``(M, 2)`` polyline: start, the intersections where it turns, end.
    """
    lines = {0: grid.x_lines, 1: grid.y_lines}  # axis the street's position is measured on
    start_y = 0.0
    points = [np.array([0.0, start_y])]
    pos = points[0].copy()
    direction = np.array([0.0, 1.0])
    travelled, last_turns = 0.0, []
    min_gap = 25.0  # first intersection at least this far ahead, so routes start on a straight
    # Each rounded corner shortens the drive by (2 - pi / 2) r < 9 m; walk that much further.
    while travelled < length_m + 9.0 * len(last_turns):
        moving_axis = 0 if direction[0] != 0 else 1
        cross = lines[moving_axis]  # the cross streets are lines on the axis we move along
        sign = np.sign(direction[moving_axis])
        ahead = (cross - pos[moving_axis]) * sign
        candidates = ahead[ahead > min_gap]
        if candidates.size == 0:
            raise RuntimeError("route left the street grid; make_street_grid extent too small")
        step = float(candidates.min())
        pos = pos + direction * step
        travelled += step
        min_gap = 1.0
        if travelled >= length_m + 9.0 * len(last_turns) or rng.random() > 0.55:
            continue
        turn = 1 if rng.random() < 0.5 else -1  # +1 left, -1 right
        if len(last_turns) >= 2 and last_turns[-1] == last_turns[-2] == turn:
            turn = -turn
        last_turns.append(turn)
        points.append(pos.copy())
        # Rotate by +-90 degrees: left (x, y) -> (-y, x), right (x, y) -> (y, -x).
        direction = turn * np.array([-direction[1], direction[0]])
    points.append(pos + direction * 30.0)  # margin so the last frames stay on a straight
    return np.array(points)


def _cross2(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """z component of the cross product of 2D vectors ``(..., 2)``: positive when b is left of a."""
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _offset_polyline(points: np.ndarray, offset: float) -> np.ndarray:
    """Shift a polyline of axis-aligned segments ``offset`` metres to its right (into the lane)."""
    d = np.diff(points, axis=0)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    right = np.stack([d[:, 1], -d[:, 0]], 1)
    out = points.copy()
    out[0] += offset * right[0]
    out[-1] += offset * right[-1]
    n_in, n_out = right[:-1], right[1:]
    # Intersection of two offset lines: p + o (n_in + n_out) / (1 + n_in . n_out).
    out[1:-1] += offset * (n_in + n_out) / (1.0 + (n_in * n_out).sum(1, keepdims=True))
    return out


def _fillet_path(points: np.ndarray, radii: np.ndarray, ds: float):
    """Sample a polyline whose corners are rounded by circular arcs of the given radii.

    Args:
        points: ``(M, 2)`` polyline.
        radii: ``(M - 2,)`` arc radius at each interior corner.
        ds: sample spacing along the path (metres).

    Returns:
        ``(xy (K, 2), heading (K,), curvature (K,))`` with heading unwrapped (radians) and
        curvature positive for left turns.
    """
    d = np.diff(points, axis=0)
    seg_len = np.linalg.norm(d, axis=1)
    d /= seg_len[:, None]
    heading = np.arctan2(d[:, 1], d[:, 0])
    pieces = []  # (kind, start_xy, heading0, length, curvature)
    start = points[0]
    for i in range(1, len(points) - 1):
        turn = np.arctan2(_cross2(d[i - 1], d[i]), np.dot(d[i - 1], d[i]))
        tangent = radii[i - 1] * np.tan(abs(turn) / 2)
        arc_start = points[i] - d[i - 1] * tangent
        pieces.append(("line", start, heading[i - 1], np.linalg.norm(arc_start - start), 0.0))
        pieces.append(("arc", arc_start, heading[i - 1], radii[i - 1] * abs(turn), np.sign(turn) / radii[i - 1]))
        start = points[i] + d[i] * tangent
    pieces.append(("line", start, heading[-1], np.linalg.norm(points[-1] - start), 0.0))

    total = sum(p[3] for p in pieces)
    s = np.arange(0.0, total, ds)
    xy = np.zeros((len(s), 2))
    hd = np.zeros(len(s))
    kappa = np.zeros(len(s))
    s0 = 0.0
    for _, p0, h0, length, k in pieces:
        sel = (s >= s0) & (s < s0 + length + 1e-9)
        u = s[sel] - s0
        if k == 0.0:
            xy[sel] = p0 + u[:, None] * np.array([np.cos(h0), np.sin(h0)])
            hd[sel] = h0
        else:
            h = h0 + k * u
            # Exact arc: integral of (cos h, sin h) du.
            xy[sel, 0] = p0[0] + (np.sin(h) - np.sin(h0)) / k
            xy[sel, 1] = p0[1] - (np.cos(h) - np.cos(h0)) / k
            hd[sel] = h
        kappa[sel] = k
        s0 += length
    return xy, np.unwrap(hd), kappa


def _speed_profile(s: np.ndarray, kappa: np.ndarray, desired) -> np.ndarray:
    """Speed (m/s) along the path: a smooth wish, capped in curves, with bounded accelerations.

    Args:
        s: ``(K,)`` arc length samples (uniform spacing).
        kappa: ``(K,)`` curvature at those samples.
        desired: smooth function of ``s`` with values in [-1, 1].
    """
    ds = s[1] - s[0]
    v = MIN_SPEED_MPS + (MAX_SPEED_MPS - MIN_SPEED_MPS) * 0.5 * (1.0 + desired(s))
    lateral_accel = 3.0  # m/s^2: a comfortable turn
    v = np.minimum(v, np.sqrt(lateral_accel / np.maximum(np.abs(kappa), 1e-6)))
    # Braking before curves (backward pass) and accelerating after them (forward pass).
    brake, accel = 2.5, 1.8
    for i in range(len(v) - 2, -1, -1):
        v[i] = min(v[i], np.sqrt(v[i + 1] ** 2 + 2 * brake * ds))
    for i in range(1, len(v)):
        v[i] = min(v[i], np.sqrt(v[i - 1] ** 2 + 2 * accel * ds))
    return np.clip(v, MIN_SPEED_MPS, MAX_SPEED_MPS)


def _camera_rotation(heading: np.ndarray, pitch: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """``(N, 3, 3)`` ``R_world_cam`` for a camera looking along ``heading`` (yaw from east).

    Pitch rotates about the camera x axis (positive looks up), roll about its z axis.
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


def make_route(grid: StreetGrid, rng: np.random.Generator, frames: int) -> Route:
    """A car-like drive of ``frames`` frames through ``grid``.

    Speed varies smoothly between :data:`MIN_SPEED_MPS` and :data:`MAX_SPEED_MPS` (0.52 to 1.46 m
    per frame) and drops in turns; turns are 90-degree arcs of 9-12 m radius (right) or 13-20 m
    (left, which crosses the oncoming lane); the car weaves a little in its lane; the camera sits
    :data:`CAMERA_HEIGHT_M` above the road with small pitch, roll and height jitter.
    """
    if frames < 1:
        raise ValueError(f"frames must be >= 1, got {frames}")
    length = frames * MAX_SPEED_MPS / FRAME_RATE_HZ + 40.0
    corners = _turn_corners(grid, rng, length)
    turn_signs = np.sign(_cross2(np.diff(corners, axis=0)[:-1], np.diff(corners, axis=0)[1:]))
    radii = np.where(turn_signs < 0, rng.uniform(9.0, 12.0, len(turn_signs)), rng.uniform(13.0, 20.0, len(turn_signs)))
    lane = _offset_polyline(corners, grid.lane_offset)
    ds = 0.05
    xy, heading, kappa = _fillet_path(lane, radii, ds)
    s = np.arange(len(xy)) * ds

    # Weave in the lane: a smooth lateral offset, with the heading following its slope.
    weave = 0.25 * _smooth_signal(rng, 30.0, 90.0)(s)
    slope = np.gradient(weave, ds)
    normal = np.stack([-np.sin(heading), np.cos(heading)], 1)
    xy = xy + weave[:, None] * normal
    heading = heading + np.arctan(slope)

    speed = _speed_profile(s, kappa, _smooth_signal(rng, 60.0, 250.0))
    frame_s = np.zeros(frames)
    for k in range(1, frames):
        frame_s[k] = frame_s[k - 1] + np.interp(frame_s[k - 1], s, speed) / FRAME_RATE_HZ
    if frame_s[-1] > s[-1]:
        raise RuntimeError(f"route too short: {s[-1]:.0f} m for {frame_s[-1]:.0f} m of driving")
    fx = np.interp(frame_s, s, xy[:, 0])
    fy = np.interp(frame_s, s, xy[:, 1])
    fh = np.interp(frame_s, s, heading)
    fv = np.interp(frame_s, s, speed)
    fk = np.interp(frame_s, s, kappa)

    t = np.arange(frames) / FRAME_RATE_HZ
    accel = np.gradient(fv, 1.0 / FRAME_RATE_HZ) if frames > 1 else np.zeros(1)
    pitch = np.deg2rad(0.35 * _smooth_signal(rng, 0.6, 4.0)(t) - 0.15 * np.clip(accel, -3, 3))
    roll = np.deg2rad(0.25 * _smooth_signal(rng, 0.6, 4.0)(t) + 0.2 * np.clip(fv**2 * fk, -3, 3))
    height = CAMERA_HEIGHT_M + 0.012 * _smooth_signal(rng, 0.5, 3.0)(t)

    T = np.tile(np.eye(4), (frames, 1, 1))
    T[:, :3, :3] = _camera_rotation(fh, pitch, roll)
    T[:, 0, 3], T[:, 1, 3], T[:, 2, 3] = fx, fy, height
    return Route(T_world_cam0=T, speed_mps=fv, heading=fh)


# ---------------------------------------------------------------------------------------------
# Objects
# ---------------------------------------------------------------------------------------------


class _Collector:
    """Accumulates primitives with their appearance rows while a world is being populated."""

    def __init__(self):
        self.boxes, self.box_app = [], []
        self.cylinders, self.cyl_app = [], []
        self.spheres, self.sph_app = [], []

    @staticmethod
    def _row(material, color_a, color_b=(0, 0, 0), params=(0, 0, 0, 0), seed=0.0):
        return [float(material), *color_a, *color_b, *params, seed]

    def box(self, lo, hi, material, color_a, color_b=(0, 0, 0), params=(0, 0, 0, 0), seed=0.0):
        self.boxes.append([*lo, *hi])
        self.box_app.append(self._row(material, color_a, color_b, params, seed))

    def cylinder(self, x, y, radius, z1, material, color_a, color_b=(0, 0, 0), seed=0.0):
        self.cylinders.append([x, y, radius, 0.0, z1])
        self.cyl_app.append(self._row(material, color_a, color_b, (0, 0, 0, 0), seed))

    def sphere(self, center, radius, material, color_a, color_b=(0, 0, 0), seed=0.0):
        self.spheres.append([*center, radius])
        self.sph_app.append(self._row(material, color_a, color_b, (0, 0, 0, 0), seed))

    def build(self) -> Primitives:
        def arr(rows, width):
            return np.array(rows, dtype=np.float64).reshape(-1, width)

        return Primitives(
            boxes=arr(self.boxes, 6),
            cylinders=arr(self.cylinders, 5),
            spheres=arr(self.spheres, 4),
            appearance=arr(self.box_app + self.cyl_app + self.sph_app, APPEARANCE_WIDTH),
        )


_BRICK_COLORS = [(0.55, 0.24, 0.16), (0.62, 0.33, 0.22), (0.45, 0.22, 0.17), (0.66, 0.45, 0.32), (0.5, 0.3, 0.25)]
_PLASTER_COLORS = [(0.82, 0.76, 0.62), (0.72, 0.72, 0.74), (0.86, 0.82, 0.72), (0.6, 0.66, 0.72), (0.8, 0.62, 0.5),
                   (0.7, 0.78, 0.66), (0.9, 0.88, 0.84)]
_PANEL_COLORS = [(0.58, 0.58, 0.56), (0.66, 0.64, 0.6), (0.5, 0.52, 0.55), (0.7, 0.7, 0.72)]
_GLASS_COLORS = [(0.16, 0.2, 0.25), (0.22, 0.25, 0.28), (0.12, 0.14, 0.18), (0.25, 0.3, 0.32)]
_CAR_COLORS = [(0.7, 0.08, 0.06), (0.1, 0.2, 0.55), (0.85, 0.85, 0.85), (0.6, 0.62, 0.64), (0.06, 0.06, 0.07),
               (0.1, 0.35, 0.15), (0.85, 0.7, 0.1), (0.35, 0.2, 0.12)]


def _pick(rng, palette, jitter=0.08):
    base = np.array(palette[rng.integers(len(palette))])
    return tuple(np.clip(base * rng.uniform(1 - jitter, 1 + jitter, 3), 0.02, 0.95))


def _add_building(c: _Collector, rng, lo, hi):
    style = rng.choice([Material.BRICK, Material.PLASTER, Material.PANEL], p=[0.4, 0.4, 0.2])
    palette = {Material.BRICK: _BRICK_COLORS, Material.PLASTER: _PLASTER_COLORS, Material.PANEL: _PANEL_COLORS}
    wall = _pick(rng, palette[style])
    glass = _pick(rng, _GLASS_COLORS)
    floor_h = rng.uniform(2.8, 3.6)
    spacing = rng.uniform(2.0, 4.0)
    params = (floor_h, spacing, spacing * rng.uniform(0.4, 0.7), rng.uniform(1.1, min(1.9, floor_h - 1.0)))
    c.box(lo, hi, style, wall, glass, params, rng.random())


def _add_car(c: _Collector, rng, center, along_x: bool):
    length, width = rng.uniform(3.9, 4.8), rng.uniform(1.7, 1.9)
    paint = _pick(rng, _CAR_COLORS, 0.05)
    seed = rng.random()

    def box(a0, a1, w, z0, z1, material, color, color_b=(0, 0, 0)):
        # a: along the street, w: half width across it.
        if along_x:
            lo, hi = (center[0] + a0, center[1] - w, z0), (center[0] + a1, center[1] + w, z1)
        else:
            lo, hi = (center[0] - w, center[1] + a0, z0), (center[0] + w, center[1] + a1, z1)
        c.box(lo, hi, material, color, color_b, (0, 0, 0, 0), seed)

    half = length / 2
    body_top = rng.uniform(0.95, 1.1)
    box(-half, half, width / 2, 0.3, body_top, Material.CAR_PAINT, paint)
    cabin = length * rng.uniform(0.45, 0.6)
    shift = rng.uniform(-0.25, 0.05) * length
    box(shift - cabin / 2, shift + cabin / 2, width / 2 - 0.1, body_top, body_top + rng.uniform(0.4, 0.55),
        Material.CAR_CABIN, paint, (0.1, 0.12, 0.14))
    tyre = (0.06, 0.06, 0.06)
    for axle in (-half + 0.85, half - 0.85):
        box(axle - 0.33, axle + 0.33, width / 2 - 0.05, 0.0, 0.62, Material.TYRE, tyre)


def _add_tree(c: _Collector, rng, x, y):
    trunk_h = rng.uniform(2.3, 3.2)
    crown = rng.uniform(1.3, 2.2)
    seed = rng.random()
    bark = _pick(rng, [(0.32, 0.24, 0.16), (0.4, 0.33, 0.25), (0.28, 0.26, 0.22)])
    leaves_a = _pick(rng, [(0.12, 0.3, 0.08), (0.18, 0.34, 0.1), (0.1, 0.24, 0.1)], 0.15)
    leaves_b = _pick(rng, [(0.35, 0.5, 0.15), (0.45, 0.5, 0.2), (0.3, 0.45, 0.2)], 0.15)
    c.cylinder(x, y, rng.uniform(0.14, 0.24), trunk_h + crown * 0.5, Material.BARK, bark, seed=seed)
    c.sphere((x, y, trunk_h + crown * 0.6), crown, Material.FOLIAGE, leaves_a, leaves_b, seed)


def _populate_side(c, rng, grid: StreetGrid, street: float, axis: int, inward: float, a0: float, a1: float,
                   s0: float, s1: float):
    """Fill one side of a block: buildings/walls/lots along the frontage, furniture on the sidewalk.

    Args:
        street: centre-line coordinate of the street this side faces, on axis ``axis`` (0 = x).
        inward: +1 or -1, the direction from the street into the block along ``axis``.
        a0, a1: frontage extent along the other axis (lots).
        s0, s1: street segment extent along the other axis (between the intersections' roads).
    """
    other = 1 - axis

    def point(across, along):
        p = [0.0, 0.0]
        p[axis], p[other] = across, along
        return p

    def add_box(across0, across1, along0, along1, z0, z1, add):
        lo, hi = [0.0, 0.0, z0], [0.0, 0.0, z1]
        lo[axis], hi[axis] = min(across0, across1), max(across0, across1)
        lo[other], hi[other] = along0, along1
        add(lo, hi)

    front = street + inward * grid.lot_inset
    row_setback = rng.uniform(0.0, 4.0)
    a = a0
    while a < a1 - 2.0:
        kind = rng.choice(3, p=[0.74, 0.13, 0.13])  # building, wall, open lot
        if kind == 0:
            width = min(rng.uniform(8.0, 24.0), a1 - a)
            setback = row_setback + rng.uniform(0.0, 1.5)
            depth = rng.uniform(8.0, 15.0)
            height = rng.uniform(5.0, 24.0) if rng.random() < 0.85 else rng.uniform(24.0, 40.0)
            add_box(front + inward * setback, front + inward * (setback + depth), a, a + width, 0.0, height,
                    lambda lo, hi: _add_building(c, rng, lo, hi))
            a += width + (0.0 if rng.random() < 0.6 else rng.uniform(0.5, 3.0))
        else:
            length = min(rng.uniform(6.0, 15.0), a1 - a)
            if kind == 1:
                setback = rng.uniform(0.0, 1.0)
                color = _pick(rng, [(0.55, 0.52, 0.48), (0.62, 0.58, 0.5), (0.45, 0.42, 0.4)])
                params = (rng.uniform(0.3, 0.6), rng.uniform(0.15, 0.3), 0, 0)
                add_box(front + inward * setback, front + inward * (setback + rng.uniform(0.3, 0.5)), a, a + length,
                        0.0, rng.uniform(1.0, 2.4),
                        lambda lo, hi: c.box(lo, hi, Material.STONE_WALL, color, (0, 0, 0), params, rng.random()))
            for along in np.arange(a + 2.0, a + length - 1.0, rng.uniform(4.0, 7.0)):
                if rng.random() < 0.6:
                    x, y = point(front + inward * rng.uniform(2.5, 6.0), along + rng.uniform(-1, 1))
                    _add_tree(c, rng, x, y)
            a += length

    # Street furniture on this side's sidewalk and parking lane, kept clear of intersections
    # (turning cars cut the corners there).
    margin = grid.road_half_width + 4.0
    lo, hi = s0 + margin, s1 - margin
    along = lo + rng.uniform(0.0, 10.0)
    while along < hi:
        x, y = point(street + inward * (grid.road_half_width + 0.5), along)
        c.cylinder(x, y, rng.uniform(0.09, 0.14), rng.uniform(6.0, 8.0), Material.METAL,
                   _pick(rng, [(0.45, 0.46, 0.48), (0.25, 0.27, 0.25), (0.55, 0.5, 0.4)]), seed=rng.random())
        along += rng.uniform(18.0, 32.0)
    along = lo + rng.uniform(0.0, 6.0)
    while along < hi:
        if rng.random() < 0.45:
            x, y = point(street + inward * (grid.road_half_width + grid.sidewalk_width * 0.6), along)
            _add_tree(c, rng, x, y)
        along += rng.uniform(8.0, 14.0)
    along = lo + 3.0
    while along < hi - 3.0:
        if rng.random() < 0.45:
            x, y = point(street + inward * (grid.road_half_width - 1.05), along)
            _add_car(c, rng, (x, y), along_x=(other == 0))
        along += rng.uniform(5.8, 7.5)


def _populate(grid: StreetGrid, route: Route, seed: int, sequence: str) -> Primitives:
    """Objects for every block within :data:`POPULATE_RADIUS_M` of the route."""
    c = _Collector()
    path = route.T_world_cam0[::5, :2, 3]
    X, Y = grid.x_lines, grid.y_lines
    e = grid.lot_inset
    for i in range(len(X) - 1):
        for j in range(len(Y) - 1):
            # Distance from the route to the block rectangle.
            dx = np.maximum(np.maximum(X[i] - path[:, 0], path[:, 0] - X[i + 1]), 0)
            dy = np.maximum(np.maximum(Y[j] - path[:, 1], path[:, 1] - Y[j + 1]), 0)
            if np.min(np.hypot(dx, dy)) > POPULATE_RADIUS_M:
                continue
            rng = _rng(seed, sequence, _STREAM_BLOCKS, i, j)
            # North-south frontages own the corners; east-west ones stop short of them.
            corner = 22.0
            _populate_side(c, rng, grid, X[i], 0, +1, Y[j] + e, Y[j + 1] - e, Y[j], Y[j + 1])
            _populate_side(c, rng, grid, X[i + 1], 0, -1, Y[j] + e, Y[j + 1] - e, Y[j], Y[j + 1])
            _populate_side(c, rng, grid, Y[j], 1, +1, X[i] + e + corner, X[i + 1] - e - corner, X[i], X[i + 1])
            _populate_side(c, rng, grid, Y[j + 1], 1, -1, X[i] + e + corner, X[i + 1] - e - corner, X[i], X[i + 1])
    return c.build()


def _make_look(rng: np.random.Generator):
    elevation = np.deg2rad(rng.uniform(30.0, 60.0))
    azimuth = rng.uniform(0, 2 * np.pi)
    sun = np.array([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)])
    sky = Sky(
        zenith=tuple(np.array([0.25, 0.45, 0.85]) * rng.uniform(0.85, 1.05)),
        horizon=tuple(np.array([0.75, 0.82, 0.9]) * rng.uniform(0.9, 1.05)),
        cloud=tuple(np.array([0.93, 0.93, 0.95]) * rng.uniform(0.85, 1.0)),
        cloud_cover=float(rng.uniform(0.2, 0.7)),
        cloud_scale=float(rng.uniform(0.6, 1.4)),
    )
    ground = np.array([
        _pick(rng, [(0.26, 0.26, 0.27), (0.3, 0.29, 0.28), (0.22, 0.23, 0.25)], 0.05),  # asphalt
        _pick(rng, [(0.6, 0.58, 0.55), (0.55, 0.55, 0.56), (0.62, 0.55, 0.48)], 0.05),  # sidewalk
        _pick(rng, [(0.2, 0.36, 0.12), (0.26, 0.38, 0.14)], 0.1),  # grass
        _pick(rng, [(0.42, 0.34, 0.24), (0.38, 0.33, 0.27)], 0.1),  # dirt
        (0.88, 0.88, 0.84) if rng.random() < 0.6 else (0.9, 0.75, 0.25),  # lane markings
    ])
    return sun, sky, ground


def build_route(seed: int, sequence: str, frames: int) -> Route:
    """The route of sequence ``sequence`` alone (no objects): cheap, for motion statistics."""
    return build_world(seed, sequence, frames, populate=False)[1]


def build_world(seed: int, sequence: str, frames: int, populate: bool = True) -> tuple[World, Route]:
    """The world and route of one sequence, fully determined by ``(seed, sequence, frames)``.

    The drive (turn points, speeds) is drawn for the requested length, so the first ``k``
    frames of a longer sequence are not guaranteed to equal a ``k``-frame sequence.

    Args:
        seed: non-negative integer.
        sequence: sequence name, e.g. ``"00"``.
        frames: number of frames (>= 1).
        populate: generate objects (set False to get only the route quickly).

    Returns:
        ``(world, route)``.
    """
    grid = make_street_grid(_rng(seed, sequence, _STREAM_GRID), frames * MAX_SPEED_MPS / FRAME_RATE_HZ + 400.0)
    route = make_route(grid, _rng(seed, sequence, _STREAM_ROUTE), frames)
    prims = _populate(grid, route, seed, sequence) if populate else _Collector().build()
    look_rng = _rng(seed, sequence, _STREAM_LOOK)
    sun, sky, ground = _make_look(look_rng)
    world = World(
        grid=grid,
        primitives=prims,
        sun_direction=sun,
        ambient=0.5,
        diffuse=0.6,
        sky=sky,
        ground_colors=ground,
        texture_seed=float(look_rng.random()),
    )
    return world, route


def exposure_schedule(seed: int, sequence: str, frames: int, amplitude: float) -> np.ndarray:
    """Per-frame exposure gains ``(frames,)``: ``exp(amplitude * f(t))`` with ``f`` smooth in [-1, 1].

    ``amplitude = 0`` gives exactly 1 everywhere (brightness constancy holds); e.g. 0.1 varies
    the exposure by up to about +-10 % over a few seconds, the same for both cameras of a frame.
    """
    if amplitude < 0:
        raise ValueError(f"exposure amplitude must be >= 0, got {amplitude}")
    if amplitude == 0:
        return np.ones(frames)
    t = np.arange(frames) / FRAME_RATE_HZ
    return np.exp(amplitude * _smooth_signal(_rng(seed, sequence, _STREAM_EXPOSURE), 1.0, 8.0)(t))
