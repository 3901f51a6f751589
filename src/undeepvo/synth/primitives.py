"""Solid objects of the synthetic world: yawed boxes, vertical cylinders and spheres.

Everything is in the world frame ``W`` (x east, y north, z up; metres). Boxes may be rotated
about the vertical (``yaw``), so buildings, walls and cars line curved roads; the renderer
intersects a ray with a box in the box's own frame (the ray rotated by ``-yaw``), where the
box is axis-aligned. Each object also has a texture height origin ``z_ref`` (its ground level),
so that windows, trims and tyres sit at the right heights on a sloped terrain.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np


class Material(IntEnum):
    """Surface kinds; each has its own procedural shader in :mod:`undeepvo.synth.render`."""

    GROUND = 0  # road, sidewalk or lot, chosen by position; only the terrain uses it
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

# Box columns: centre (x, y), yaw about z (radians), half sizes along the box's own x and y,
# bottom and top z, texture height origin.
BOX_WIDTH = 8
BOX_CX, BOX_CY, BOX_YAW, BOX_HX, BOX_HY, BOX_Z0, BOX_Z1, BOX_ZREF = range(BOX_WIDTH)
# Cylinder columns: axis (x, y), radius, bottom and top z, texture height origin.
CYLINDER_WIDTH = 6


@dataclass(frozen=True)
class Primitives:
    """A set of solid objects, in world coordinates.

    Attributes:
        boxes: ``(Nb, 8)`` ``(cx, cy, yaw, hx, hy, z0, z1, z_ref)``: a box of half sizes
            ``hx, hy`` along its own axes, whose x axis points at ``yaw`` (counter-clockwise
            from east), from ``z0`` to ``z1``.
        cylinders: ``(Nc, 6)`` vertical cylinders ``(x, y, radius, z0, z1, z_ref)``.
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
        if (self.boxes.shape[1:] != (BOX_WIDTH,) or self.cylinders.shape[1:] != (CYLINDER_WIDTH,)
                or self.spheres.shape[1:] != (4,)):
            raise ValueError(f"boxes, cylinders, spheres must be (N, {BOX_WIDTH}), (N, {CYLINDER_WIDTH}), (N, 4)")
        if self.appearance.shape != (n, APPEARANCE_WIDTH):
            raise ValueError(f"appearance must be ({n}, {APPEARANCE_WIDTH}), got {self.appearance.shape}")

    def __len__(self) -> int:
        return len(self.appearance)

    @classmethod
    def empty(cls) -> "Primitives":
        return cls(np.zeros((0, BOX_WIDTH)), np.zeros((0, CYLINDER_WIDTH)), np.zeros((0, 4)),
                   np.zeros((0, APPEARANCE_WIDTH)))

    def bounds(self) -> np.ndarray:
        """``(N, 6)`` axis-aligned bounds ``(xmin, ymin, zmin, xmax, ymax, zmax)``, appearance order."""
        b = self.boxes
        c, s = np.abs(np.cos(b[:, BOX_YAW])), np.abs(np.sin(b[:, BOX_YAW]))
        ex = c * b[:, BOX_HX] + s * b[:, BOX_HY]  # half extents of the rotated rectangle
        ey = s * b[:, BOX_HX] + c * b[:, BOX_HY]
        box = np.stack([b[:, 0] - ex, b[:, 1] - ey, b[:, BOX_Z0], b[:, 0] + ex, b[:, 1] + ey, b[:, BOX_Z1]], 1)
        c, s = self.cylinders, self.spheres
        x, y, r = c[:, 0], c[:, 1], c[:, 2]
        cyl = np.stack([x - r, y - r, c[:, 3], x + r, y + r, c[:, 4]], 1)
        sph = np.concatenate([s[:, :3] - s[:, 3:], s[:, :3] + s[:, 3:]], 1)
        return np.concatenate([box.reshape(-1, 6), cyl.reshape(-1, 6), sph.reshape(-1, 6)], 0)

    def corners(self) -> np.ndarray:
        """``(N, 8, 3)`` corners of every primitive's bounding volume, in appearance order.

        Boxes get their own (yawed) corners, cylinders and spheres those of their axis-aligned
        bounds. Corner ``i`` takes the upper value of axis ``b`` where bit ``b`` of ``i`` is set,
        so corners differing in one bit share an edge.
        """
        bits = ((np.arange(8)[:, None] >> np.arange(3)) & 1).astype(bool)  # (8, 3)
        b = self.boxes
        c, s = np.cos(b[:, BOX_YAW]), np.sin(b[:, BOX_YAW])
        lx = np.where(bits[:, 0], 1.0, -1.0)[None] * b[:, BOX_HX, None]  # (Nb, 8) in the box frame
        ly = np.where(bits[:, 1], 1.0, -1.0)[None] * b[:, BOX_HY, None]
        box = np.stack([b[:, 0, None] + c[:, None] * lx - s[:, None] * ly,
                        b[:, 1, None] + s[:, None] * lx + c[:, None] * ly,
                        np.where(bits[:, 2][None], b[:, BOX_Z1, None], b[:, BOX_Z0, None])], -1)
        rest = self.bounds()[len(b):]
        aabb = np.where(bits[None], rest[:, None, 3:], rest[:, None, :3])
        return np.concatenate([box.reshape(-1, 8, 3), aabb.reshape(-1, 8, 3)])

    @staticmethod
    def concatenate(parts: list) -> "Primitives":
        """All primitives of ``parts`` (boxes of every part first, then cylinders, then spheres)."""
        nb = [len(p.boxes) for p in parts]
        nc = [len(p.cylinders) for p in parts]
        app_b = [p.appearance[:b] for p, b in zip(parts, nb)]
        app_c = [p.appearance[b : b + c] for p, b, c in zip(parts, nb, nc)]
        app_s = [p.appearance[b + c :] for p, b, c in zip(parts, nb, nc)]
        return Primitives(
            boxes=np.concatenate([p.boxes for p in parts]).reshape(-1, BOX_WIDTH),
            cylinders=np.concatenate([p.cylinders for p in parts]).reshape(-1, CYLINDER_WIDTH),
            spheres=np.concatenate([p.spheres for p in parts]).reshape(-1, 4),
            appearance=np.concatenate(app_b + app_c + app_s).reshape(-1, APPEARANCE_WIDTH),
        )


def box_corners(centre, yaw: float, half_x: float, half_y: float) -> np.ndarray:
    """``(4, 2)`` footprint corners of a yawed box."""
    c, s = np.cos(yaw), np.sin(yaw)
    ax, ay = np.array([c, s]) * half_x, np.array([-s, c]) * half_y
    centre = np.asarray(centre, dtype=np.float64)
    return np.stack([centre - ax - ay, centre + ax - ay, centre + ax + ay, centre - ax + ay])


def footprint_samples(corners: np.ndarray, spacing: float = 1.0) -> np.ndarray:
    """Points every ``spacing`` metres or less along the edges of a polygon ``(M, 2)``."""
    pts = []
    for a, b in zip(corners, np.roll(corners, -1, 0)):
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / spacing)))
        u = np.arange(n)[:, None] / n
        pts.append(a + u * (b - a))
    return np.concatenate(pts)


class Collector:
    """Accumulates primitives with their appearance rows while a world is being populated."""

    def __init__(self):
        self.boxes, self.box_app = [], []
        self.cylinders, self.cyl_app = [], []
        self.spheres, self.sph_app = [], []

    @staticmethod
    def _row(material, color_a, color_b=(0, 0, 0), params=(0, 0, 0, 0), seed=0.0):
        return [float(material), *color_a, *color_b, *params, seed]

    def box(self, centre, yaw, half_x, half_y, z0, z1, z_ref, material, color_a, color_b=(0, 0, 0),
            params=(0, 0, 0, 0), seed=0.0):
        self.boxes.append([centre[0], centre[1], yaw, half_x, half_y, z0, z1, z_ref])
        self.box_app.append(self._row(material, color_a, color_b, params, seed))

    def cylinder(self, x, y, radius, z0, z1, z_ref, material, color_a, color_b=(0, 0, 0), seed=0.0):
        self.cylinders.append([x, y, radius, z0, z1, z_ref])
        self.cyl_app.append(self._row(material, color_a, color_b, (0, 0, 0, 0), seed))

    def sphere(self, center, radius, material, color_a, color_b=(0, 0, 0), seed=0.0):
        self.spheres.append([*center, radius])
        self.sph_app.append(self._row(material, color_a, color_b, (0, 0, 0, 0), seed))

    def build(self) -> Primitives:
        def arr(rows, width):
            return np.array(rows, dtype=np.float64).reshape(-1, width)

        return Primitives(
            boxes=arr(self.boxes, BOX_WIDTH),
            cylinders=arr(self.cylinders, CYLINDER_WIDTH),
            spheres=arr(self.spheres, 4),
            appearance=arr(self.box_app + self.cyl_app + self.sph_app, APPEARANCE_WIDTH),
        )


CAR_COLORS = [(0.7, 0.08, 0.06), (0.1, 0.2, 0.55), (0.85, 0.85, 0.85), (0.6, 0.62, 0.64), (0.06, 0.06, 0.07),
              (0.1, 0.35, 0.15), (0.85, 0.7, 0.1), (0.35, 0.2, 0.12)]


def pick_color(rng, palette, jitter=0.08):
    base = np.array(palette[rng.integers(len(palette))])
    return tuple(np.clip(base * rng.uniform(1 - jitter, 1 + jitter, 3), 0.02, 0.95))


@dataclass(frozen=True)
class CarShape:
    """A car as boxes in its own frame: rows ``(a0, a1, half_width, z0, z1, material)`` with ``a``
    along the car (forward positive) and heights above its ground; plus paint and a texture seed."""

    parts: tuple
    paint: tuple
    seed: float
    length: float
    width: float


def car_shape(rng: np.random.Generator) -> CarShape:
    """A random car body, cabin and two tyre boxes (4 boxes)."""
    length, width = rng.uniform(3.9, 4.8), rng.uniform(1.7, 1.9)
    paint = pick_color(rng, CAR_COLORS, 0.05)
    seed = float(rng.random())
    half = length / 2
    body_top = rng.uniform(0.95, 1.1)
    cabin = length * rng.uniform(0.45, 0.6)
    shift = rng.uniform(-0.25, 0.05) * length
    parts = [(-half, half, width / 2, 0.3, body_top, Material.CAR_PAINT),
             (shift - cabin / 2, shift + cabin / 2, width / 2 - 0.1, body_top, body_top + rng.uniform(0.4, 0.55),
              Material.CAR_CABIN)]
    for axle in (-half + 0.85, half - 0.85):
        parts.append((axle - 0.33, axle + 0.33, width / 2 - 0.05, 0.0, 0.62, Material.TYRE))
    return CarShape(parts=tuple(parts), paint=paint, seed=seed, length=length, width=width)


def add_car(c: Collector, shape: CarShape, centre, yaw: float, ground_z: float) -> None:
    """Place ``shape`` with its centre at ``centre`` (xy), facing ``yaw``, its wheels on ``ground_z``."""
    forward = np.array([np.cos(yaw), np.sin(yaw)])
    tyre = (0.06, 0.06, 0.06)
    for a0, a1, w, z0, z1, material in shape.parts:
        mid = np.asarray(centre, dtype=np.float64) + forward * (0.5 * (a0 + a1))
        color = tyre if material == Material.TYRE else shape.paint
        color_b = (0.1, 0.12, 0.14) if material == Material.CAR_CABIN else (0, 0, 0)
        c.box(mid, yaw, 0.5 * (a1 - a0), w, ground_z + z0, ground_z + z1, ground_z, material, color, color_b,
              (0, 0, 0, 0), shape.seed)
