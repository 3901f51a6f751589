"""The procedural driving world: a road network built around a planned route, what stands along
its roads, rolling terrain, other traffic, and the camera's trajectory.

Everything here is plain numpy and deterministic: the same ``(seed, sequence, frames)`` always
yields the same world and route, and different sequences get independent random streams.

World frame ``W`` (used by everything in :mod:`undeepvo.synth`, including
:func:`~undeepvo.synth.render.cast_rays`): x east, y north, z up; metres; the ground is the
terrain ``z = h(x, y)`` of :mod:`~undeepvo.synth.terrain`. Camera poses ``T_world_cam`` follow
the package camera convention (x right, y down, z forward), so ``T_world_cam[:3, 2]`` is the
viewing direction in ``W``. Time ``t`` is in seconds, frame ``k`` at ``k / FRAME_RATE_HZ``.

How a world is made (see :mod:`~undeepvo.synth.route` for the drive itself):

1. The route is planned first: stretches of city blocks, suburban bends and highway, with
   90-degree corners at junctions, red lights, lane changes, and a speed profile.
2. Roads: the route's road (its centreline a lane's width left of the car, with sharp corners
   at the junctions where the car turns), and side streets branching at every junction.
3. Buildings, walls, trees, lamp posts and parked cars line every road, oriented along it, and
   never stand on a road or in a lane any car drives (the clearance is checked against the whole
   road network and every lane, which may loop); dense in the city, open on the highway.
4. Terrain: long rolling waves (150 to 800 m) whose grade is at most 6.5 to 8.5 % anywhere;
   along a route it peaks at about 4 % (2 to 7 %). Objects stand on it with their base buried
   below its lowest point under them.
5. Traffic, in every other sequence: a car ahead, oncoming cars, cross traffic at red lights.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np

from undeepvo.synth.primitives import (  # noqa: F401  (re-exported: the world's public vocabulary)
    APP_COLOR_A,
    APP_COLOR_B,
    APP_MATERIAL,
    APP_PARAMS,
    APP_SEED,
    APPEARANCE_WIDTH,
    Collector,
    Material,
    Primitives,
    add_car,
    box_corners,
    car_shape,
    footprint_samples,
    pick_color,
)
from undeepvo.synth.roads import RoadNetwork, SegmentIndex, build_road_network
from undeepvo.synth.route import (  # noqa: F401
    CAMERA_HEIGHT_M,
    FRAME_RATE_HZ,
    HIGHWAY,
    PROFILES,
    SUBURBAN,
    URBAN,
    Route,
    RoutePlan,
    plan_route,
    route_from_plan,
    sequence_number,
    smooth_signal,
)
from undeepvo.synth.terrain import Terrain, make_terrain
from undeepvo.synth.traffic import Traffic, build_traffic

# Objects are generated within this distance of the drive, so anything the renderer could show
# (it culls objects at ~110 m) exists.
POPULATE_RADIUS_M = 140.0
SIDE_STREET_M = 160.0  # side streets end beyond the cull distance of any camera on the route
ROAD_MARGIN_M = 400.0  # the route's road is kept this far before the first and after the last frame
_LANE_CLEARANCE_M = 1.5  # lane centre to any object: half a car, its weave, and a margin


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
    """A complete scene: roads, terrain, static objects, moving vehicles, lighting and sky.

    Attributes:
        roads: the road network (also drives the ground's road / sidewalk / lot textures).
        terrain: the ground's height field.
        primitives: every static object.
        traffic: the moving vehicles (:meth:`dynamic_primitives` gives them at a time).
        sun_direction: ``(3,)`` unit vector towards the sun in ``W``.
        ambient, diffuse: Lambertian lighting, radiance = albedo * (ambient + diffuse * max(0, n.l)).
        sky: sky colours.
        ground_colors: ``(6, 3)`` asphalt, sidewalk, grass, dirt, lane-marking, gravel albedos.
        texture_seed: offset in [0, 1) into the shared noise tables for world-wide surfaces.
    """

    roads: RoadNetwork
    terrain: Terrain
    primitives: Primitives
    traffic: Traffic
    sun_direction: np.ndarray
    ambient: float
    diffuse: float
    sky: Sky
    ground_colors: np.ndarray
    texture_seed: float

    def dynamic_primitives(self, time: float) -> Primitives:
        """The moving vehicles at ``time`` (seconds) as boxes (empty for a world without traffic)."""
        return self.traffic.primitives(float(time), self.terrain)


# ---------------------------------------------------------------------------------------------
# Random streams
# ---------------------------------------------------------------------------------------------

(_STREAM_ROADS, _STREAM_ROUTE, _STREAM_LOOK, _STREAM_BLOCKS, _STREAM_EXPOSURE, _STREAM_TERRAIN, _STREAM_TRAFFIC,
 _STREAM_JITTER) = range(1, 9)


def _rng(seed: int, sequence: str, *stream: int) -> np.random.Generator:
    """Independent generator per ``(seed, sequence, stream...)``; stable across Python runs."""
    if seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed}")
    name_key = zlib.crc32(str(sequence).encode("utf-8"))
    return np.random.default_rng(np.random.SeedSequence([int(seed), name_key, *[int(s) for s in stream]]))


def has_traffic(seed: int, sequence: str) -> bool:
    """Whether a sequence has moving vehicles: every other sequence number (shifted by the seed)."""
    return (sequence_number(sequence) + int(seed)) % 2 == 1


# ---------------------------------------------------------------------------------------------
# Roads
# ---------------------------------------------------------------------------------------------


def _direction(theta) -> np.ndarray:
    return np.stack([np.cos(theta), np.sin(theta)], -1)


def _line_intersection(p0, d0, p1, d1) -> np.ndarray:
    """Intersection of the lines ``p0 + a d0`` and ``p1 + b d1``."""
    A = np.stack([d0, -d1], 1)
    a, _ = np.linalg.solve(A, p1 - p0)
    return p0 + a * d0


@dataclass(frozen=True)
class _Junction:
    centre: np.ndarray  # (2,) where the centrelines cross
    arms: list  # unit directions of the side streets leaving it
    through: np.ndarray | None  # direction of a street crossing the route here (cross traffic), if any
    profile: int
    along: float  # arc length on the route's road


def _route_road(plan: RoutePlan, first_s: float, last_s: float, tol: float = 0.03):
    """The route's road centreline as a polyline, with sharp corners where the car turns.

    The centreline is the lane centre shifted left by the lane offset; at each 90-degree corner
    the curved part is replaced by the intersection of the two straight streets, which is what
    makes the corner a junction. Curved parts are kept with a sagitta below ``tol`` metres.

    Returns:
        ``(points (M, 2), along_at_s, corners, edge_profile (M - 1,))``: ``along_at_s`` maps lane
        arc lengths to arc lengths on the polyline; ``corners`` maps each corner's ``(s0, s1)``
        to ``(vertex (2,), incoming direction (2,), outgoing direction (2,), vertex arc length)``.
    """
    s = plan.s
    sel = (s >= first_s) & (s <= last_s)
    left = np.stack([-np.sin(plan.lane_heading), np.cos(plan.lane_heading)], 1)
    centre = plan.lane_xy + plan.lane_offset * left
    # Keep samples at a spacing whose sagitta stays below tol (and at most 20 m).
    rate = np.maximum(np.sqrt(np.abs(plan.curvature) / (8 * tol)), 1 / 20.0)
    u = np.concatenate([[0.0], np.cumsum(rate[1:] * np.diff(s))])
    keep = np.concatenate([[True], np.floor(u[1:]) != np.floor(u[:-1])]) & sel
    idx = np.nonzero(sel)[0]
    keep[idx[0]] = keep[idx[-1]] = True
    vertices = []
    inside_corner = np.zeros(len(s), dtype=bool)
    for s0, s1 in plan.corners:
        i0, i1 = int(np.searchsorted(s, s0)) - 1, int(np.searchsorted(s, s1)) + 1
        if i0 < idx[0] or i1 > idx[-1]:
            continue
        d_in, d_out = _direction(plan.lane_heading[i0]), _direction(plan.lane_heading[i1])
        V = _line_intersection(centre[i0], d_in, centre[i1], d_out)
        inside_corner[i0 + 1 : i1] = True
        keep[i0] = keep[i1] = True
        vertices.append(((s0, s1), V, d_in, d_out))
    keep &= ~inside_corner
    points, s_of_point, profile = [], [], []
    corner_at = {int(np.searchsorted(s, key[0])) - 1: V for key, V, _, _ in vertices}
    for i in np.nonzero(keep)[0]:
        points.append(centre[i])
        s_of_point.append(s[i])
        profile.append(plan.profile[i])
        if i in corner_at:
            points.append(corner_at[i])
            s_of_point.append(np.nan)  # filled below
            profile.append(plan.profile[i])
    points = np.array(points)
    along = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    s_of_point = np.array(s_of_point)
    # A corner vertex takes the lane arc length of its junction (any value between its
    # neighbours keeps the map monotone).
    nan = np.isnan(s_of_point)
    s_of_point[nan] = 0.5 * (s_of_point[np.nonzero(nan)[0] - 1] + s_of_point[np.nonzero(nan)[0] + 1])

    def along_at_s(query):
        return np.interp(query, s_of_point, along)

    vertex_along = along[np.nonzero(nan)[0]]
    corners = {key: (V, d_in, d_out, a) for (key, V, d_in, d_out), a in zip(vertices, vertex_along)}
    return points, along_at_s, corners, np.array(profile[:-1])


def _build_roads(plan: RoutePlan, half_width: float, sidewalk: float, frame_s: np.ndarray):
    """Road network of a route: its own road plus side streets at every junction."""
    first_s = max(plan.s[0], frame_s[0] - ROAD_MARGIN_M)
    last_s = min(plan.s[-1], frame_s[-1] + ROAD_MARGIN_M)
    points, along_at_s, corners, edge_profile = _route_road(plan, first_s, last_s)
    route_junctions = []
    junctions = []
    for s_j, cross_left, cross_right, profile in plan.junctions:
        if not (first_s + 1.0 < s_j < last_s - 1.0):
            junctions.append(None)
            continue
        corner = next((c for (s0, s1), c in corners.items() if s0 < s_j < s1), None)
        if corner is not None:
            V, d_in, d_out, a = corner
            junctions.append(_Junction(V, [d_in, -d_out], d_out, profile, a))
        else:
            (xy,), (theta,) = plan.lane_point(np.array([s_j]))
            left = np.array([-np.sin(theta), np.cos(theta)])
            c = xy + plan.lane_offset * left
            arms = ([left] if cross_left else []) + ([-left] if cross_right else [])
            junctions.append(_Junction(c, arms, left if (cross_left and cross_right) else None, profile,
                                       float(along_at_s(s_j))))
        route_junctions.append(junctions[-1].along)
    lines, joints, opened, profiles = [points], [np.array(route_junctions)], [edge_profile == HIGHWAY], [edge_profile]
    for j in junctions:
        if j is None:
            continue
        for arm in j.arms:
            lines.append(np.stack([j.centre, j.centre + SIDE_STREET_M * arm]))
            joints.append(np.array([0.0]))
            opened.append(np.array([False]))
            profiles.append(np.array([j.profile]))
    network = build_road_network(lines, joints, opened, half_width, sidewalk)
    return network, lines, profiles, junctions


def _lane_lines(plan: RoutePlan, junctions, first_s: float, last_s: float) -> list:
    """Centre lines of every lane a car drives: the route (the car and the car ahead), the
    oncoming lane, and both lanes of every through street at a junction."""
    sel = (plan.s >= first_s) & (plan.s <= last_s)
    left = np.stack([-np.sin(plan.lane_heading), np.cos(plan.lane_heading)], 1)
    lines = [plan.ego_xy[sel][::8], (plan.lane_xy + 2 * plan.lane_offset * left)[sel][::8]]
    for j in junctions:
        if j is None or j.through is None:
            continue
        normal = np.array([-j.through[1], j.through[0]])
        for side in (-1, 1):
            a = j.centre + side * plan.lane_offset * normal
            lines.append(np.stack([a - SIDE_STREET_M * j.through, a + SIDE_STREET_M * j.through]))
    return lines


# ---------------------------------------------------------------------------------------------
# Objects
# ---------------------------------------------------------------------------------------------

_BRICK_COLORS = [(0.55, 0.24, 0.16), (0.62, 0.33, 0.22), (0.45, 0.22, 0.17), (0.66, 0.45, 0.32), (0.5, 0.3, 0.25)]
_PLASTER_COLORS = [(0.82, 0.76, 0.62), (0.72, 0.72, 0.74), (0.86, 0.82, 0.72), (0.6, 0.66, 0.72), (0.8, 0.62, 0.5),
                   (0.7, 0.78, 0.66), (0.9, 0.88, 0.84)]
_PANEL_COLORS = [(0.58, 0.58, 0.56), (0.66, 0.64, 0.6), (0.5, 0.52, 0.55), (0.7, 0.7, 0.72)]
_GLASS_COLORS = [(0.16, 0.2, 0.25), (0.22, 0.25, 0.28), (0.12, 0.14, 0.18), (0.25, 0.3, 0.32)]
_WALL_COLORS = [(0.55, 0.52, 0.48), (0.62, 0.58, 0.5), (0.45, 0.42, 0.4)]
_POLE_COLORS = [(0.45, 0.46, 0.48), (0.25, 0.27, 0.25), (0.55, 0.5, 0.4)]
_BURY_M = 0.3  # objects' bases go this far below the lowest ground point under them

# Per profile: probabilities of (building, wall, open lot) along a frontage, building heights,
# setbacks, tree density in open lots, and whether cars park at the curb.
_FRONTAGE = {
    URBAN: dict(p=(0.74, 0.13, 0.13), height=(5.0, 24.0), tall=(24.0, 40.0), setback=(0.0, 4.0), trees=0.6, parking=0.45),
    SUBURBAN: dict(p=(0.42, 0.16, 0.42), height=(4.0, 10.0), tall=(10.0, 16.0), setback=(1.0, 8.0), trees=0.7, parking=0.3),
    HIGHWAY: dict(p=(0.06, 0.04, 0.90), height=(4.0, 8.0), tall=(8.0, 12.0), setback=(8.0, 30.0), trees=0.45, parking=0.0),
}


class _Occupancy:
    """A 1 m raster of the ground that lot objects (buildings, walls) already cover."""

    def __init__(self, lo: np.ndarray, hi: np.ndarray, res: float = 1.0):
        self.lo, self.res = lo, res
        self.shape = tuple((np.ceil((hi - lo) / res).astype(int) + 1)[::-1])
        self.grid = np.zeros(self.shape, dtype=bool)

    def _cells(self, centre, yaw, half_x, half_y, grow: float):
        corners = box_corners(centre, yaw, half_x + grow, half_y + grow)
        i0 = np.floor((corners.min(0) - self.lo) / self.res).astype(int)
        i1 = np.floor((corners.max(0) - self.lo) / self.res).astype(int)
        i0, i1 = np.maximum(i0, 0), np.minimum(i1, np.array(self.shape[::-1]) - 1)
        if np.any(i1 < i0):
            return None
        gx, gy = np.meshgrid(np.arange(i0[0], i1[0] + 1), np.arange(i0[1], i1[1] + 1))
        pts = self.lo + (np.stack([gx, gy], -1) + 0.5) * self.res - centre
        c, s = np.cos(yaw), np.sin(yaw)
        lx, ly = pts[..., 0] * c + pts[..., 1] * s, -pts[..., 0] * s + pts[..., 1] * c
        inside = (np.abs(lx) <= half_x + grow) & (np.abs(ly) <= half_y + grow)
        return gy[inside], gx[inside]

    def free(self, centre, yaw, half_x, half_y) -> bool:
        cells = self._cells(centre, yaw, half_x, half_y, 0.5)
        return cells is None or not self.grid[cells].any()

    def mark(self, centre, yaw, half_x, half_y) -> None:
        cells = self._cells(centre, yaw, half_x, half_y, 0.0)
        if cells is not None:
            self.grid[cells] = True


class _Polyline:
    """Arc-length parametrisation of a polyline: points and unit tangents at any arc length."""

    def __init__(self, points: np.ndarray):
        self.points = points
        self.along = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
        d = np.diff(points, axis=0)
        self.tangent = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)

    @property
    def length(self) -> float:
        return float(self.along[-1])

    def edge(self, a) -> np.ndarray:
        return np.clip(np.searchsorted(self.along, a, side="right") - 1, 0, len(self.tangent) - 1)

    def at(self, a):
        """``(xy (..., 2), tangent (..., 2))`` at arc lengths ``a``."""
        a = np.asarray(a, dtype=np.float64)
        e = self.edge(a)
        return self.points[e] + (a - self.along[e])[..., None] * self.tangent[e], self.tangent[e]


class _Populator:
    """Places objects along every road of a world, checking clearance as it goes."""

    def __init__(self, roads: RoadNetwork, lanes: SegmentIndex, near: SegmentIndex, terrain: Terrain,
                 bounds: tuple):
        self.roads, self.lanes, self.near, self.terrain = roads, lanes, near, terrain
        self.c = Collector()
        self.occupancy = _Occupancy(*bounds)

    def _clear(self, corners: np.ndarray, road_clearance: float) -> bool:
        pts = footprint_samples(corners, 1.0)
        return bool(self.roads.clearance(pts).min() >= road_clearance
                    and self.lanes.distance(pts).min() >= _LANE_CLEARANCE_M)

    def _base(self, corners: np.ndarray) -> float:
        pts = footprint_samples(corners, 4.0)
        return float(self.terrain.height(np.vstack([pts, corners.mean(0)])).min()) - _BURY_M

    def lot_box(self, centre, yaw, half_x, half_y, height, add) -> bool:
        """A building or wall: placed (``add(z0, z1, z_ref)``) if clear of roads, lanes and other lots."""
        corners = box_corners(centre, yaw, half_x, half_y)
        if not self._clear(corners, self.roads.lot_inset - 0.05):
            return False
        if not self.occupancy.free(centre, yaw, half_x, half_y):
            return False
        self.occupancy.mark(centre, yaw, half_x, half_y)
        base = self._base(corners)
        add(base, base + _BURY_M + height, base)
        return True

    def tree(self, rng, xy, road_clearance: float) -> None:
        xy = np.asarray(xy, dtype=np.float64)
        if self.roads.clearance(xy[None])[0] < road_clearance or self.lanes.distance(xy[None])[0] < 2.5:
            return
        if not self.occupancy.free(xy, 0.0, 0.3, 0.3):
            return
        ground = float(self.terrain.height(xy))
        trunk_h = rng.uniform(2.3, 3.2)
        crown = rng.uniform(1.3, 2.2)
        seed = rng.random()
        bark = pick_color(rng, [(0.32, 0.24, 0.16), (0.4, 0.33, 0.25), (0.28, 0.26, 0.22)])
        leaves_a = pick_color(rng, [(0.12, 0.3, 0.08), (0.18, 0.34, 0.1), (0.1, 0.24, 0.1)], 0.15)
        leaves_b = pick_color(rng, [(0.35, 0.5, 0.15), (0.45, 0.5, 0.2), (0.3, 0.45, 0.2)], 0.15)
        radius = rng.uniform(0.14, 0.24)
        self.c.cylinder(xy[0], xy[1], radius, ground - _BURY_M, ground + trunk_h + crown * 0.5, ground, Material.BARK,
                        bark, seed=seed)
        self.c.sphere((xy[0], xy[1], ground + trunk_h + crown * 0.6), crown, Material.FOLIAGE, leaves_a, leaves_b, seed)

    def pole(self, rng, xy) -> None:
        if self.roads.clearance(xy[None])[0] < self.roads.half_width + 0.25 or self.lanes.distance(xy[None])[0] < 2.0:
            return
        ground = float(self.terrain.height(xy))
        self.c.cylinder(xy[0], xy[1], rng.uniform(0.09, 0.14), ground - _BURY_M, ground + rng.uniform(6.0, 8.0), ground,
                        Material.METAL, pick_color(rng, _POLE_COLORS), seed=rng.random())

    def parked_car(self, rng, xy, yaw: float, to_junction: float) -> None:
        shape = car_shape(rng)
        if to_junction < self.roads.half_width + 6.0:
            return
        corners = box_corners(xy, yaw, shape.length / 2, shape.width / 2)
        # Its own road's centreline is half_width - 1.05 away; any other road must be no closer.
        if not self._clear(corners, self.roads.half_width - 2.05):
            return
        ground = float(self.terrain.height(np.vstack([corners, xy[None]])).min()) - 0.02
        add_car(self.c, shape, xy, yaw, ground)


def _add_building(p: _Populator, rng, centre, yaw, half_x, half_y, height) -> bool:
    style = rng.choice([Material.BRICK, Material.PLASTER, Material.PANEL], p=[0.4, 0.4, 0.2])
    palette = {Material.BRICK: _BRICK_COLORS, Material.PLASTER: _PLASTER_COLORS, Material.PANEL: _PANEL_COLORS}
    wall = pick_color(rng, palette[style])
    glass = pick_color(rng, _GLASS_COLORS)
    floor_h = rng.uniform(2.8, 3.6)
    spacing = rng.uniform(2.0, 4.0)
    params = (floor_h, spacing, spacing * rng.uniform(0.4, 0.7), rng.uniform(1.1, min(1.9, floor_h - 1.0)))
    seed = rng.random()
    return p.lot_box(centre, yaw, half_x, half_y, height,
                     lambda z0, z1, zr: p.c.box(centre, yaw, half_x, half_y, z0, z1, zr, style, wall, glass, params,
                                                seed))


def _populate_side(p: _Populator, rng, line: _Polyline, edge_profile: np.ndarray, side: int) -> None:
    """Frontage (buildings, walls, open lots with trees) and street furniture on one side of a road.

    ``side``: +1 for the left of the road's direction, -1 for the right.
    """
    roads = p.roads

    def frame(a):
        xy, tangent = line.at(a)
        normal = side * np.array([-tangent[1], tangent[0]])  # pointing away from the road, this side
        return xy, tangent, normal

    # Which stretches of the road are within reach of the drive, every 2 m (one query).
    samples = np.arange(0.0, line.length + 2.0, 2.0)
    reach = np.isfinite(p.near.distance(line.at(samples)[0]))

    def near(a) -> bool:
        return bool(reach[min(int(round(a / 2.0)), len(reach) - 1)])

    a = 0.0
    while a < line.length - 2.0:
        if not near(a):
            a += 10.0
            continue
        style = _FRONTAGE[int(edge_profile[line.edge(a)])]
        kind = rng.choice(3, p=style["p"])
        if kind == 0:
            width = min(rng.uniform(8.0, 24.0), line.length - a)
            setback = rng.uniform(*style["setback"])
            depth = rng.uniform(8.0, 15.0)
            height = rng.uniform(*style["height"]) if rng.random() < 0.85 else rng.uniform(*style["tall"])
            xy, tangent, normal = frame(a + width / 2)
            centre = xy + normal * (roads.lot_inset + setback + depth / 2)
            if not _add_building(p, rng, centre, np.arctan2(tangent[1], tangent[0]), width / 2, depth / 2, height):
                width = 3.0  # blocked (a junction, another road, a lot taken): try again a little further
            a += width + (0.0 if rng.random() < 0.6 else rng.uniform(0.5, 3.0))
        else:
            length = min(rng.uniform(6.0, 15.0), line.length - a)
            if kind == 1:
                xy, tangent, normal = frame(a + length / 2)
                thick = rng.uniform(0.3, 0.5)
                centre = xy + normal * (roads.lot_inset + rng.uniform(0.0, 1.0) + thick / 2)
                color = pick_color(rng, _WALL_COLORS)
                params = (rng.uniform(0.3, 0.6), rng.uniform(0.15, 0.3), 0, 0)
                seed, yaw = rng.random(), np.arctan2(tangent[1], tangent[0])
                p.lot_box(centre, yaw, length / 2, thick / 2, rng.uniform(1.0, 2.4),
                          lambda z0, z1, zr: p.c.box(centre, yaw, length / 2, thick / 2, z0, z1, zr,
                                                     Material.STONE_WALL, color, (0, 0, 0), params, seed))
            for along in np.arange(a + 2.0, a + length - 1.0, rng.uniform(4.0, 7.0)):
                if rng.random() < style["trees"]:
                    xy, _, normal = frame(along + rng.uniform(-1, 1))
                    p.tree(rng, xy + normal * (roads.lot_inset + rng.uniform(2.5, 6.0 + style["setback"][1] / 3)),
                           roads.lot_inset + 1.0)
            a += length

    # Street furniture: lamp posts and trees on the sidewalk, parked cars at the curb.
    step = line.length
    along = rng.uniform(0.0, 10.0)
    while along < step:
        if near(along):
            xy, _, normal = frame(along)
            p.pole(rng, xy + normal * (roads.half_width + 0.5))
        along += rng.uniform(18.0, 32.0) * (2.0 if edge_profile[line.edge(along)] == HIGHWAY else 1.0)
    along = rng.uniform(0.0, 6.0)
    while along < step:
        if near(along) and edge_profile[line.edge(along)] != HIGHWAY and rng.random() < 0.45:
            xy, _, normal = frame(along)
            p.tree(rng, xy + normal * (roads.half_width + roads.sidewalk_width * 0.6), roads.half_width + 0.3)
        along += rng.uniform(8.0, 14.0)
    along = 3.0
    while along < step - 3.0:
        style = _FRONTAGE[int(edge_profile[line.edge(along)])]
        if near(along) and rng.random() < style["parking"]:
            xy, tangent, normal = frame(along)
            car_xy = xy + normal * (roads.half_width - 1.05)
            hit = roads.index.nearest(car_xy[None])
            seg = int(hit["segment"][0])
            to_junction = np.inf if seg < 0 else min(hit["along"][0] - roads.junction_before[seg],
                                                      roads.junction_after[seg] - hit["along"][0])
            yaw = np.arctan2(tangent[1], tangent[0]) + (0.0 if side < 0 else np.pi)  # parked with the traffic
            p.parked_car(rng, car_xy, yaw, to_junction)
        along += rng.uniform(5.8, 7.5)


def _populate(roads: RoadNetwork, lines: list, profiles: list, lanes: SegmentIndex, drive_xy: np.ndarray,
              terrain: Terrain, seed: int, sequence: str) -> Primitives:
    """Objects along every road within :data:`POPULATE_RADIUS_M` of the drive."""
    near = SegmentIndex.build([drive_xy], radius=POPULATE_RADIUS_M, cell=20.0)
    lo = drive_xy.min(0) - POPULATE_RADIUS_M - 60.0
    hi = drive_xy.max(0) + POPULATE_RADIUS_M + 60.0
    p = _Populator(roads, lanes, near, terrain, (lo, hi))
    for i, (points, edge_profile) in enumerate(zip(lines, profiles)):
        line = _Polyline(points)
        for side_index, side in enumerate((-1, 1)):
            _populate_side(p, _rng(seed, sequence, _STREAM_BLOCKS, i, side_index), line, edge_profile, side)
    return p.c.build()


# ---------------------------------------------------------------------------------------------
# Look and world
# ---------------------------------------------------------------------------------------------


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
        pick_color(rng, [(0.26, 0.26, 0.27), (0.3, 0.29, 0.28), (0.22, 0.23, 0.25)], 0.05),  # asphalt
        pick_color(rng, [(0.6, 0.58, 0.55), (0.55, 0.55, 0.56), (0.62, 0.55, 0.48)], 0.05),  # sidewalk
        pick_color(rng, [(0.2, 0.36, 0.12), (0.26, 0.38, 0.14)], 0.1),  # grass
        pick_color(rng, [(0.42, 0.34, 0.24), (0.38, 0.33, 0.27)], 0.1),  # dirt
        (0.88, 0.88, 0.84) if rng.random() < 0.6 else (0.9, 0.75, 0.25),  # lane markings
        pick_color(rng, [(0.48, 0.45, 0.4), (0.42, 0.41, 0.38)], 0.05),  # gravel shoulder
    ])
    return sun, sky, ground


def _leader(seed: int, sequence: str):
    """``(lead_s, gap_m)`` of the car ahead, or None (decided before the route: it stops the car earlier)."""
    if not has_traffic(seed, sequence):
        return None
    rng = _rng(seed, sequence, _STREAM_TRAFFIC, 0)
    return (float(rng.uniform(1.2, 2.5)), float(rng.uniform(7.0, 10.0))) if rng.random() < 0.6 else None


def _plan(seed: int, sequence: str, frames: int):
    if frames < 1:
        raise ValueError(f"frames must be >= 1, got {frames}")
    road_rng = _rng(seed, sequence, _STREAM_ROADS)
    half_width, sidewalk = float(road_rng.uniform(6.6, 7.6)), float(road_rng.uniform(2.5, 4.0))
    leader = _leader(seed, sequence)
    gap = 0.0 if leader is None else leader[1] + 2.0
    plan = plan_route(lambda attempt: _rng(seed, sequence, _STREAM_ROUTE, attempt), seed, sequence, max(frames, 2),
                      half_width, stop_gap=gap)
    terrain = make_terrain(_rng(seed, sequence, _STREAM_TERRAIN), float(road_rng.uniform(0.065, 0.085)))
    route = route_from_plan(plan, terrain, _rng(seed, sequence, _STREAM_JITTER))
    if frames == 1:
        route = Route(route.T_world_cam0[:1], route.speed_mps[:1], route.heading[:1], route.profile[:1])
    return plan, terrain, route, (half_width, sidewalk), leader


def build_route(seed: int, sequence: str, frames: int) -> Route:
    """The route of sequence ``sequence`` alone (no roads, objects or traffic): cheap, for statistics."""
    return _plan(seed, sequence, frames)[2]


def build_world(seed: int, sequence: str, frames: int, populate: bool = True) -> tuple[World, Route]:
    """The world and route of one sequence, fully determined by ``(seed, sequence, frames)``.

    The drive is planned for the requested length, so the first ``k`` frames of a longer
    sequence are not guaranteed to equal a ``k``-frame sequence.

    Args:
        seed: non-negative integer.
        sequence: sequence name, e.g. ``"00"``.
        frames: number of frames (>= 1).
        populate: generate objects and traffic (set False for roads, terrain and route only).

    Returns:
        ``(world, route)``.
    """
    plan, terrain, route, (half_width, sidewalk), leader = _plan(seed, sequence, frames)
    frame_s = plan.frame_s[: len(route)]
    roads, lines, profiles, junctions = _build_roads(plan, half_width, sidewalk, frame_s)
    prims, traffic = Primitives.empty(), Traffic.none()
    if populate:
        first_s, last_s = max(plan.s[0], frame_s[0] - ROAD_MARGIN_M), min(plan.s[-1], frame_s[-1] + ROAD_MARGIN_M)
        lanes = SegmentIndex.build(_lane_lines(plan, junctions, first_s, last_s), radius=4.0)
        drive_xy = route.T_world_cam0[:, :2, 3]
        drive_xy = np.vstack([drive_xy[::5], drive_xy[-1:]])
        prims = _populate(roads, lines, profiles, lanes, drive_xy, terrain, seed, sequence)
        if has_traffic(seed, sequence):
            cross = []
            for s_stop, t0, t1, j in plan.stops:
                junction = junctions[j] if j < len(junctions) else None
                if junction is not None and junction.through is not None and t0 < len(route) / FRAME_RATE_HZ:
                    cross.append((junction.centre, junction.through, t0, t1))
            traffic = build_traffic(plan, cross, _rng(seed, sequence, _STREAM_TRAFFIC, 1), len(route), leader)
    look_rng = _rng(seed, sequence, _STREAM_LOOK)
    sun, sky, ground = _make_look(look_rng)
    world = World(
        roads=roads,
        terrain=terrain,
        primitives=prims,
        traffic=traffic,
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
    return np.exp(amplitude * smooth_signal(_rng(seed, sequence, _STREAM_EXPOSURE), 1.0, 8.0)(t))
