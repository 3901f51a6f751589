"""Ray-cast renderer for the synthetic world: exact z-depth, moving-object masks and
view-consistent shading; and :func:`cast_rays`, the same intersections for any rays (a lidar).

Pipeline for a set of views (e.g. the two cameras of a stereo frame) at one time ``t``:

1. One ray per pixel centre, ``d = R_world_cam K^-1 [u, v, 1]``; because ``d`` has camera-z 1,
   the ray parameter ``t`` of a hit *is* the hit's z-depth.
2. The scene: the world's static primitives plus its moving vehicles at time ``t``.
3. Culling and binning: every primitive within :data:`CULL_DISTANCE_M` of a view is projected
   (its axis-aligned bounding box, clipped at the near plane) to a pixel rectangle, which lists
   it in the ``TILE x TILE`` screen tiles it may cover. Only (tile, primitive) pairs are
   intersected, so the cost scales with depth complexity, not with the number of objects.
4. Closed-form intersections, all pairs at once in float32: a slab test in each yawed box's own
   frame (the ray rotated by ``-yaw``), quadratics for vertical cylinders (and their top caps)
   and spheres; the nearest hit per ray is a ``scatter_reduce('amin')`` over
   ``(t_bits << 32) | primitive`` keys, which carries the winner. The terrain is intersected
   last, only up to the nearest object, by the root finder of :mod:`~undeepvo.synth.terrain`.
5. Shading: procedural textures defined on the surfaces (in each box's own frame, so they
   follow its yaw; on the ground, from the nearest road's offset and arc length), band-limited
   by the pixel footprint (noise octaves above the footprint's Nyquist rate fade to their mean;
   stripes, bricks, windows and lane markings are box-filtered analytically), lit by a fixed sun
   with a Lambertian model, so a surface point has the same radiance in every view. The sky's
   radiance depends only on the ray direction.

Everything is vectorised over all pixels of all views. Shapes: ``(V, H, W)`` for views, ``(n,)``
for a flat set of rays or surface points, ``(P, T2)`` for (tile, primitive) pairs x tile pixels.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from undeepvo.geometry.camera import Camera
from undeepvo.synth.primitives import APP_COLOR_A, APP_COLOR_B, APP_MATERIAL, APP_PARAMS, APP_SEED, Material, Primitives
from undeepvo.synth.roads import RoadTensors, nearest_road, road_tensors
from undeepvo.synth.terrain import TERRAIN_RANGE_M, TerrainTensors, intersect_terrain, terrain_normals, terrain_tensors
from undeepvo.synth.world import World

TILE = 8  # screen tile side in pixels for binning
NEAR_M = 0.05  # near plane for binning; nothing in the world comes this close to a camera
CULL_DISTANCE_M = 110.0  # beyond the 80 m depth cap, so pop-in only ever happens there
COS_FLOOR = 0.2  # grazing-angle limit of the footprint stretch (a crude anisotropic filter)
# Width (in pixel footprints) of the box filter on sharp patterns (window frames, stripes,
# joints). A little wider than one pixel, like real optics: resampling during warping then
# reproduces edges much better, while the edge's integrated gradient (what a wrong depth
# misaligns) stays the same.
EDGE_FILTER_PX = 1.75
_NO_HIT = (0x7F800000 << 32) | 0xFFFFFFFF  # key of (t = +inf, primitive = none)

# ---------------------------------------------------------------------------------------------
# Band-limited procedural texture primitives
# ---------------------------------------------------------------------------------------------

_NOISE_CELLS = 64  # value-noise lattice cells per period
_NOISE_TEXELS = 256  # texels per period (4 per cell, bicubically interpolated)
_GOLDEN_ANGLE = math.pi * (3.0 - math.sqrt(5.0))


@functools.lru_cache(maxsize=1)
def noise_table() -> torch.Tensor:
    """``(1, 1, 513, 513)`` smooth periodic value noise (zero mean, unit variance), two periods wide.

    A random 64 x 64 lattice is bicubically upsampled x4 with circular padding. Two periods per
    axis let a coordinate ``c`` (in periods) be looked up as ``grid = frac(c)`` in (-1, 1) with
    ``align_corners=True``: texel ``256 * (grid + 1)`` holds the noise at ``256 * c`` mod 256.
    """
    gen = torch.Generator().manual_seed(20180521)
    lattice = torch.rand(1, 1, _NOISE_CELLS, _NOISE_CELLS, generator=gen, dtype=torch.float64)
    padded = F.pad(lattice, (2, 2, 2, 2), mode="circular")
    up = F.interpolate(padded, scale_factor=4, mode="bicubic", align_corners=False)
    period = up[..., 8 : 8 + _NOISE_TEXELS, 8 : 8 + _NOISE_TEXELS]  # away from the padding's reach
    period = (period - period.mean()) / period.std()
    table = F.pad(period.repeat(1, 1, 2, 2), (0, 1, 0, 1), mode="circular")
    return table.float().contiguous()


@functools.lru_cache(maxsize=1)
def _hash_table() -> torch.Tensor:
    """``(65536,)`` uniform random floats in [0, 1) for :func:`hash01`."""
    return torch.rand(65536, generator=torch.Generator().manual_seed(7))


@functools.lru_cache(maxsize=64)
def _octaves(base_frequency: float, octaves: int, gain: float):
    """Constant tensors of a noise spectrum (cached).

    Returns:
        ``(M (2, 2O), shift (2O,), seed_dir (2O,), freq4 (O,), amp (O,), norm)``: table
        coordinates (in periods) of octave ``k`` are columns ``2k, 2k+1`` of
        ``uv @ M + shift + offset * seed_dir``. Octaves double in frequency, are rotated by the
        golden angle so their lattices do not line up, and shifted to be independent.
        ``freq4 = 4 * frequency`` feeds the fade weights; ``norm`` makes the sum unit-variance.
    """
    M = torch.zeros(2, 2 * octaves, dtype=torch.float64)
    shift = torch.zeros(2 * octaves, dtype=torch.float64)
    seed_dir = torch.zeros(2 * octaves, dtype=torch.float64)
    freq = base_frequency * 2.0 ** torch.arange(octaves, dtype=torch.float64)
    for k in range(octaves):
        scale = freq[k] / _NOISE_CELLS  # periods per metre
        c, s = math.cos(k * _GOLDEN_ANGLE), math.sin(k * _GOLDEN_ANGLE)
        M[0, 2 * k], M[1, 2 * k] = c * scale, -s * scale
        M[0, 2 * k + 1], M[1, 2 * k + 1] = s * scale, c * scale
        shift[2 * k], shift[2 * k + 1] = (k * 0.2713) % 1.0, (k * 0.4619) % 1.0
        seed_dir[2 * k], seed_dir[2 * k + 1] = 1.0, 0.61
    amp = gain ** torch.arange(octaves, dtype=torch.float64)
    norm = float(amp.square().sum().sqrt())
    return M.float(), shift.float(), seed_dir.float(), (4.0 * freq).float(), amp.float(), norm


def fbm(uv: torch.Tensor, footprint: torch.Tensor, base_frequency: float, octaves: int, gain: float = 0.55,
        offset: torch.Tensor | float = 0.0) -> torch.Tensor:
    """Fractal value noise on a surface, with octaves finer than the pixel footprint faded out.

    An octave of ``f`` lattice cells per metre has full weight up to 0.25 cells per footprint and
    fades linearly to zero at 0.5 (its Nyquist rate); faded octaves contribute their mean, 0.

    Args:
        uv: ``(n, 2)`` surface coordinates in metres.
        footprint: ``(n,)`` pixel footprint on the surface in metres.
        base_frequency: lattice cells per metre of the coarsest octave; each octave doubles it.
        octaves: number of octaves.
        gain: amplitude ratio between consecutive octaves.
        offset: ``(n,)`` or scalar in [0, 1): shifts the pattern, to decorrelate objects.

    Returns:
        ``(n,)`` zero-mean noise, standard deviation about 1 where nothing is faded.
    """
    n = uv.shape[0]
    if n == 0:
        return uv.new_zeros(0)
    M, shift, seed_dir, freq4, amp, norm = _octaves(float(base_frequency), int(octaves), float(gain))
    live = int((freq4 * float(footprint.min()) < 2.0).sum())  # octaves some point still resolves
    if live == 0:
        return uv.new_zeros(n)
    cols = 2 * live
    if isinstance(offset, torch.Tensor):
        coords = torch.addmm(shift[:cols], uv, M[:, :cols]).addcmul_(offset[:, None], seed_dir[:cols])
    else:
        coords = torch.addmm(shift[:cols] + offset * seed_dir[:cols], uv, M[:, :cols])
    grid = coords.frac_().view(1, n, live, 2)
    samples = F.grid_sample(noise_table(), grid, mode="bilinear", align_corners=True)[0, 0]  # (n, live)
    weight = (2.0 - footprint[:, None] * freq4[:live]).clamp_(0.0, 1.0).mul_(amp[:live] / norm)
    return (samples * weight).sum(1)


def fade(footprint: torch.Tensor, feature_size) -> torch.Tensor:
    """Weight in [0, 1] of a detail of ``feature_size`` metres: 1 when resolved, 0 past Nyquist."""
    return (2.0 - 4.0 * footprint / feature_size).clamp_(0.0, 1.0)


def interval_coverage(x: torch.Tensor, a, b, width: torch.Tensor) -> torch.Tensor:
    """Fraction of the pixel footprint ``[x - w/2, x + w/2]`` that lies inside ``[a, b]``.

    ``a`` and ``b`` may be floats or tensors broadcastable to ``x``; ``width`` must be positive.
    """
    half = width * 0.5
    lo = torch.clamp(x - half, min=a)
    hi = torch.clamp(x + half, max=b)
    return ((hi - lo) / width).clamp_(0.0, 1.0)


def pulse_coverage(x: torch.Tensor, period, start, stop, width: torch.Tensor) -> torch.Tensor:
    """Box-filtered periodic pulses: the footprint's coverage by ``[start + kP, stop + kP)``.

    Exact for any footprint, so the pattern fades smoothly to its duty cycle when it gets too
    fine. In units of periods the pulse train's integral is ``F(z) = duty z + g(frac(z))`` with
    ``g(f) = clamp(f - start, 0, duty) - duty f`` periodic, so the coverage of ``[y - h, y + h]``
    is ``duty + (g(frac(y + h)) - g(frac(y - h))) / 2h``.

    All arguments broadcast together (floats or tensors), which lets a caller evaluate several
    patterns in one call, e.g. ``x`` of shape ``(2, n)`` for two coordinates.

    Returns:
        Coverage in [0, 1], with the broadcast shape of the arguments.
    """
    y = x / period
    y = y - torch.floor(y)  # small arguments keep float32 precise far from the origin
    half = width / (2 * period)
    s, duty = start / period, (stop - start) / period
    shape = torch.broadcast_shapes(y.shape, half.shape, *(t.shape for t in (s, duty) if isinstance(t, torch.Tensor)))
    f = torch.stack([(y + half).expand(shape), (y - half).expand(shape)])  # both ends of the footprint
    f = f - torch.floor(f)
    g = (f - s).clamp_(min=0.0)
    g = (g.clamp_(max=duty) if isinstance(duty, float) else torch.minimum(g, duty)) - f * duty
    return ((g[0] - g[1]) / (2 * half) + duty).clamp_(0.0, 1.0)


def hash01(a: torch.Tensor, b: torch.Tensor, seed: torch.Tensor | float = 0.0) -> torch.Tensor:
    """Pseudo-random values in [0, 1) for integer-valued cells ``(a, b)`` (period 256 each), per seed."""
    row = torch.floor(a + seed * 9973.0).to(torch.int64).bitwise_and_(255)
    col = torch.floor(b + seed * 7919.0).to(torch.int64).bitwise_and_(255)
    return _hash_table()[row * 256 + col]


# ---------------------------------------------------------------------------------------------
# Surfaces and materials
# ---------------------------------------------------------------------------------------------


@dataclass
class Surface:
    """Visible surface points and everything their shaders need; every field has length ``n``.

    Positions are in the texture frame of the object hit: for a box its own frame (x along its
    yaw, y across, z above its ground level ``z_ref``), so that textures follow its faces; for
    cylinders and spheres world x, y and the height above their ground level.

    Attributes:
        p: ``(n, 3)`` position. normal: ``(n, 3)`` unit normal, in the same frame.
        footprint: ``(n,)`` pixel footprint on the surface (metres, > 0).
        app: ``(n, 12)`` appearance rows (see :mod:`undeepvo.synth.primitives`).
        lo, hi: ``(n, 3)`` bounds of the primitive hit, in the same frame (for boxes, the box).
    """

    p: torch.Tensor
    normal: torch.Tensor
    footprint: torch.Tensor
    app: torch.Tensor
    lo: torch.Tensor
    hi: torch.Tensor

    def slice(self, start: int, stop: int) -> "Surface":
        return Surface(self.p[start:stop], self.normal[start:stop], self.footprint[start:stop],
                       self.app[start:stop], self.lo[start:stop], self.hi[start:stop])

    @property
    def color_a(self) -> torch.Tensor:
        return self.app[:, APP_COLOR_A]

    @property
    def color_b(self) -> torch.Tensor:
        return self.app[:, APP_COLOR_B]

    def param(self, i: int) -> torch.Tensor:
        return self.app[:, APP_PARAMS.start + i]

    @property
    def seed(self) -> torch.Tensor:
        return self.app[:, APP_SEED]


def _face_coords(s: Surface):
    """Coordinates on axis-aligned faces.

    Returns:
        ``(u, v, face_width, w)`` each ``(n,)``: vertical faces use (horizontal, z), horizontal
        faces (x, y); ``u`` starts at the box edge (so window grids line up with the building and
        numbers stay small); ``w`` is the coordinate along the normal, constant on a face.
    """
    axis = _argmax3(s.normal.abs())[:, None]
    u_axis = (axis == 0).long()  # x-faces use y, the others x
    v_axis = 2 - (axis == 2).long()  # horizontal faces use y, vertical ones z
    lo_u = s.lo.gather(1, u_axis)[:, 0]
    u = s.p.gather(1, u_axis)[:, 0] - lo_u
    return u, s.p.gather(1, v_axis)[:, 0], s.hi.gather(1, u_axis)[:, 0] - lo_u, s.p.gather(1, axis)[:, 0]


def _argmax3(x: torch.Tensor) -> torch.Tensor:
    """``(n,)`` int64 index of the largest of the 3 columns of ``x`` ``(n, 3)`` (first on ties).

    Much faster than ``argmax(1)``, which is slow for a last dimension this small.
    """
    a, b, c = x.unbind(1)
    return torch.where(a >= b, torch.where(a >= c, 0, 2), torch.where(b >= c, 1, 2))


def _lerp(a: torch.Tensor, b: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """``a + (b - a) * t`` for ``(n, 3)`` (or ``(3,)``) colours and ``(n,)`` weights."""
    return torch.lerp(a, b, t[:, None]) if a.shape == b.shape else a + (b - a) * t[:, None]


def _union(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Coverage of the union of two independent patterns."""
    return a + b - a * b


_MORTAR = torch.tensor([0.72, 0.7, 0.66])
_BRICK_PERIODS = torch.tensor([[0.24], [0.08]])  # brick length, course height (metres)
_GLASS_AND_FRAME = torch.tensor([[0.0], [0.08]])  # window outline offsets: the glass, the frame (metres)
_FRAME_DARK = torch.tensor([0.2, 0.19, 0.18])
_FRAME_LIGHT = torch.tensor([0.85, 0.84, 0.8])


def _brick_wall(s: Surface, u, v, fp, detail, coarse):
    ew = fp * EDGE_FILTER_PX
    brick_len, brick_h, mortar = 0.24, 0.08, 0.014
    row = torch.floor(v / brick_h)
    us = u + torch.remainder(row, 2.0) * (brick_len / 2)  # running bond
    joints = pulse_coverage(torch.stack([us, v]), _BRICK_PERIODS, 0.0, mortar, ew)  # (2, n)
    in_mortar = _union(joints[0], joints[1])
    tint = 1.0 + (hash01(row, torch.floor(us / brick_len), s.seed) - 0.5) * 0.45 * fade(fp, brick_h)
    weather = 1.0 + 0.15 * coarse
    brick = s.color_a * (tint * (1.0 + 0.22 * detail) * weather)[:, None]
    return _lerp(brick, _MORTAR * weather[:, None], in_mortar)


def _plaster_wall(s: Surface, u, v, fp, detail, coarse):
    ew = fp * EDGE_FILTER_PX
    cornice = pulse_coverage(v, s.param(0), 0.0, 0.22, ew)  # a ledge at every floor
    shade = (1.0 + 0.3 * detail + 0.15 * coarse) * (1.0 - 0.3 * cornice)
    return s.color_a * shade[:, None]


def _panel_wall(s: Surface, u, v, fp, detail, coarse):
    ew = fp * EDGE_FILTER_PX
    panel_w, panel_h = s.param(1), s.param(0) / 2
    joints = pulse_coverage(torch.stack([u, v]), torch.stack([panel_w, panel_h]), 0.0, 0.03, ew)
    joint = _union(joints[0], joints[1])
    cell = hash01(torch.floor(u / panel_w), torch.floor(v / panel_h), s.seed)
    tint = 1.0 + (cell - 0.5) * 0.25 * fade(fp, panel_h)
    return s.color_a * (tint * (1.0 + 0.25 * detail + 0.1 * coarse) * (1 - 0.55 * joint))[:, None]


_WALLS = {Material.BRICK: _brick_wall, Material.PLASTER: _plaster_wall, Material.PANEL: _panel_wall}


def _with_windows(s: Surface, wall, u, face_w, z, fp, detail):
    """Overlay framed windows, one row per floor, on the vertical faces of a facade."""
    ew = fp * EDGE_FILTER_PX
    floor_h, spacing, width, height = (s.param(i) for i in range(4))
    n_cols = torch.floor(face_w / spacing)
    ur = u - (face_w - n_cols * spacing) * 0.5  # centre the window columns on the face
    sill = 0.9
    vertical = s.normal[:, 2].abs() < 0.5
    in_facade = interval_coverage(ur, 0.0, n_cols * spacing, ew) * interval_coverage(z, 0.0, s.hi[:, 2] - 0.7, ew)
    in_facade = in_facade * vertical
    left, right = (spacing - width) * 0.5, (spacing + width) * 0.5
    inner_outer = _GLASS_AND_FRAME  # row 0: the glass, row 1: glass plus frame
    across = pulse_coverage(ur, spacing, left - inner_outer, right + inner_outer, ew)  # (2, n)
    up = pulse_coverage(z, floor_h, sill - inner_outer, sill + height + inner_outer, ew)
    glass = across[0] * up[0] * in_facade
    outer = across[1] * up[1]
    framing = (outer * in_facade - glass).clamp_(min=0.0)
    pane = hash01(torch.floor(ur / spacing), torch.floor(z / floor_h), s.seed)  # lit, curtained or dark
    brightness = 1.0 + (pane * 1.6 - 0.8) * fade(fp, spacing)
    rise = ((z - torch.floor(z / floor_h) * floor_h - sill) / height).clamp_(0.0, 1.0)  # sky reflection
    glass_color = s.color_b * (brightness * (0.7 + 0.6 * rise) * (1.0 + 0.3 * detail))[:, None]
    frame_color = torch.where((s.seed > 0.5)[:, None], _FRAME_LIGHT, _FRAME_DARK)
    return _lerp(_lerp(wall, glass_color, glass), frame_color, framing)


def shade_facades(s: Surface, material: torch.Tensor) -> torch.Tensor:
    """Albedo ``(n, 3)`` of building boxes: brick, plaster or concrete panels, with windows.

    ``material`` ``(n,)`` is sorted, so each wall style is one contiguous slice; the noise and
    the windows are computed for all facades at once.
    """
    u, v, face_w, w = _face_coords(s)
    fp = s.footprint
    uv = torch.stack([u, v + w * 0.37], 1)  # the face's depth decorrelates parallel faces
    detail = fbm(uv, fp, 1.0, 6, gain=0.8, offset=s.seed)
    coarse = fbm(uv, fp, 0.12, 3, offset=s.seed + 0.5)
    wall = torch.empty(len(u), 3)
    for m, a, b in _runs(material):
        sl = slice(a, b)
        wall[sl] = _WALLS[m](s.slice(a, b), u[sl], v[sl], fp[sl], detail[sl], coarse[sl])
    return _with_windows(s, wall, u, face_w, v, fp, detail)


def shade_stone_wall(s: Surface) -> torch.Tensor:
    """Albedo of garden walls: stone blocks in running bond with joints."""
    u, v, _, w = _face_coords(s)
    fp = s.footprint
    ew = fp * EDGE_FILTER_PX
    block_w, block_h = s.param(0), s.param(1)
    row = torch.floor(v / block_h)
    us = u + torch.remainder(row, 2.0) * block_w * 0.5
    joints = pulse_coverage(torch.stack([us, v]), torch.stack([block_w, block_h]), 0.0, 0.02, ew)
    joint = _union(joints[0], joints[1])
    tint = 1.0 + (hash01(row, torch.floor(us / block_w), s.seed) - 0.5) * 0.5 * fade(fp, block_h)
    grain = 1.0 + 0.3 * fbm(torch.stack([u, v + w * 0.37], 1), fp, 1.5, 6, gain=0.8, offset=s.seed)
    return s.color_a * (tint * grain * (1 - 0.5 * joint))[:, None]


def shade_car(s: Surface, cabin: bool) -> torch.Tensor:
    """Albedo of car bodies (paint, moulding, door gaps) and cabins (windows between pillars)."""
    u, v, face_w, w = _face_coords(s)
    fp = s.footprint
    ew = fp * EDGE_FILTER_PX
    detail = fbm(torch.stack([u, v + w * 0.37], 1), fp, 2.0, 5, gain=0.8, offset=s.seed)
    paint = s.color_a * (1.0 + 0.2 * detail)[:, None]
    vertical = s.normal[:, 2].abs() < 0.5
    if not cabin:
        trim = interval_coverage(v, 0.52, 0.6, ew)
        gaps = pulse_coverage(u, 1.15, 0.0, 0.025, ew) * interval_coverage(u, 0.8, face_w - 0.8, ew)
        sill = interval_coverage(v, 0.3, 0.4, ew)  # dark rocker panel above the ground gap
        return paint * (1 - (0.55 * trim + 0.6 * gaps + 0.4 * sill).clamp_(max=0.8) * vertical)[:, None]
    band = interval_coverage(v, s.lo[:, 2] + 0.06, s.hi[:, 2] - 0.05, ew)
    mid = face_w * 0.5
    pillars = (interval_coverage(u, 0.0, 0.12, ew) + interval_coverage(u, face_w - 0.12, face_w, ew)
               + interval_coverage(u, mid - 0.06, mid + 0.06, ew)).clamp_(max=1.0)
    glass = s.color_b * (1.0 + 0.5 * detail)[:, None]
    return _lerp(paint, glass, band * (1 - pillars) * vertical)


@functools.lru_cache(maxsize=32)
def _as_tensor(values: tuple) -> torch.Tensor:
    return torch.tensor(values, dtype=torch.float32)


def _triplanar(s: Surface, scale: tuple, base_frequency: float, octaves: int, gain: float = 0.55) -> torch.Tensor:
    """Noise on curved surfaces: planar projections blended by the squared normal components."""
    p = s.p * _as_tensor(scale)
    weights = s.normal**2
    out = torch.zeros_like(s.footprint)
    for axis, (a, b) in enumerate(((1, 2), (0, 2), (0, 1))):
        wt = weights[:, axis]
        if float(wt.max()) < 1e-3:
            continue
        uv = torch.stack([p[:, a], p[:, b]], 1)
        out = out + wt * fbm(uv, s.footprint, base_frequency, octaves, gain, offset=s.seed + 0.13 * axis)
    return out / weights.sum(1)


def shade_round(s: Surface, material: Material) -> torch.Tensor:
    """Albedo of poles (metal), trunks (bark), tyres and tree crowns (foliage)."""
    if material == Material.METAL:
        foot = interval_coverage(s.p[:, 2], 0.0, 0.35, s.footprint * EDGE_FILTER_PX)  # a darker base
        return s.color_a * ((1.0 + 0.25 * _triplanar(s, (1.0, 1.0, 0.3), 2.0, 5, gain=0.8)) * (1 - 0.5 * foot))[:, None]
    if material == Material.BARK:
        return s.color_a * (1.0 + 0.4 * _triplanar(s, (1.0, 1.0, 0.25), 3.0, 4, gain=0.7))[:, None]
    if material == Material.TYRE:
        return s.color_a * (1.0 + 0.3 * _triplanar(s, (1.0, 1.0, 1.0), 4.0, 4))[:, None]
    leaves = _triplanar(s, (1.0, 1.0, 1.0), 1.5, 5, gain=0.85)  # clumps of light and dark leaves
    return _lerp(s.color_a, s.color_b, (0.5 + 0.6 * leaves).clamp_(0.0, 1.0)) * (1.0 + 0.25 * leaves)[:, None]


_LANE_DASH = (9.0, 0.0, 3.0)  # period, start, stop of dashed lane lines (metres)


def shade_ground(world: World, rt: RoadTensors, colors: torch.Tensor, p: torch.Tensor, fp: torch.Tensor) -> torch.Tensor:
    """Albedo of the terrain: asphalt with lane markings and crossings, sidewalks or shoulders, lots.

    Patterns follow the nearest road centreline: its signed offset (``across``), its arc length
    (``along``) and the arc-length distance to the nearest junction on it, which suppresses lane
    lines inside junctions and places the zebra crossings before them. Every road has two lanes
    per direction: a dashed centre line, dashed lane lines at half the half width, solid edge
    lines; streets have paved sidewalks, open roads (the highway) gravel shoulders.

    Args:
        rt: the road network's tensors. colors: ``(6, 3)`` ground albedos.
        p: ``(n, 3)`` points on the terrain. fp: ``(n,)`` footprints.
    """
    roads = world.roads
    road = nearest_road(rt, p[:, :2])
    across, along, dist, to_crossing = road["offset"], road["along"], road["distance"], road["to_junction"]
    rh, walk = roads.half_width, roads.half_width + roads.sidewalk_width
    ew = fp * EDGE_FILTER_PX
    uv = p[:, :2]
    detail = fbm(uv, fp, 1.5, 5, gain=0.85, offset=world.texture_seed)
    coarse = fbm(uv, fp, 0.1, 3, gain=0.6, offset=world.texture_seed + 0.21)

    on_road = interval_coverage(dist, -1.0, rh, ew)
    paved = interval_coverage(dist, -1.0, walk, ew)

    # Asphalt, with repaired patches, and lane markings away from the junctions.
    patches = ((coarse - 0.5) * 4.0).clamp_(0.0, 1.0)
    asphalt = colors[0] * (1.0 + 0.35 * detail + 0.15 * coarse - 0.2 * patches)[:, None]
    line_w = 0.15
    dashes = pulse_coverage(along, *_LANE_DASH, ew)
    centre = interval_coverage(across, -line_w / 2, line_w / 2, ew) * dashes
    lanes = interval_coverage(dist, rh / 2 - line_w / 2, rh / 2 + line_w / 2, ew) * dashes
    edge = interval_coverage(dist, rh - 0.45, rh - 0.3, ew)
    zebra = (pulse_coverage(across, 1.1, 0.0, 0.55, ew) * interval_coverage(dist, -1.0, rh - 0.6, ew)
             * interval_coverage(to_crossing, rh + 0.8, rh + 3.8, ew))
    marking = ((centre + lanes + edge) * (1.0 - interval_coverage(to_crossing, -1.0, rh, ew)) + zebra).clamp_(0.0, 1.0)
    asphalt = _lerp(asphalt, colors[4] * (0.9 + 0.1 * detail)[:, None], marking)

    # Sidewalk: 0.6 m slabs with grout and a tint per slab; open roads have a gravel shoulder.
    slab = 0.6
    x, y = p[:, 0], p[:, 1]
    grout = pulse_coverage(p[:, :2].T, slab, 0.0, 0.02, ew)
    tint = 1.0 + (hash01(torch.floor(x / slab), torch.floor(y / slab), world.texture_seed) - 0.5) * 0.3 * fade(fp, slab)
    paving = colors[1] * (tint * (1.0 + 0.25 * detail) * (1 - 0.45 * _union(grout[0], grout[1])))[:, None]
    gravel = colors[5] * (1.0 + 0.5 * detail + 0.1 * coarse)[:, None]
    paving = torch.where(road["open_road"][:, None], gravel, paving)

    # Lots: grass, turning to dirt where the coarse noise is low.
    dirt = ((0.3 - coarse) * 1.25).clamp_(0.0, 1.0)
    grass = _lerp(colors[2].expand_as(p), colors[3].expand_as(p), dirt) * (1.0 + 0.45 * detail)[:, None]
    return _lerp(_lerp(grass, paving, paved), asphalt, on_road)


def shade_sky(world: World, d: torch.Tensor, pixel_angle: float) -> torch.Tensor:
    """Sky radiance from unit directions ``d`` ``(n, 3)``: a horizon-to-zenith gradient and clouds."""
    sky = world.sky
    elevation = d[:, 2].clamp(min=0.0)
    base = _lerp(_as_tensor(sky.horizon), _as_tensor(sky.zenith), elevation.sqrt())
    # Clouds live on a virtual plane above the camera at infinity: a function of direction only.
    lift = elevation + 0.04
    q = d[:, :2] / lift[:, None] * sky.cloud_scale
    density = fbm(q, pixel_angle * sky.cloud_scale / lift**2, 0.5, 5, offset=world.texture_seed + 0.35)
    cover = ((density - (1.0 - 2.0 * sky.cloud_cover)) / 1.2).clamp_(0.0, 1.0)
    cloud = _as_tensor(sky.cloud) * (0.85 + 0.15 * density.clamp(-1, 1))[:, None]
    return _lerp(base, cloud, cover * 0.9)


def _runs(material: torch.Tensor):
    """``(Material, start, stop)`` for each run of equal values in a sorted ``(n,)`` tensor."""
    values, counts = torch.unique_consecutive(material, return_counts=True)
    start = 0
    for m, count in zip(values.tolist(), counts.tolist()):
        yield Material(m), start, start + count
        start += count


_FACADES = (Material.BRICK, Material.PLASTER, Material.PANEL)


def shade_objects(s: Surface, material: torch.Tensor) -> torch.Tensor:
    """Albedo ``(n, 3)`` of object surfaces grouped into runs of equal ``material`` ``(n,)``.

    The facade materials (consecutive enum values) must form one block of runs.
    """
    albedo = torch.empty(len(material), 3)
    facades = [(a, b) for m, a, b in _runs(material) if m in _FACADES]
    if facades:  # contiguous, because the facade materials are consecutive enum values
        a, b = facades[0][0], facades[-1][1]
        albedo[a:b] = shade_facades(s.slice(a, b), material[a:b])
    for m, a, b in _runs(material):
        sub = s.slice(a, b)
        if m in _FACADES:
            continue
        if m == Material.STONE_WALL:
            albedo[a:b] = shade_stone_wall(sub)
        elif m in (Material.CAR_PAINT, Material.CAR_CABIN):
            albedo[a:b] = shade_car(sub, cabin=m == Material.CAR_CABIN)
        else:
            albedo[a:b] = shade_round(sub, m)
    return albedo.clamp_(0.0, 1.0)


# ---------------------------------------------------------------------------------------------
# Binning and intersection
# ---------------------------------------------------------------------------------------------

_CORNER_BITS = np.array([[(i >> 0) & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)], dtype=bool)
_EDGES = np.array([(i, i | (1 << b)) for i in range(8) for b in range(3) if not i & (1 << b)])  # (12, 2)


def _pixel_rects(corners: np.ndarray, R: np.ndarray, c: np.ndarray, camera: Camera, pad_px: int = 0) -> np.ndarray:
    """Conservative pixel-index rectangles that convex volumes may cover in one camera.

    A volume is clipped at the near plane: its image lies in the hull of its projected corners
    in front of the plane and of the points where its edges cross the plane.

    Args:
        corners: ``(N, 8, 3)`` corners in ``W`` (see :meth:`Primitives.corners`: yawed boxes use
            their own, so a building at 45 degrees is not binned by its much larger axis-aligned box).
        R: ``(3, 3)`` ``R_world_cam``. c: ``(3,)`` camera centre.
        pad_px: grow each rectangle by this many pixels (for rays that are not at pixel centres).

    Returns:
        ``(N, 4)`` int64 ``(u0, u1, v0, v1)``, inclusive and clipped to the image; ``u0 > u1`` if empty.
    """
    cam = (corners - c) @ R  # row-vector form of R^T (q - c)
    z = cam[..., 2]
    z_a, z_b = z[:, _EDGES[:, 0]], z[:, _EDGES[:, 1]]
    dz = z_b - z_a
    s = (NEAR_M - z_a) / np.where(np.abs(dz) > 1e-12, dz, np.inf)
    crossing = (s > 0) & (s < 1)
    edge_pts = cam[:, _EDGES[:, 0]] + s[..., None] * (cam[:, _EDGES[:, 1]] - cam[:, _EDGES[:, 0]])
    pts = np.concatenate([cam, edge_pts], 1)  # (N, 20, 3)
    valid = np.concatenate([z >= NEAR_M, crossing], 1)
    pz = np.where(valid, np.maximum(pts[..., 2], NEAR_M), 1.0)
    u = camera.fx * pts[..., 0] / pz + camera.cx
    v = camera.fy * pts[..., 1] / pz + camera.cy
    margin = 0.05  # pixels: absorbs rounding differences between this float64 bound and the float32 ray test
    big = 1e9
    u0 = np.ceil(np.where(valid, u, big).min(1) - margin) - pad_px
    u1 = np.floor(np.where(valid, u, -big).max(1) + margin) + pad_px
    v0 = np.ceil(np.where(valid, v, big).min(1) - margin) - pad_px
    v1 = np.floor(np.where(valid, v, -big).max(1) + margin) + pad_px
    empty = (u0 > camera.width - 1) | (u1 < 0) | (v0 > camera.height - 1) | (v1 < 0) | ~valid.any(1)
    rect = np.stack([np.clip(u0, 0, camera.width - 1), np.clip(u1, 0, camera.width - 1),
                     np.clip(v0, 0, camera.height - 1), np.clip(v1, 0, camera.height - 1)], 1).astype(np.int64)
    rect[empty, 0], rect[empty, 1] = 1, 0
    return rect


def _bin_pairs(bounds: np.ndarray, corners: np.ndarray, R: np.ndarray, c: np.ndarray, camera: Camera, tiles_x: int,
               pad_px: int = 0):
    """(primitive, tile) pairs of one view: every tile a nearby primitive's rectangle touches.

    Args:
        bounds: ``(N, 6)`` axis-aligned bounds (for culling by distance). corners: ``(N, 8, 3)``
            (for the screen rectangles). R, c: the view's rotation and centre. tiles_x: tiles per row.

    Returns:
        ``(prim (P,), tile (P,))`` int64, tiles numbered row-major within the view.
    """
    gap = np.maximum(np.maximum(bounds[:, :3] - c, c - bounds[:, 3:]), 0.0)
    candidates = np.nonzero((gap**2).sum(1) <= CULL_DISTANCE_M**2)[0]
    rect = _pixel_rects(corners[candidates], R, c, camera, pad_px)
    keep = rect[:, 0] <= rect[:, 1]
    candidates, rect = candidates[keep], rect[keep] // TILE
    nx = rect[:, 1] - rect[:, 0] + 1
    counts = nx * (rect[:, 3] - rect[:, 2] + 1)
    local = np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts)
    nx_rep = np.repeat(nx, counts)
    tx = np.repeat(rect[:, 0], counts) + local % nx_rep
    ty = np.repeat(rect[:, 2], counts) + local // nx_rep
    return np.repeat(candidates, counts), ty * tiles_x + tx


def intersect_boxes(rel_lo: torch.Tensor, rel_hi: torch.Tensor, inv_d: torch.Tensor) -> torch.Tensor:
    """Slab test in each box's own frame: entry distance ``(P, T2)`` of rays, +inf where they miss.

    Args:
        rel_lo, rel_hi: ``(3, P)`` box corners minus the ray origin, in the box frame.
        inv_d: ``(3, P, T2)`` reciprocal ray directions in the box frame, component-major
            (contiguous rows are several times faster than an interleaved last dimension of 3).

    Cameras are never inside boxes, so a hit always has a positive entry distance.
    """
    t0 = inv_d * rel_lo[..., None]
    t1 = inv_d * rel_hi[..., None]
    t_in, t_out = torch.minimum(t0, t1), torch.maximum(t0, t1)
    t_near = torch.maximum(torch.maximum(t_in[0], t_in[1]), t_in[2])
    t_far = torch.minimum(torch.minimum(t_out[0], t_out[1]), t_out[2])
    return torch.where((t_near <= t_far) & (t_near > 0), t_near, torch.inf)


def box_frames(geom: np.ndarray, yaw_cs: np.ndarray, origins: np.ndarray):
    """Rays' origins in the frames of yawed boxes.

    Args:
        geom: ``(P, 8)`` box rows ``(cx, cy, yaw, hx, hy, z0, z1, z_ref)``. yaw_cs: ``(P, 2)``
            cosine and sine of the yaws. origins: ``(P, 3)``.

    Returns:
        ``(rel_lo (3, P), rel_hi (3, P), cos (P,), sin (P,))`` float32: the box's corners minus
        the origin in the box frame (x along the box's yaw, y across, z up), and the yaw's
        cosine and sine (a direction ``d`` becomes ``(c d_x + s d_y, -s d_x + c d_y, d_z)``).
    """
    c, s = yaw_cs[:, 0], yaw_cs[:, 1]
    rx, ry = origins[:, 0] - geom[:, 0], origins[:, 1] - geom[:, 1]
    ox, oy = c * rx + s * ry, -s * rx + c * ry
    rel_lo = np.stack([-geom[:, 3] - ox, -geom[:, 4] - oy, geom[:, 5] - origins[:, 2]])
    rel_hi = np.stack([geom[:, 3] - ox, geom[:, 4] - oy, geom[:, 6] - origins[:, 2]])
    return _f32(rel_lo), _f32(rel_hi), _f32(c), _f32(s)


def _safe_reciprocal(x: torch.Tensor) -> torch.Tensor:
    """``1 / x`` with ``|x|`` floored at 1e-12 (keeping its sign): no ``0 * inf = nan`` in slab tests.

    (``torch.where`` on a mask is several times slower than this in torch's CPU kernels.)
    """
    return torch.reciprocal(torch.copysign(x.abs().clamp_(min=1e-12), x))


def intersect_cylinders(rel: torch.Tensor, radius: torch.Tensor, z_lo: torch.Tensor, z_hi: torch.Tensor,
                        d: torch.Tensor) -> torch.Tensor:
    """Vertical cylinders: nearest positive distance ``(P, T2)`` to the side wall or the top cap.

    Args:
        rel: ``(2, P)`` axis minus ray origin (xy). radius, z_lo, z_hi: ``(P,)``, z relative to the
            origin. d: ``(3, P, T2)`` ray directions, component-major.

    Returns:
        +inf where missed. Bottom caps are buried in the ground and never tested.
    """
    a = d[0] * d[0] + d[1] * d[1]
    b = d[0] * rel[0, :, None] + d[1] * rel[1, :, None]
    c = (rel * rel).sum(0) - radius * radius
    disc = b * b - a * c[:, None]
    t = (b - disc.clamp(min=0.0).sqrt()) / a.clamp(min=1e-12)
    z = t * d[2]
    hit = (disc >= 0) & (t > 0) & (z >= z_lo[:, None]) & (z <= z_hi[:, None])
    side = torch.where(hit, t, torch.inf)
    # The top cap, seen from above (a camera on a hill, a lidar above a short post).
    t_cap = z_hi[:, None] / torch.where(d[2] < 0, d[2], -1.0)
    cx, cy = t_cap * d[0] - rel[0, :, None], t_cap * d[1] - rel[1, :, None]
    on_cap = (d[2] < 0) & (z_hi[:, None] < 0) & (cx * cx + cy * cy <= (radius * radius)[:, None])
    return torch.minimum(side, torch.where(on_cap, t_cap, torch.inf))


def intersect_spheres(rel: torch.Tensor, radius: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
    """Spheres: nearest positive distance ``(P, T2)``, +inf if missed.

    Args:
        rel: ``(3, P)`` centre minus ray origin. radius: ``(P,)``. d: ``(3, P, T2)`` directions.
    """
    a = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
    b = d[0] * rel[0, :, None] + d[1] * rel[1, :, None] + d[2] * rel[2, :, None]
    c = (rel * rel).sum(0) - radius * radius
    disc = b * b - a * c[:, None]
    t = (b - disc.clamp(min=0.0).sqrt()) / a
    return torch.where((disc >= 0) & (t > 0), t, torch.inf)


@functools.lru_cache(maxsize=8)
def _camera_rays(camera: Camera, height: int, width: int) -> torch.Tensor:
    """``(height * width, 3)`` float32 directions ``K^-1 [u, v, 1]`` through pixel centres.

    ``height`` and ``width`` may exceed the camera's (padding to whole tiles).
    """
    v, u = np.meshgrid(np.arange(height, dtype=np.float64), np.arange(width, dtype=np.float64), indexing="ij")
    rays = np.stack([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, np.ones_like(u)], -1)
    return torch.from_numpy(rays.reshape(-1, 3).astype(np.float32))


@functools.lru_cache(maxsize=8)
def _camera_rays_t(camera: Camera, height: int, width: int) -> torch.Tensor:
    """``(3, height * width)``: :func:`_camera_rays` component-major."""
    return _camera_rays(camera, height, width).T.contiguous()


@functools.lru_cache(maxsize=8)
def _ray_lengths(camera: Camera) -> torch.Tensor:
    """``(H * W,)`` norms of the pixel rays (rotation does not change them)."""
    return _camera_rays(camera, camera.height, camera.width).norm(dim=1)


def _to_tiles(x: torch.Tensor, V: int, H: int, W: int) -> torch.Tensor:
    """``(V, H, W, 3)`` (H, W multiples of TILE) -> component-major ``(3, V * H/T * W/T, T*T)``."""
    x = x.view(V, H // TILE, TILE, W // TILE, TILE, 3).permute(5, 0, 1, 3, 2, 4)
    return x.reshape(3, V * (H // TILE) * (W // TILE), TILE * TILE)


def _from_tiles(x: torch.Tensor, V: int, H: int, W: int) -> torch.Tensor:
    """Inverse of :func:`_to_tiles` for ``(V * tiles * T*T,)`` values -> ``(V, H, W)``."""
    x = x.view(V, H // TILE, W // TILE, TILE, TILE).permute(0, 1, 3, 2, 4)
    return x.reshape(V, H, W)


# ---------------------------------------------------------------------------------------------
# Scenes: a world's primitives (and its moving ones at one time) in the renderer's layout
# ---------------------------------------------------------------------------------------------

# Ray classes, sorted so that each is one slice: sky, ground, then objects by (kind, material).
_SKY, _GROUND, _FIRST_OBJECT = 0, 1, 2
_N_MATERIALS = len(Material)
_BOX, _CYLINDER, _SPHERE = 0, 1, 2


@dataclass(frozen=True)
class _Scene:
    """Primitives in one index space, with everything intersection and shading need.

    ``geom`` rows per kind: boxes ``(cx, cy, yaw, hx, hy, z0, z1, z_ref)``, cylinders
    ``(x, y, r, z0, z1, z_ref, 0, 0)``, spheres ``(x, y, z, r, 0, 0, 0, 0)``.
    """

    geom: np.ndarray  # (N, 8) float64
    yaw_cs: np.ndarray  # (N, 2) cosine and sine of each box's yaw (computed once: the same bits every frame)
    kind_np: np.ndarray  # (N,) int64
    bounds: np.ndarray  # (N, 6) float64, for culling
    corners: np.ndarray  # (N, 8, 3) float64, for binning
    geom_t: torch.Tensor  # (N, 8) float32
    kind: torch.Tensor  # (N,)
    ray_class: torch.Tensor  # (N + 1,) class of rays hitting each primitive (see _shade); last: none (sky)
    appearance: torch.Tensor  # (N, 12)
    material: torch.Tensor  # (N,) int64
    dynamic: torch.Tensor  # (N + 1,) bool: a moving object; last: none
    lo_tex: torch.Tensor  # (N, 3) bounds in each primitive's texture frame (see Surface)
    hi_tex: torch.Tensor  # (N, 3)

    def __len__(self) -> int:
        return len(self.geom)


def _f32(a: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))


def _make_scene(prims: Primitives, dynamic: bool) -> _Scene:
    nb, nc, ns = len(prims.boxes), len(prims.cylinders), len(prims.spheres)
    geom = np.zeros((nb + nc + ns, 8))
    geom[:nb] = prims.boxes
    geom[nb : nb + nc, :6] = prims.cylinders
    geom[nb + nc :, :4] = prims.spheres
    kind = np.concatenate([np.full(nb, _BOX), np.full(nc, _CYLINDER), np.full(ns, _SPHERE)]).astype(np.int64)
    material = torch.from_numpy(prims.appearance[:, APP_MATERIAL].round().astype(np.int64))
    kind_t = torch.from_numpy(kind)
    # Bounds in the texture frames: a box's own frame above its ground level; world x, y and the
    # height above the ground for cylinders; world coordinates for spheres.
    bounds = prims.bounds()
    z_ref = np.concatenate([prims.boxes[:, 7], prims.cylinders[:, 5], np.zeros(ns)])
    lo, hi = bounds[:, :3].copy(), bounds[:, 3:].copy()
    lo[:, 2] -= z_ref
    hi[:, 2] -= z_ref
    lo[:nb] = np.stack([-prims.boxes[:, 3], -prims.boxes[:, 4], prims.boxes[:, 5] - prims.boxes[:, 7]], 1)
    hi[:nb] = np.stack([prims.boxes[:, 3], prims.boxes[:, 4], prims.boxes[:, 6] - prims.boxes[:, 7]], 1)
    return _Scene(
        geom=geom,
        yaw_cs=np.stack([np.cos(geom[:, 2]), np.sin(geom[:, 2])], 1),
        kind_np=kind,
        bounds=bounds,
        corners=prims.corners(),
        geom_t=_f32(geom),
        kind=kind_t,
        ray_class=torch.cat([_FIRST_OBJECT + kind_t * _N_MATERIALS + material, torch.tensor([_SKY])]),
        appearance=_f32(prims.appearance),
        material=material,
        dynamic=torch.cat([torch.full((len(geom),), dynamic), torch.tensor([False])]),
        lo_tex=_f32(lo), hi_tex=_f32(hi),
    )


def _merge(a: _Scene, b: _Scene) -> _Scene:
    """``a``'s primitives then ``b``'s (the last entries of ray_class / dynamic stay "none")."""
    return _Scene(
        geom=np.concatenate([a.geom, b.geom]),
        yaw_cs=np.concatenate([a.yaw_cs, b.yaw_cs]),
        kind_np=np.concatenate([a.kind_np, b.kind_np]),
        bounds=np.concatenate([a.bounds, b.bounds]),
        corners=np.concatenate([a.corners, b.corners]),
        geom_t=torch.cat([a.geom_t, b.geom_t]),
        kind=torch.cat([a.kind, b.kind]),
        ray_class=torch.cat([a.ray_class[:-1], b.ray_class]),
        appearance=torch.cat([a.appearance, b.appearance]),
        material=torch.cat([a.material, b.material]),
        dynamic=torch.cat([a.dynamic[:-1], b.dynamic]),
        lo_tex=torch.cat([a.lo_tex, b.lo_tex]),
        hi_tex=torch.cat([a.hi_tex, b.hi_tex]),
    )


@functools.lru_cache(maxsize=4)
def _static_scene(world: World) -> _Scene:
    return _make_scene(world.primitives, dynamic=False)


@dataclass(frozen=True)
class _WorldTensors:
    roads: RoadTensors
    terrain: TerrainTensors
    ground_colors: torch.Tensor  # (6, 3)
    sun: torch.Tensor  # (3,)


@functools.lru_cache(maxsize=4)
def _world_tensors(world: World) -> _WorldTensors:
    return _WorldTensors(road_tensors(world.roads), terrain_tensors(world.terrain), _f32(world.ground_colors),
                         _f32(world.sun_direction))


def _scene_at(world: World, time: float) -> _Scene:
    """The static scene plus the moving objects at ``time``."""
    static = _static_scene(world)
    moving = world.dynamic_primitives(time)
    return static if len(moving) == 0 else _merge(static, _make_scene(moving, dynamic=True))


def _nearest_objects(scene: _Scene, d_chunks: torch.Tensor, chunk_origin: np.ndarray, prim: np.ndarray,
                     chunk: np.ndarray) -> torch.Tensor:
    """Nearest primitive hit of every ray, as int64 keys ``(t_bits << 32) | primitive``.

    Rays come in chunks of ``L`` sharing an origin (a screen tile of a view); ``(prim, chunk)``
    pairs say which primitives to test against which chunks. For ``t >= 0`` the IEEE bit order
    equals the numeric order, so one ``scatter_reduce('amin')`` over all pairs yields both the
    nearest distance and its primitive.

    Args:
        d_chunks: ``(3, C, L)`` ray directions. chunk_origin: ``(C, 3)`` float64 origins.
        prim, chunk: ``(P,)`` int64 pairs.

    Returns:
        ``(C * L,)`` keys; :data:`_NO_HIT` where no primitive is hit.
    """
    lanes = d_chunks.shape[2]
    keys = torch.full((d_chunks.shape[1] * lanes,), _NO_HIT, dtype=torch.int64)
    lane = torch.arange(lanes)
    kind = scene.kind_np[prim]
    for k in (_BOX, _CYLINDER, _SPHERE):
        sel = kind == k
        if not sel.any():
            continue
        p_idx, c_idx = prim[sel], torch.from_numpy(chunk[sel])
        g, o = scene.geom[p_idx], chunk_origin[chunk[sel]]
        if k == _BOX:
            rel_lo, rel_hi, c, s = box_frames(g, scene.yaw_cs[p_idx], o)
            d = d_chunks[:2].index_select(1, c_idx)
            c, s = c[:, None], s[:, None]
            # Rotating by -yaw leaves z alone: its reciprocal is shared by every pair of a chunk.
            inv_xy = _safe_reciprocal(torch.stack([d[0] * c + d[1] * s, d[1] * c - d[0] * s]))
            inv_z = _safe_reciprocal(d_chunks[2]).index_select(0, c_idx)
            t = intersect_boxes(rel_lo, rel_hi, torch.cat([inv_xy, inv_z[None]]))
        elif k == _CYLINDER:
            t = intersect_cylinders(_f32((g[:, :2] - o[:, :2]).T), _f32(g[:, 2]), _f32(g[:, 3] - o[:, 2]),
                                    _f32(g[:, 4] - o[:, 2]), d_chunks.index_select(1, c_idx))
        else:
            t = intersect_spheres(_f32((g[:, :3] - o).T), _f32(g[:, 3]), d_chunks.index_select(1, c_idx))
        ray = (c_idx[:, None] * lanes + lane).reshape(-1)
        key = (t.view(torch.int32).to(torch.int64) << 32) | torch.from_numpy(p_idx)[:, None]
        keys.scatter_reduce_(0, ray, key.reshape(-1), "amin")
    return keys


def _decode(keys: torch.Tensor, scene: _Scene) -> tuple[torch.Tensor, torch.Tensor]:
    """``(t (n,), primitive (n,))`` of hit keys; misses get ``t = inf`` and primitive ``len(scene)``."""
    t = (keys >> 32).to(torch.int32).view(torch.float32)
    # Misses keep the index of the primitive they missed (with t = inf): send them to "none".
    return t, torch.where(torch.isinf(t), len(scene), keys & 0xFFFFFFFF)


def _terrain_limit(d: torch.Tensor, t_obj: torch.Tensor) -> torch.Tensor:
    """Farthest wanted terrain hit: the nearest object, and the terrain's horizontal range."""
    horizontal = torch.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]).clamp_(min=1e-9)  # .norm() is slow here
    return torch.minimum(t_obj, TERRAIN_RANGE_M / horizontal)


def _box_normals(rel_lo: torch.Tensor, rel_hi: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
    """Outward normals ``(n, 3)`` of the box faces that rays enter: the slab entered last.

    Args:
        rel_lo, rel_hi: ``(3, n)`` box corners minus the ray origins. d: ``(3, n)`` directions
            (all in the box frame, component-major).
    """
    safe = torch.where(d.abs() < 1e-12, 1e-12, d)
    axis = _argmax3(torch.minimum(rel_lo / safe, rel_hi / safe).T)
    sign = -torch.sign(safe.gather(0, axis[None]))[0]
    return torch.zeros(len(axis), 3).scatter_(1, axis[:, None], sign[:, None])


def _round_normals(p: torch.Tensor, geom: torch.Tensor, is_cylinder: torch.Tensor) -> torch.Tensor:
    """Unit normals ``(n, 3)`` of spheres (from the centre) and vertical cylinders (from the axis;
    straight up on the top cap)."""
    rx, ry = p[:, 0] - geom[:, 0], p[:, 1] - geom[:, 1]
    rz = torch.where(is_cylinder, 0.0, p[:, 2] - geom[:, 2])
    radial_xy = torch.sqrt(rx * rx + ry * ry)
    inv = 1.0 / torch.sqrt(radial_xy * radial_xy + rz * rz).clamp_(min=1e-9)
    normal = torch.stack([rx * inv, ry * inv, rz * inv], 1)
    on_cap = is_cylinder & (radial_xy < geom[:, 2] * (1 - 1e-3)) & (p[:, 2] > geom[:, 4] - 1e-2)
    return torch.where(on_cap[:, None], torch.tensor([0.0, 0.0, 1.0]), normal)


def _box_tables(scene: _Scene, centers: np.ndarray) -> torch.Tensor:
    """``(9, V * N)`` float32 box parameters relative to each view's origin, component-major.

    Column ``v * N + i``: ``(cx - ox, cy - oy, cos yaw, sin yaw, hx, hy, z0 - oz, z1 - oz,
    z_ref - oz)`` (columns of non-box primitives are unused). Relative to the view, the numbers
    stay small, so float32 is exact enough kilometres from the world origin.
    """
    g, cs = scene.geom, scene.yaw_cs
    parts = [np.stack([g[:, 0] - o[0], g[:, 1] - o[1], cs[:, 0], cs[:, 1], g[:, 3], g[:, 4], g[:, 5] - o[2],
                       g[:, 6] - o[2], g[:, 7] - o[2]]) for o in centers]
    return _f32(np.concatenate(parts, 1))


def _object_surfaces(scene: _Scene, pr: torch.Tensor, view: torch.Tensor, centers: np.ndarray, d: torch.Tensor,
                     t: torch.Tensor, n_boxes: int):
    """Texture-frame positions, normals and bounds of object hits (boxes first, then round ones).

    Args:
        pr: ``(m,)`` primitives hit. view: ``(m,)`` the view of each ray. centers: ``(V, 3)``
            float64 view origins. d: ``(m, 3)`` directions. t: ``(m,)`` hit distances.
        n_boxes: how many of the rows (the first ones) are boxes.

    Returns:
        ``(p_tex, normal_tex, normal_world, lo, hi)``, each ``(m, 3)``.
    """
    m = len(pr)
    parts = []
    if n_boxes:
        index = view[:n_boxes] * len(scene) + pr[:n_boxes]
        cx, cy, c, s, hx, hy, z0, z1, z_ref = (row.index_select(0, index) for row in _box_tables(scene, centers))
        # The origin in the box frame (the box's centre is at (cx, cy) from it), and the rays.
        ox, oy = -(c * cx + s * cy), s * cx - c * cy
        dx, dy, dz = d[:n_boxes].T.contiguous()
        lx, ly = dx * c + dy * s, dy * c - dx * s
        normal = _box_normals(torch.stack([-hx - ox, -hy - oy, z0]), torch.stack([hx - ox, hy - oy, z1]),
                              torch.stack([lx, ly, dz]))
        tb = t[:n_boxes]
        p_tex = torch.stack([ox + tb * lx, oy + tb * ly, tb * dz - z_ref], 1)
        nx, ny = normal[:, 0], normal[:, 1]
        n_world = torch.stack([nx * c - ny * s, nx * s + ny * c, normal[:, 2]], 1)
        parts.append((p_tex, normal, n_world))
    if m > n_boxes:
        r = slice(n_boxes, m)
        gr = scene.geom_t.index_select(0, pr[r])
        p = _f32(centers).index_select(0, view[r]) + t[r, None] * d[r]
        is_cylinder = scene.kind.index_select(0, pr[r]) == _CYLINDER
        normal = _round_normals(p, gr, is_cylinder)
        z_ref = torch.where(is_cylinder, gr[:, 5], 0.0)
        parts.append((torch.stack([p[:, 0], p[:, 1], p[:, 2] - z_ref], 1), normal, normal))
    p_tex, n_tex, n_world = (torch.cat(x) if len(parts) > 1 else x[0] for x in zip(*parts))
    return p_tex, n_tex, n_world, scene.lo_tex.index_select(0, pr), scene.hi_tex.index_select(0, pr)


# ---------------------------------------------------------------------------------------------
# Public API
# ---------------------------------------------------------------------------------------------


def render_views_with_mask(world: World, T_world_cams, camera: Camera, exposure=1.0,
                           time: float = 0.0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Render several views of ``world`` at one ``time`` (e.g. the two cameras of a stereo frame).

    Each view is a pure function of ``(world, time, its pose, camera, exposure)``: rendering a
    view alone or together with others gives the same pixels.

    Args:
        world: the scene.
        T_world_cams: ``(V, 4, 4)`` (or ``(4, 4)``) camera poses in the world frame ``W``.
        camera: intrinsics and image size shared by all views.
        exposure: scalar or ``(V,)`` gain on the linear radiance (1 = nominal).
        time: seconds; where the moving vehicles are (frame ``k`` of a sequence is at
            ``k / FRAME_RATE_HZ``).

    Returns:
        ``(rgb, depth, moving)``: ``(V, H, W, 3)`` float32 display values in [0, 1],
        ``(V, H, W)`` float32 z-depth in metres (+inf where the ray sees the sky), and
        ``(V, H, W)`` bool, True where the pixel shows a moving vehicle.
    """
    T = np.asarray(T_world_cams, dtype=np.float64)
    if T.shape == (4, 4):
        T = T[None]
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"T_world_cams must be (V, 4, 4) or (4, 4), got {T.shape}")
    V, H, W = len(T), camera.height, camera.width
    Hp, Wp = -(-H // TILE) * TILE, -(-W // TILE) * TILE  # whole tiles; the padding is cropped
    R, centers = T[:, :3, :3], T[:, :3, 3]
    scene = _scene_at(world, time)
    wt = _world_tensors(world)
    tiles_x = Wp // TILE
    tiles_per_view = (Hp // TILE) * tiles_x
    with torch.no_grad():
        # (3, 3) @ (3, Hp * Wp) per view: much faster than (n, 3) @ (3, 3), and one view at a
        # time so that a view's rays do not depend on the others (batched products round differently).
        rays = _camera_rays_t(camera, Hp, Wp)
        dirs = torch.stack([(_f32(R[v]) @ rays).T for v in range(V)]).reshape(V, Hp, Wp, 3)
        pairs = [_bin_pairs(scene.bounds, scene.corners, R[v], centers[v], camera, tiles_x) for v in range(V)]
        prim = np.concatenate([p for p, _ in pairs])
        chunk = np.concatenate([t + v * tiles_per_view for v, (_, t) in enumerate(pairs)])
        keys = _nearest_objects(scene, _to_tiles(dirs, V, Hp, Wp), np.repeat(centers, tiles_per_view, 0), prim, chunk)
        keys = _from_tiles(keys, V, Hp, Wp)[:, :H, :W].reshape(-1)
        d = dirs[:, :H, :W].reshape(-1, 3)
        t_obj, hit = _decode(keys, scene)
        view = torch.arange(V).repeat_interleave(H * W)
        t_ground = intersect_terrain(wt.terrain, centers, d, _terrain_limit(d, t_obj), view)
        depth = torch.minimum(t_obj, t_ground)
        on_ground = t_ground < t_obj
        ray_class = torch.where(on_ground, _GROUND, scene.ray_class.index_select(0, hit))
        moving = ~on_ground & scene.dynamic.index_select(0, hit)
        ray_len = _ray_lengths(camera).repeat(V)
        radiance = _shade(world, scene, wt, d, ray_len, centers, view, depth, hit, ray_class, camera)
        gain = _f32(np.broadcast_to(np.asarray(exposure, dtype=np.float32), (V,)).copy())
        # Display encoding: the square root of linear radiance (gamma 1/2, close to sRGB's 1/2.2
        # and much cheaper); a fixed per-pixel map keeps brightness constancy.
        rgb = (radiance.view(V, H * W, 3) * gain[:, None, None]).clamp_(0.0, 1.0).sqrt_()
    return rgb.view(V, H, W, 3), depth.view(V, H, W), moving.view(V, H, W)


def render_views(world: World, T_world_cams, camera: Camera, exposure=1.0,
                 time: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`render_views_with_mask` without the mask: ``(rgb (V, H, W, 3), depth (V, H, W))``."""
    rgb, depth, _ = render_views_with_mask(world, T_world_cams, camera, exposure, time)
    return rgb, depth


def _shade(world: World, scene: _Scene, wt: _WorldTensors, d: torch.Tensor, ray_len: torch.Tensor,
           centers: np.ndarray, view: torch.Tensor, t: torch.Tensor, prim: torch.Tensor, ray_class: torch.Tensor,
           camera: Camera) -> torch.Tensor:
    """Linear radiance ``(n, 3)`` of every ray (``n = V * H * W``, view-major).

    Rays are sorted once by class (sky, ground, then objects by kind and material) so that
    every shader works on a contiguous slice.

    Args:
        d: ``(n, 3)`` ray directions (camera-z 1); ray_len: ``(n,)`` their norms.
        centers: ``(V, 3)`` float64 ray origins per view; view: ``(n,)`` each ray's view.
        t: ``(n,)`` hit parameter (+inf: sky). prim: ``(n,)`` primitive hit (objects only).
        ray_class: ``(n,)`` int64, see :data:`_SKY`, :data:`_GROUND`, :data:`_FIRST_OBJECT`.
    """
    n = len(t)
    order = torch.sort(ray_class.to(torch.int16)).indices
    counts = torch.bincount(ray_class, minlength=_FIRST_OBJECT + 3 * _N_MATERIALS).tolist()
    n_sky, n_ground = counts[_SKY], counts[_GROUND]
    n_boxes = sum(counts[_FIRST_OBJECT : _FIRST_OBJECT + _N_MATERIALS])
    d, t, ray_len, view = (x.index_select(0, order) for x in (d, t, ray_len, view))
    pixel_angle = 1.0 / camera.fx
    radiance = torch.empty(n, 3)

    sky = slice(0, n_sky)
    radiance[sky] = shade_sky(world, d[sky] / ray_len[sky, None], pixel_angle)

    ground = slice(n_sky, n_sky + n_ground)
    p = torch.addcmul(_f32(centers).index_select(0, view[ground]), t[ground, None], d[ground])
    normal = terrain_normals(wt.terrain, p[:, :2])
    cos = ((normal * d[ground]).sum(1).abs() / ray_len[ground]).clamp_(min=COS_FLOOR)  # footprints widen at grazing angles
    footprint = t[ground] * ray_len[ground] * pixel_angle / cos
    light = world.ambient + world.diffuse * (normal @ wt.sun).clamp_(min=0.0)
    radiance[ground] = shade_ground(world, wt.roads, wt.ground_colors, p, footprint) * light[:, None]

    # Objects: boxes first, then cylinders and spheres (the class order puts them so).
    obj = slice(ground.stop, n)
    pr = prim.index_select(0, order[obj])
    p_tex, n_tex, n_world, lo, hi = _object_surfaces(scene, pr, view[obj], centers, d[obj], t[obj], n_boxes)
    cos = ((n_world * d[obj]).sum(1).abs() / ray_len[obj]).clamp_(min=COS_FLOOR)
    surface = Surface(p=p_tex, normal=n_tex, footprint=t[obj] * ray_len[obj] * pixel_angle / cos,
                      app=scene.appearance.index_select(0, pr), lo=lo, hi=hi)
    light = world.ambient + world.diffuse * (n_world @ wt.sun).clamp_(min=0.0)
    material = scene.material.index_select(0, pr)  # sorted by (kind, material): runs, as shade_objects needs
    radiance[obj] = shade_objects(surface, material) * light[:, None]
    unsort = torch.empty_like(order).scatter_(0, order, torch.arange(n))
    return radiance.index_select(0, unsort)


def to_uint8(rgb: torch.Tensor) -> np.ndarray:
    """Quantise display values in [0, 1] (any shape) to uint8, rounding to nearest."""
    return (rgb.clamp(0.0, 1.0) * 255.0 + 0.5).to(torch.uint8).numpy()


def render_frame(world: World, T_world_cam, camera: Camera, exposure: float = 1.0,
                 time: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Render one view.

    Args:
        world: the scene. T_world_cam: ``(4, 4)`` camera pose in ``W``. camera: intrinsics and size.
        exposure: gain on the linear radiance. time: seconds (where the moving vehicles are).

    Returns:
        ``(rgb, depth)``: ``(H, W, 3)`` uint8 and ``(H, W)`` float32 z-depth in metres (+inf: sky).
    """
    rgb, depth = render_views(world, np.asarray(T_world_cam)[None], camera, exposure, time)
    return to_uint8(rgb[0]), depth[0].numpy()


def stereo_poses(T_world_cam0: np.ndarray, left_offset: float, baseline: float) -> np.ndarray:
    """``(2, 4, 4)`` poses of the left and right colour cameras: cam0 shifted along its x axis."""
    T = np.repeat(np.asarray(T_world_cam0, dtype=np.float64)[None], 2, 0)
    T[0, :3, 3] += left_offset * T[0, :3, 0]
    T[1, :3, 3] += (left_offset + baseline) * T[1, :3, 0]
    return T


def render_stereo(world: World, T_world_cam0, camera: Camera, left_offset: float = 0.06, baseline: float = 0.54,
                  exposure: float = 1.0, time: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Render a rectified stereo frame like KITTI's colour pair (cam2, cam3) from cam0's pose.

    Returns:
        ``(left, right, depth_left)``: two ``(H, W, 3)`` uint8 images and the left view's
        ``(H, W)`` float32 z-depth (+inf: sky).
    """
    rgb, depth = render_views(world, stereo_poses(T_world_cam0, left_offset, baseline), camera, exposure, time)
    images = to_uint8(rgb)
    return images[0], images[1], depth[0].numpy()


# ---------------------------------------------------------------------------------------------
# Rays in any direction (a lidar)
# ---------------------------------------------------------------------------------------------

_FACE_PIXELS = 512  # side of each virtual cube-map camera used to bin arbitrary rays
_CUBE_FACES = []  # (R_world_cam (3, 3)) for +x, -x, +y, -y, +z, -z: camera z along the face axis
for _axis in range(3):
    for _sign in (1.0, -1.0):
        _z = np.zeros(3)
        _z[_axis] = _sign
        _x = np.zeros(3)
        _x[(_axis + 1) % 3] = 1.0
        _CUBE_FACES.append(np.stack([_x, np.cross(_z, _x), _z], 1))


def cast_rays(world: World, origins, directions, time: float = 0.0) -> np.ndarray:
    """Exact distances from ``origins`` along ``directions`` to the first surface (e.g. a lidar).

    Uses the renderer's own intersections (yawed boxes, cylinders, spheres, the terrain, and the
    moving vehicles at ``time``), so the result agrees with the rendered depth: for a pixel ray
    ``d`` of a camera, ``cast_rays(world, c, d / |d|) == depth * |d|``. Objects farther than
    :data:`CULL_DISTANCE_M` and ground farther than :data:`TERRAIN_RANGE_M` (horizontally) are
    not seen, as in the images.

    Rays sharing an origin are binned together (one virtual cube-map camera per origin), so a
    scan from one or a few origins is fast; every distinct origin costs one binning pass.

    Args:
        world: the scene; coordinates are in its world frame ``W`` (x east, y north, z up, metres).
        origins: ``(n, 3)`` ray origins (or ``(3,)`` for all rays).
        directions: ``(n, 3)`` directions; normalised here.
        time: seconds (where the moving vehicles are).

    Returns:
        ``(n,)`` float64 distances in metres, +inf where a ray hits nothing.
    """
    d64 = np.asarray(directions, dtype=np.float64)
    if d64.ndim != 2 or d64.shape[1] != 3:
        raise ValueError(f"directions must be (n, 3), got {d64.shape}")
    o64 = np.broadcast_to(np.asarray(origins, dtype=np.float64), d64.shape)
    norm = np.linalg.norm(d64, axis=1, keepdims=True)
    if not np.all(norm > 0):
        raise ValueError("directions must be non-zero")
    d64 = d64 / norm
    n = len(d64)
    scene = _scene_at(world, time)
    wt = _world_tensors(world)
    unique, group = np.unique(o64, axis=0, return_inverse=True)
    group = group.reshape(-1)
    face_cam = Camera(_FACE_PIXELS / 2, _FACE_PIXELS / 2, (_FACE_PIXELS - 1) / 2, (_FACE_PIXELS - 1) / 2,
                      _FACE_PIXELS, _FACE_PIXELS)
    tiles_x = -(-_FACE_PIXELS // TILE)
    lanes = TILE * TILE
    ray_chunks, chunk_origin, prims, chunk_ids = [], [], [], []
    n_chunks = 0
    axis = np.abs(d64).argmax(1)
    face = 2 * axis + (np.take_along_axis(d64, axis[:, None], 1)[:, 0] < 0)
    for g, origin in enumerate(unique):
        for f, R in enumerate(_CUBE_FACES):
            rays = np.nonzero((group == g) & (face == f))[0]
            if len(rays) == 0:
                continue
            cam = d64[rays] @ R  # camera coordinates, z > 0
            u = np.clip(np.rint(face_cam.fx * cam[:, 0] / cam[:, 2] + face_cam.cx), 0, _FACE_PIXELS - 1)
            v = np.clip(np.rint(face_cam.fy * cam[:, 1] / cam[:, 2] + face_cam.cy), 0, _FACE_PIXELS - 1)
            tile = (v // TILE).astype(np.int64) * tiles_x + (u // TILE).astype(np.int64)
            order = np.argsort(tile, kind="stable")
            rays, tile = rays[order], tile[order]
            tiles, first, count = np.unique(tile, return_index=True, return_counts=True)
            per_tile = -(-count // lanes)  # chunks of each tile
            chunk_of_tile = n_chunks + np.concatenate([[0], np.cumsum(per_tile)[:-1]])
            slot = np.arange(len(rays)) - np.repeat(first, count)
            ray_chunks.append((rays, np.repeat(chunk_of_tile, count) + slot // lanes, slot % lanes))
            # Pairs: every primitive binned to a tile, against every chunk of that tile.
            p, t = _bin_pairs(scene.bounds, scene.corners, R, origin, face_cam, tiles_x, pad_px=1)
            where_tile = np.searchsorted(tiles, t)
            has = (where_tile < len(tiles)) & (tiles[np.minimum(where_tile, len(tiles) - 1)] == t)
            p, where_tile = p[has], where_tile[has]
            reps = per_tile[where_tile]
            prims.append(np.repeat(p, reps))
            chunk_ids.append(np.repeat(chunk_of_tile[where_tile], reps)
                             + np.arange(int(reps.sum())) - np.repeat(np.cumsum(reps) - reps, reps))
            chunk_origin.append(np.repeat(origin[None], int(per_tile.sum()), 0))
            n_chunks += int(per_tile.sum())
    with torch.no_grad():
        d_chunks = torch.zeros(3, n_chunks, lanes)
        d_chunks[2] = 1.0  # padding lanes: any valid direction, their results are dropped
        ray_chunk = np.zeros(n, dtype=np.int64)
        ray_lane = np.zeros(n, dtype=np.int64)
        for rays, chunk, lane in ray_chunks:
            ray_chunk[rays], ray_lane[rays] = chunk, lane
        d32 = _f32(d64)
        d_chunks[:, torch.from_numpy(ray_chunk), torch.from_numpy(ray_lane)] = d32.T
        keys = _nearest_objects(scene, d_chunks, np.concatenate(chunk_origin) if chunk_origin else np.zeros((0, 3)),
                                np.concatenate(prims) if prims else np.zeros(0, np.int64),
                                np.concatenate(chunk_ids) if chunk_ids else np.zeros(0, np.int64))
        t_obj, _ = _decode(keys[torch.from_numpy(ray_chunk * lanes + ray_lane)], scene)
        t_ground = intersect_terrain(wt.terrain, unique, d32, _terrain_limit(d32, t_obj), torch.from_numpy(group))
    return torch.minimum(t_obj, t_ground).double().numpy()
