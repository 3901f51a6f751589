"""Ray-cast renderer for the synthetic world: exact z-depth and view-consistent shading.

Pipeline for a set of views (e.g. the two cameras of a stereo frame):

1. One ray per pixel centre, ``d = R_world_cam K^-1 [u, v, 1]``; because ``d`` has camera-z 1,
   the ray parameter ``t`` of a hit *is* the hit's z-depth.
2. Culling and binning: every primitive within :data:`CULL_DISTANCE_M` of a view is projected
   (its bounding box, clipped at the near plane) to a pixel rectangle, which lists it in the
   ``TILE x TILE`` screen tiles it may cover. Only (tile, primitive) pairs are intersected, so the
   cost scales with depth complexity, not with the number of objects.
3. Closed-form intersections (slab test for boxes, quadratics for vertical cylinders and spheres,
   a plane for the ground), all pairs at once in float32; the nearest hit per ray is a
   ``scatter_reduce('amin')`` over ``(t_bits << 32) | primitive`` keys, which carries the winner.
4. Shading: procedural textures defined on surfaces in world coordinates, band-limited by the
   pixel footprint (noise octaves above the footprint's Nyquist rate fade to their mean; stripes,
   bricks, windows and lane markings are box-filtered analytically), lit by a fixed sun with a
   Lambertian model, so a surface point has the same radiance in every view. The sky's radiance
   depends only on the ray direction.

Everything is vectorised over all pixels of all views; shapes are noted as ``(V, H, W)`` for
views, ``(n,)`` for a flat set of rays or surface points and ``(P, T2)`` for pairs x tile pixels.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from undeepvo.geometry.camera import Camera
from undeepvo.synth.world import APP_COLOR_A, APP_COLOR_B, APP_MATERIAL, APP_PARAMS, APP_SEED, Material, World

TILE = 8  # screen tile side in pixels for binning
NEAR_M = 0.05  # near plane for binning; nothing in the world comes this close to a camera
CULL_DISTANCE_M = 110.0  # beyond the 80 m depth cap, so pop-in only ever happens there
GAMMA = 1.0 / 2.2  # display encoding of the linear radiance (a fixed per-pixel map keeps constancy)
_NO_HIT = (0x7F800000 << 32) | 0xFFFFFFFF  # key of (t = +inf, primitive = none)

# ---------------------------------------------------------------------------------------------
# Band-limited procedural texture primitives
# ---------------------------------------------------------------------------------------------

_NOISE_CELLS = 64  # lattice cells per noise-table period
_NOISE_TEXELS = 256  # texels per period (4 per cell, smoothly interpolated)


@functools.lru_cache(maxsize=1)
def noise_table() -> torch.Tensor:
    """``(1, 1, 257, 257)`` periodic smooth value noise, zero mean and unit variance.

    A random 64 x 64 lattice, bicubically upsampled x4 with circular padding; the extra last
    row/column repeats the first so that ``grid_sample(align_corners=True)`` wraps seamlessly.
    """
    gen = torch.Generator().manual_seed(20180521)
    lattice = torch.rand(1, 1, _NOISE_CELLS, _NOISE_CELLS, generator=gen, dtype=torch.float64)
    padded = F.pad(lattice, (2, 2, 2, 2), mode="circular")
    up = F.interpolate(padded, scale_factor=4, mode="bicubic", align_corners=False)
    period = up[..., 8 : 8 + _NOISE_TEXELS, 8 : 8 + _NOISE_TEXELS]  # away from the padding's reach
    period = (period - period.mean()) / period.std()
    table = F.pad(period, (0, 1, 0, 1), mode="circular")
    return table.float().contiguous()


_GOLDEN_ANGLE = math.pi * (3.0 - math.sqrt(5.0))


def fbm(uv: torch.Tensor, footprint: torch.Tensor, base_frequency: float, octaves: int, gain: float = 0.55,
        offset: torch.Tensor | float = 0.0) -> torch.Tensor:
    """Fractal noise on a surface, with octaves finer than the pixel footprint faded out.

    Args:
        uv: ``(n, 2)`` surface coordinates in metres.
        footprint: ``(n,)`` pixel footprint on the surface in metres.
        base_frequency: lattice cells per metre of the coarsest octave; each octave doubles it.
        octaves: number of octaves.
        gain: amplitude ratio between consecutive octaves.
        offset: ``(n,)`` or scalar in [0, 1): shifts the pattern (decorrelates objects).

    Returns:
        ``(n,)`` zero-mean noise with roughly unit standard deviation where nothing is faded.
    """
    n = uv.shape[0]
    if n == 0:
        return uv.new_zeros(0)
    k = torch.arange(octaves, dtype=torch.float32)
    freq = base_frequency * 2.0**k  # (O,)
    amp = gain**k
    # An octave fades from full weight at 0.25 cycles per footprint to zero at the Nyquist rate.
    fade = ((0.5 - freq[:, None] * footprint[None, :]) / 0.25).clamp(0.0, 1.0)  # (O, n)
    live = fade.amax(1) > 0
    if not bool(live.any()):
        return uv.new_zeros(n)
    freq, amp, fade, k = freq[live], amp[live], fade[live], k[live]
    angle = k * _GOLDEN_ANGLE  # rotate octaves so the lattice axes do not line up
    cos, sin = torch.cos(angle)[:, None], torch.sin(angle)[:, None]
    u, v = uv[:, 0][None], uv[:, 1][None]
    shift = (k * 17.13)[:, None] + torch.as_tensor(offset, dtype=torch.float32) * _NOISE_CELLS
    cu = (u * cos - v * sin) * freq[:, None] + shift
    cv = (u * sin + v * cos) * freq[:, None] + shift * 0.61
    grid = torch.stack([cu, cv], -1) * (_NOISE_TEXELS / _NOISE_CELLS)
    grid = torch.remainder(grid, float(_NOISE_TEXELS)) * (2.0 / _NOISE_TEXELS) - 1.0
    samples = F.grid_sample(noise_table(), grid.unsqueeze(0), mode="bilinear", align_corners=True)[0, 0]
    norm = math.sqrt(sum(gain ** (2 * i) for i in range(octaves)))
    return (samples * (amp[:, None] * fade)).sum(0) / norm


def fade(footprint: torch.Tensor, feature_size) -> torch.Tensor:
    """Weight in [0, 1] of a detail of ``feature_size`` metres: 1 when resolved, 0 past Nyquist."""
    return ((0.5 - footprint / feature_size) / 0.25).clamp(0.0, 1.0)


def interval_coverage(x: torch.Tensor, a, b, width: torch.Tensor) -> torch.Tensor:
    """Fraction of the pixel footprint ``[x - w/2, x + w/2]`` inside ``[a, b]`` (box filter)."""
    w = width.clamp(min=1e-6)
    lo = torch.maximum(x - w / 2, torch.as_tensor(a, dtype=x.dtype))
    hi = torch.minimum(x + w / 2, torch.as_tensor(b, dtype=x.dtype))
    return ((hi - lo) / w).clamp(0.0, 1.0)


def pulse_coverage(x: torch.Tensor, period, start, stop, width: torch.Tensor) -> torch.Tensor:
    """Box-filtered periodic pulses: coverage of ``[start + kP, stop + kP)`` over the footprint.

    Exact for any footprint (the integral of the pulse train is evaluated at both ends), so the
    pattern fades smoothly to its duty cycle ``(stop - start) / period`` when it gets too fine.
    """
    period = torch.as_tensor(period, dtype=x.dtype)
    start = torch.as_tensor(start, dtype=x.dtype)
    duty = torch.as_tensor(stop, dtype=x.dtype) - start
    w = width.clamp(min=1e-6)
    x = x - torch.floor(x / period) * period  # keep the integral's arguments small (precision)

    def integral(y):
        k = torch.floor(y / period)
        return k * duty + (y - k * period - start).clamp(min=0.0).minimum(duty)

    return ((integral(x + w / 2) - integral(x - w / 2)) / w).clamp(0.0, 1.0)


def hash01(*keys: torch.Tensor) -> torch.Tensor:
    """Deterministic pseudo-random floats in [0, 1) from integer tensors (same shape)."""
    h = torch.full_like(keys[0], 0x811C9DC5, dtype=torch.int64)
    for key in keys:
        h = ((h ^ (key.to(torch.int64) & 0xFFFFFFFF)) * 0x01000193) & 0xFFFFFFFF
    h = ((h ^ (h >> 15)) * 0x2C1B3C6D) & 0xFFFFFFFF
    h = ((h ^ (h >> 12)) * 0x297A2D39) & 0xFFFFFFFF
    h = h ^ (h >> 15)
    return h.to(torch.float32) / 4294967296.0


def _seed_key(seed: torch.Tensor) -> torch.Tensor:
    return (seed * 1e6).to(torch.int64)


# ---------------------------------------------------------------------------------------------
# Surfaces and materials
# ---------------------------------------------------------------------------------------------


@dataclass
class Surface:
    """Visible surface points with everything their shaders need; every field has length ``n``.

    Attributes:
        p: ``(n, 3)`` world position. normal: ``(n, 3)`` unit normal.
        footprint: ``(n,)`` pixel footprint on the surface (metres).
        app: ``(n, 12)`` appearance rows (see :mod:`undeepvo.synth.world`).
        lo, hi: ``(n, 3)`` bounds of the primitive hit (boxes: the box itself).
    """

    p: torch.Tensor
    normal: torch.Tensor
    footprint: torch.Tensor
    app: torch.Tensor
    lo: torch.Tensor
    hi: torch.Tensor

    def take(self, idx: torch.Tensor) -> "Surface":
        return Surface(*(getattr(self, f)[idx] for f in ("p", "normal", "footprint", "app", "lo", "hi")))

    @property
    def color_a(self):
        return self.app[:, APP_COLOR_A]

    @property
    def color_b(self):
        return self.app[:, APP_COLOR_B]

    def param(self, i: int) -> torch.Tensor:
        return self.app[:, APP_PARAMS][:, i]

    @property
    def seed(self):
        return self.app[:, APP_SEED]


def _face_coords(s: Surface):
    """Coordinates on an axis-aligned face: ``(u, v, u_from_corner, face_width, depth_axis_value)``.

    Vertical faces use (horizontal, z); horizontal faces use (x, y). ``u_from_corner`` starts at the
    box edge so that window grids line up with the building.
    """
    axis = s.normal.abs().argmax(1)
    u_axis = torch.where(axis == 0, 1, 0)
    v_axis = torch.where(axis == 2, 1, 2)
    take = lambda t, a: t.gather(1, a[:, None])[:, 0]  # noqa: E731
    u, v, w = take(s.p, u_axis), take(s.p, v_axis), take(s.p, axis)
    lo_u, hi_u = take(s.lo, u_axis), take(s.hi, u_axis)
    return u, v, u - lo_u, hi_u - lo_u, w


def _lerp(a: torch.Tensor, b: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    return a + (b - a) * t[:, None]


def _shade_bricks(s: Surface, u, v, fp, uv):
    brick_len, brick_h, mortar = 0.24, 0.08, 0.014
    row = torch.floor(v / brick_h)
    us = u + torch.remainder(row, 2.0) * (brick_len / 2)
    col = torch.floor(us / brick_len)
    in_mortar = 1 - (1 - pulse_coverage(us, brick_len, 0.0, mortar, fp)) * (1 - pulse_coverage(v, brick_h, 0.0, mortar, fp))
    tint = 1.0 + (hash01(row.long(), col.long(), _seed_key(s.seed)) - 0.5) * 0.45 * fade(fp, brick_h)
    grain = 1.0 + 0.12 * fbm(uv, fp, 2.0, 6, offset=s.seed)
    weather = 1.0 + 0.15 * fbm(uv, fp, 0.15, 3, offset=s.seed + 0.5)
    brick = s.color_a * (tint * grain * weather)[:, None]
    mortar_color = torch.tensor([0.72, 0.7, 0.66]) * weather[:, None]
    return _lerp(brick, mortar_color, in_mortar)


def _shade_plaster(s: Surface, u, v, fp, uv):
    floor_h = s.param(0)
    grain = 0.14 * fbm(uv, fp, 0.5, 8, gain=0.6, offset=s.seed)
    stains = 0.12 * fbm(uv * torch.tensor([1.0, 0.35]), fp, 0.3, 3, offset=s.seed + 0.3)
    cornice = pulse_coverage(v, floor_h, 0.0, 0.22, fp)
    shade = (1.0 + grain + stains) * (1.0 - 0.25 * cornice)
    return s.color_a * shade[:, None]


def _shade_panels(s: Surface, u, v, fp, uv):
    panel_w, panel_h = s.param(1), s.param(0) / 2
    joint = 1 - (1 - pulse_coverage(u, panel_w, 0.0, 0.03, fp)) * (1 - pulse_coverage(v, panel_h, 0.0, 0.03, fp))
    cell = hash01(torch.floor(u / panel_w).long(), torch.floor(v / panel_h).long(), _seed_key(s.seed))
    tint = 1.0 + (cell - 0.5) * 0.25 * fade(fp, panel_h)
    grain = 1.0 + 0.1 * fbm(uv, fp, 1.0, 7, offset=s.seed)
    return s.color_a * (tint * grain * (1 - 0.55 * joint))[:, None]


def _add_windows(s: Surface, albedo, u_rel, face_w, z, fp, uv):
    """Overlay a grid of framed windows (one row per floor) on vertical facade faces."""
    floor_h, spacing, width, height = (s.param(i) for i in range(4))
    top = s.hi[:, 2]
    n_cols = torch.floor(face_w / spacing).clamp(min=0)
    ur = u_rel - (face_w - n_cols * spacing) / 2
    sill = 0.9
    frame = 0.08
    in_facade = interval_coverage(ur, 0.0, n_cols * spacing, fp) * interval_coverage(z, 0.0, top - 0.7, fp)
    glass_u = pulse_coverage(ur, spacing, (spacing - width) / 2, (spacing + width) / 2, fp)
    glass_v = pulse_coverage(z, floor_h, sill, sill + height, fp)
    outer_u = pulse_coverage(ur, spacing, (spacing - width) / 2 - frame, (spacing + width) / 2 + frame, fp)
    outer_v = pulse_coverage(z, floor_h, sill - frame, sill + height + frame, fp)
    glass = glass_u * glass_v * in_facade
    framing = (outer_u * outer_v * in_facade - glass).clamp(min=0.0)
    col = torch.floor(ur / spacing).long()
    flr = torch.floor(z / floor_h).long()
    pane = hash01(col, flr, _seed_key(s.seed))
    brightness = 1.0 + (pane * 1.6 - 0.8) * fade(fp, spacing)
    inside = torch.remainder(z, floor_h) - sill  # vertical gradient within each pane
    gradient = 0.75 + 0.5 * (inside / height.clamp(min=0.1)).clamp(0, 1)
    glass_color = s.color_b * (brightness * gradient * (1.0 + 0.15 * fbm(uv, fp, 1.5, 5, offset=s.seed + 0.7)))[:, None]
    frame_light = (hash01(_seed_key(s.seed), torch.zeros_like(col)) > 0.5).float()
    frame_color = _lerp(torch.tensor([0.2, 0.19, 0.18]).expand_as(albedo), torch.tensor([0.85, 0.84, 0.8]).expand_as(albedo),
                        frame_light)
    out = _lerp(albedo, glass_color, glass)
    return _lerp(out, frame_color, framing)


def _shade_facade(s: Surface, material: Material) -> torch.Tensor:
    u, v, u_rel, face_w, w = _face_coords(s)
    fp = s.footprint
    uv = torch.stack([u, v + w * 0.37], 1)  # the plane's depth decorrelates parallel faces
    wall = {Material.BRICK: _shade_bricks, Material.PLASTER: _shade_plaster, Material.PANEL: _shade_panels}[material]
    albedo = wall(s, u, v, fp, uv)
    vertical = s.normal[:, 2].abs() < 0.5
    if bool(vertical.any()):
        idx = vertical.nonzero()[:, 0]
        sub = s.take(idx)
        albedo[idx] = _add_windows(sub, albedo[idx], u_rel[idx], face_w[idx], v[idx], fp[idx], uv[idx])
    return albedo


def _shade_stone_wall(s: Surface) -> torch.Tensor:
    u, v, _, _, w = _face_coords(s)
    fp = s.footprint
    block_w, block_h = s.param(0), s.param(1)
    row = torch.floor(v / block_h)
    us = u + torch.remainder(row, 2.0) * block_w * 0.5
    joint = 1 - (1 - pulse_coverage(us, block_w, 0.0, 0.02, fp)) * (1 - pulse_coverage(v, block_h, 0.0, 0.02, fp))
    tint = 1.0 + (hash01(row.long(), torch.floor(us / block_w).long(), _seed_key(s.seed)) - 0.5) * 0.5 * fade(fp, block_h)
    uv = torch.stack([u, v + w * 0.37], 1)
    grain = 1.0 + 0.2 * fbm(uv, fp, 1.5, 7, offset=s.seed)
    return s.color_a * (tint * grain * (1 - 0.5 * joint))[:, None]


def _shade_car(s: Surface, cabin: bool) -> torch.Tensor:
    u, v, u_rel, face_w, w = _face_coords(s)
    fp = s.footprint
    uv = torch.stack([u, v + w * 0.37], 1)
    paint = s.color_a * (1.0 + 0.08 * fbm(uv, fp, 3.0, 5, offset=s.seed))[:, None]
    vertical = (s.normal[:, 2].abs() < 0.5).float()
    if not cabin:
        trim = interval_coverage(v, 0.52, 0.6, fp) * vertical  # side moulding
        gaps = pulse_coverage(u_rel, 1.15, 0.0, 0.025, fp) * interval_coverage(u_rel, 0.8, face_w - 0.8, fp) * vertical
        dark = (0.55 * trim + 0.6 * gaps).clamp(max=0.8)
        return paint * (1 - dark)[:, None]
    z0, z1 = s.lo[:, 2], s.hi[:, 2]
    band = interval_coverage(v, z0 + 0.06, z1 - 0.05, fp)
    pillars = (interval_coverage(u_rel, 0.0, 0.12, fp) + interval_coverage(u_rel, face_w - 0.12, face_w, fp)
               + interval_coverage(u_rel, face_w / 2 - 0.06, face_w / 2 + 0.06, fp)).clamp(max=1.0)
    glass_mask = band * (1 - pillars) * vertical
    glass = s.color_b * (1.0 + 0.3 * fbm(uv, fp, 2.0, 5, offset=s.seed + 0.4))[:, None]
    return _lerp(paint, glass, glass_mask)


def _triplanar(s: Surface, scale: torch.Tensor, base_frequency: float, octaves: int, gain: float = 0.55):
    """Noise on curved surfaces: planar projections blended by the squared normal components."""
    p = s.p * scale
    weights = s.normal**2
    planes = ((1, 2), (0, 2), (0, 1))
    out = torch.zeros_like(s.footprint)
    for axis, (a, b) in enumerate(planes):
        wt = weights[:, axis]
        use = wt > 1e-3
        if bool(use.any()):
            idx = use.nonzero()[:, 0]
            uv = torch.stack([p[idx, a], p[idx, b]], 1)
            out[idx] += wt[idx] * fbm(uv, s.footprint[idx], base_frequency, octaves, gain, offset=s.seed[idx] + 0.13 * axis)
    return out / weights.sum(1).clamp(min=1e-6)


def _shade_round(s: Surface, material: Material) -> torch.Tensor:
    if material == Material.METAL:
        n = _triplanar(s, torch.tensor([1.0, 1.0, 0.3]), 2.0, 5)
        bands = interval_coverage(s.p[:, 2], 0.0, 0.35, s.footprint)
        return s.color_a * ((1.0 + 0.12 * n) * (1 - 0.5 * bands))[:, None]
    if material == Material.BARK:
        n = _triplanar(s, torch.tensor([1.0, 1.0, 0.25]), 3.0, 6, gain=0.65)
        return s.color_a * (1.0 + 0.35 * n)[:, None]
    if material == Material.TYRE:
        return s.color_a * (1.0 + 0.3 * _triplanar(s, torch.tensor([1.0, 1.0, 1.0]), 4.0, 4))[:, None]
    # Foliage: clumps of light and dark leaves at several scales.
    n = _triplanar(s, torch.tensor([1.0, 1.0, 1.0]), 1.2, 8, gain=0.7)
    mix = (0.5 + 0.35 * n).clamp(0.0, 1.0)
    return _lerp(s.color_a, s.color_b, mix) * (1.0 + 0.1 * n)[:, None]


def _nearest_line_distance(x: torch.Tensor, lines: torch.Tensor):
    """Signed offset from each coordinate to the nearest of the sorted ``lines``: ``(n,)``."""
    idx = torch.searchsorted(lines, x).clamp(1, len(lines) - 1)
    left, right = lines[idx - 1], lines[idx]
    return torch.where(x - left < right - x, x - left, x - right)


def _shade_ground(world: World, p: torch.Tensor, fp: torch.Tensor) -> torch.Tensor:
    """Road (asphalt, lane markings, crossings), sidewalks (paving slabs) and lots (grass, dirt)."""
    grid = world.grid
    x, y = p[:, 0], p[:, 1]
    ox = _nearest_line_distance(x, torch.as_tensor(grid.x_lines, dtype=torch.float32))  # across NS streets
    oy = _nearest_line_distance(y, torch.as_tensor(grid.y_lines, dtype=torch.float32))  # across EW streets
    ax, ay = ox.abs(), oy.abs()
    rh, walk = grid.road_half_width, grid.road_half_width + grid.sidewalk_width
    colors = torch.as_tensor(world.ground_colors, dtype=torch.float32)
    uv = torch.stack([x, y], 1)
    seed = world.texture_seed

    road = torch.maximum(interval_coverage(ox, -rh, rh, fp), interval_coverage(oy, -rh, rh, fp))
    paved = torch.maximum(interval_coverage(ox, -walk, walk, fp), interval_coverage(oy, -walk, walk, fp))
    sidewalk = (paved - road).clamp(min=0.0)
    lot = 1.0 - paved

    # Asphalt: fine aggregate plus large repaired patches.
    aggregate = fbm(uv, fp, 1.0, 8, gain=0.62, offset=seed)
    patches = (fbm(uv, fp, 0.08, 3, offset=seed + 0.21) > 0.6).float() * fade(fp, 2.0)
    asphalt = colors[0] * (1.0 + 0.22 * aggregate - 0.15 * patches)[:, None]

    # Lane markings, away from the intersections (where the cross street's road is).
    outside_x_cross = 1.0 - interval_coverage(oy, -rh, rh, fp)  # on a NS street, not in a crossing
    outside_y_cross = 1.0 - interval_coverage(ox, -rh, rh, fp)
    line_w = 0.15
    centre_x = interval_coverage(ox, -line_w / 2, line_w / 2, fp) * pulse_coverage(y, 9.0, 0.0, 3.0, fp)
    centre_y = interval_coverage(oy, -line_w / 2, line_w / 2, fp) * pulse_coverage(x, 9.0, 0.0, 3.0, fp)
    edge_x = interval_coverage(ax, rh - 0.45, rh - 0.3, fp)
    edge_y = interval_coverage(ay, rh - 0.45, rh - 0.3, fp)
    zebra_x = pulse_coverage(ox, 1.1, 0.0, 0.55, fp) * interval_coverage(ax, 0.0, rh - 0.6, fp) * interval_coverage(ay, rh + 0.8, rh + 3.8, fp)
    zebra_y = pulse_coverage(oy, 1.1, 0.0, 0.55, fp) * interval_coverage(ay, 0.0, rh - 0.6, fp) * interval_coverage(ax, rh + 0.8, rh + 3.8, fp)
    marking = torch.maximum((centre_x + edge_x) * outside_x_cross + zebra_x, (centre_y + edge_y) * outside_y_cross + zebra_y)
    wear = 0.85 + 0.15 * fbm(uv, fp, 2.0, 4, offset=seed + 0.4)
    asphalt = _lerp(asphalt, colors[4] * wear[:, None], marking.clamp(0.0, 1.0))

    # Sidewalk: 0.6 m slabs with grout and per-slab tint.
    slab = 0.6
    grout = 1 - (1 - pulse_coverage(x, slab, 0.0, 0.02, fp)) * (1 - pulse_coverage(y, slab, 0.0, 0.02, fp))
    slab_tint = 1.0 + (hash01(torch.floor(x / slab).long(), torch.floor(y / slab).long()) - 0.5) * 0.25 * fade(fp, slab)
    paving = colors[1] * (slab_tint * (1.0 + 0.12 * fbm(uv, fp, 2.0, 6, offset=seed + 0.6)) * (1 - 0.45 * grout))[:, None]

    # Lots: grass with dirt where a coarse noise is low.
    coarse = fbm(uv, fp, 0.12, 4, offset=seed + 0.8)
    dirt_share = ((coarse + 0.4) / 0.8).clamp(0.0, 1.0)
    blades = fbm(uv, fp, 3.0, 6, gain=0.7, offset=seed + 0.9)
    grass = _lerp(colors[2], colors[3], dirt_share) * (1.0 + 0.3 * blades)[:, None]

    return asphalt * road[:, None] + paving * sidewalk[:, None] + grass * lot[:, None]


def _shade_sky(world: World, d: torch.Tensor, pixel_angle: float) -> torch.Tensor:
    """Sky radiance from unit directions ``d`` ``(n, 3)``: a horizon-to-zenith gradient and clouds."""
    sky = world.sky
    elevation = d[:, 2].clamp(min=0.0)
    zenith = torch.tensor(sky.zenith, dtype=torch.float32)
    horizon = torch.tensor(sky.horizon, dtype=torch.float32)
    base = _lerp(horizon.expand_as(d), zenith.expand_as(d), elevation.sqrt())
    # Clouds on a virtual plane above the camera; the plane coordinate is a function of direction.
    lift = elevation + 0.04
    q = d[:, :2] / lift[:, None] * sky.cloud_scale
    footprint = pixel_angle * sky.cloud_scale / lift**2
    density = fbm(q, footprint, 0.5, 6, gain=0.55, offset=world.texture_seed + 0.35)
    cover = ((density - (1.0 - 2.0 * sky.cloud_cover)) / 1.2).clamp(0.0, 1.0)
    cloud = torch.tensor(sky.cloud, dtype=torch.float32) * (0.85 + 0.15 * density.clamp(-1, 1))[:, None]
    return _lerp(base, cloud, cover * 0.9)


# ---------------------------------------------------------------------------------------------
# Binning and intersection
# ---------------------------------------------------------------------------------------------

_CORNER_BITS = np.array([[(i >> 0) & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)], dtype=bool)
_EDGES = np.array([(i, i | (1 << b)) for i in range(8) for b in range(3) if not i & (1 << b)])  # (12, 2)


def _pixel_rects(bounds: np.ndarray, R: np.ndarray, c: np.ndarray, camera: Camera) -> np.ndarray:
    """Conservative pixel-index rectangles covered by boxes seen from one camera.

    The box is clipped at the near plane: its projected region is the hull of the projected
    corners in front of the plane and of the points where its edges cross it.

    Args:
        bounds: ``(N, 6)`` boxes in ``W``. R: ``(3, 3)`` ``R_world_cam``. c: ``(3,)`` camera centre.

    Returns:
        ``(N, 4)`` int ``(u0, u1, v0, v1)`` inclusive, clipped to the image; ``u0 > u1`` if empty.
    """
    corners = np.where(_CORNER_BITS[None], bounds[:, None, 3:], bounds[:, None, :3])  # (N, 8, 3)
    cam = (corners - c) @ R  # rows are R^T (q - c)
    z = cam[..., 2]
    z0, z1 = z[:, _EDGES[:, 0]], z[:, _EDGES[:, 1]]
    s = np.where(np.abs(z1 - z0) > 1e-12, (NEAR_M - z0) / np.where(np.abs(z1 - z0) > 1e-12, z1 - z0, 1.0), -1.0)
    crossing = (s > 0) & (s < 1)
    edge_pts = cam[:, _EDGES[:, 0]] + s[..., None] * (cam[:, _EDGES[:, 1]] - cam[:, _EDGES[:, 0]])
    pts = np.concatenate([cam, edge_pts], 1)  # (N, 20, 3)
    valid = np.concatenate([z >= NEAR_M, crossing], 1)
    pz = np.where(valid, np.maximum(pts[..., 2], NEAR_M), 1.0)
    u = camera.fx * pts[..., 0] / pz + camera.cx
    v = camera.fy * pts[..., 1] / pz + camera.cy
    big = 1e9
    u_min = np.where(valid, u, big).min(1)
    u_max = np.where(valid, u, -big).max(1)
    v_min = np.where(valid, v, big).min(1)
    v_max = np.where(valid, v, -big).max(1)
    margin = 1.0  # pixels; absorbs float differences between this and the float32 ray test
    rect = np.stack([
        np.ceil(np.clip(u_min - margin, -1, camera.width)),
        np.floor(np.clip(u_max + margin, -1, camera.width)),
        np.ceil(np.clip(v_min - margin, -1, camera.height)),
        np.floor(np.clip(v_max + margin, -1, camera.height)),
    ], 1).astype(np.int64)
    rect[:, 0] = np.maximum(rect[:, 0], 0)
    rect[:, 2] = np.maximum(rect[:, 2], 0)
    rect[:, 1] = np.minimum(rect[:, 1], camera.width - 1)
    rect[:, 3] = np.minimum(rect[:, 3], camera.height - 1)
    empty = ~valid.any(1)
    rect[empty, 0], rect[empty, 1] = 1, 0
    return rect


def _bin_pairs(bounds: np.ndarray, R: np.ndarray, c: np.ndarray, camera: Camera, tiles_x: int):
    """(primitive, tile) pairs for one view: every tile a culled primitive's rectangle touches.

    Returns:
        ``(prim (P,), tile (P,))`` int64 arrays, tiles numbered row-major within the view.
    """
    near = np.maximum(np.maximum(bounds[:, :3] - c, c - bounds[:, 3:]), 0.0)
    candidates = np.nonzero((near**2).sum(1) <= CULL_DISTANCE_M**2)[0]
    rect = _pixel_rects(bounds[candidates], R, c, camera)
    keep = (rect[:, 0] <= rect[:, 1]) & (rect[:, 2] <= rect[:, 3])
    candidates, rect = candidates[keep], rect[keep] // TILE
    nx = rect[:, 1] - rect[:, 0] + 1
    ny = rect[:, 3] - rect[:, 2] + 1
    counts = nx * ny
    total = int(counts.sum())
    prim = np.repeat(candidates, counts)
    local = np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts)
    tx = np.repeat(rect[:, 0], counts) + local % np.repeat(nx, counts)
    ty = np.repeat(rect[:, 2], counts) + local // np.repeat(nx, counts)
    return prim, ty * tiles_x + tx


def _keys(t: torch.Tensor, prim: torch.Tensor) -> torch.Tensor:
    """Sortable int64 keys ``(t_bits << 32) | prim`` for ``t >= 0`` (IEEE order = integer order)."""
    return (t.contiguous().view(torch.int32).to(torch.int64) << 32) | prim[:, None]


def _intersect_boxes(rel_lo, rel_hi, inv_d):
    """Slab test. rel_lo, rel_hi: ``(P, 3)`` box corners minus the ray origin; inv_d: ``(P, T2, 3)``.

    Returns ``(P, T2)`` entry distance (ray parameter), +inf where missed. Cameras are never inside
    a box, so a hit always has a positive entry distance.
    """
    t0 = rel_lo[:, None, :] * inv_d
    t1 = rel_hi[:, None, :] * inv_d
    t_near = torch.minimum(t0, t1).amax(-1)
    t_far = torch.maximum(t0, t1).amin(-1)
    return torch.where((t_near <= t_far) & (t_near > 0), t_near, torch.inf)


def _intersect_cylinders(rel, radius, z_lo, z_hi, d, a_xy):
    """Vertical cylinders. rel: ``(P, 2)`` axis minus origin (xy); radius, z_lo, z_hi: ``(P,)`` with
    z relative to the origin; d: ``(P, T2, 3)``; a_xy: ``(P, T2)`` = dx^2 + dy^2.

    Returns ``(P, T2)`` nearest positive distance on the side wall within [z_lo, z_hi], else +inf.
    """
    b = d[..., 0] * rel[:, None, 0] + d[..., 1] * rel[:, None, 1]
    c = (rel**2).sum(1) - radius**2
    disc = b * b - a_xy * c[:, None]
    t = (b - disc.clamp(min=0.0).sqrt()) / a_xy.clamp(min=1e-12)
    z = t * d[..., 2]
    hit = (disc >= 0) & (t > 0) & (z >= z_lo[:, None]) & (z <= z_hi[:, None])
    return torch.where(hit, t, torch.inf)


def _intersect_spheres(rel, radius, d, a):
    """Spheres. rel: ``(P, 3)`` centre minus origin; radius ``(P,)``; d ``(P, T2, 3)``; a ``(P, T2)`` = |d|^2."""
    b = (d * rel[:, None, :]).sum(-1)
    c = (rel**2).sum(1) - radius**2
    disc = b * b - a * c[:, None]
    t = (b - disc.clamp(min=0.0).sqrt()) / a
    return torch.where((disc >= 0) & (t > 0), t, torch.inf)


def _camera_rays(camera: Camera) -> np.ndarray:
    """``(H, W, 3)`` float64 ray directions ``K^-1 [u, v, 1]`` through the pixel centres."""
    v, u = np.meshgrid(np.arange(camera.height, dtype=np.float64), np.arange(camera.width, dtype=np.float64),
                       indexing="ij")
    return np.stack([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, np.ones_like(u)], -1)


def _to_tiles(x: torch.Tensor) -> torch.Tensor:
    """``(V, H, W, C)`` with H, W multiples of TILE -> ``(V * H/T * W/T, T*T, C)``."""
    V, H, W, C = x.shape
    x = x.view(V, H // TILE, TILE, W // TILE, TILE, C).permute(0, 1, 3, 2, 4, 5)
    return x.reshape(V * (H // TILE) * (W // TILE), TILE * TILE, C)


def _from_tiles(x: torch.Tensor, V: int, H: int, W: int) -> torch.Tensor:
    """Inverse of :func:`_to_tiles` for a ``(V * tiles, T*T)`` tensor -> ``(V, H, W)``."""
    x = x.view(V, H // TILE, W // TILE, TILE, TILE).permute(0, 1, 3, 2, 4)
    return x.reshape(V, H, W)


@dataclass
class _Hits:
    """Nearest hit of every pixel ray, flattened over views: ``(n,)`` each with ``n = V * H * W``."""

    t: torch.Tensor  # ray parameter = z-depth; +inf for sky
    prim: torch.Tensor  # int64 primitive index, -1 for ground or sky
    ground: torch.Tensor  # bool
    view: torch.Tensor  # int64 view index of each ray


def _cast(world: World, dirs: np.ndarray, centers: np.ndarray, R: np.ndarray, camera: Camera) -> _Hits:
    """Nearest intersection of every pixel ray of every view.

    Args:
        dirs: ``(V, H, W, 3)`` world ray directions (camera-z = 1). centers: ``(V, 3)``.
        R: ``(V, 3, 3)`` ``R_world_cam`` per view.
    """
    V, H, W, _ = dirs.shape
    Hp, Wp = -(-H // TILE) * TILE, -(-W // TILE) * TILE
    tiles_x, tiles_per_view = Wp // TILE, (Hp // TILE) * (Wp // TILE)
    padded = np.pad(dirs, ((0, 0), (0, Hp - H), (0, Wp - W), (0, 0)), mode="edge")
    d_tiles = _to_tiles(torch.from_numpy(padded.astype(np.float32)))  # (V * tiles, T2, 3)
    # Tiny components would give inf * 0 = nan in the slab test; nudge them (1e-12 rad error).
    safe = torch.where(d_tiles.abs() < 1e-12, torch.full_like(d_tiles, 1e-12), d_tiles)
    inv_tiles = 1.0 / safe

    prims = world.primitives
    bounds = prims.bounds()
    nb, nc = len(prims.boxes), len(prims.cylinders)
    keys = torch.full((V * tiles_per_view * TILE * TILE,), _NO_HIT, dtype=torch.int64)
    lane = torch.arange(TILE * TILE)
    for view in range(V):
        prim, tile = _bin_pairs(bounds, R[view], centers[view], camera, tiles_x)
        tile = tile + view * tiles_per_view
        c = centers[view]
        for kind in ("box", "cylinder", "sphere"):
            if kind == "box":
                sel = prim < nb
            elif kind == "cylinder":
                sel = (prim >= nb) & (prim < nb + nc)
            else:
                sel = prim >= nb + nc
            if not sel.any():
                continue
            p_idx, t_idx = prim[sel], torch.from_numpy(tile[sel])
            if kind == "box":
                box = prims.boxes[p_idx]
                rel_lo = torch.from_numpy((box[:, :3] - c).astype(np.float32))
                rel_hi = torch.from_numpy((box[:, 3:] - c).astype(np.float32))
                t = _intersect_boxes(rel_lo, rel_hi, inv_tiles[t_idx])
            elif kind == "cylinder":
                cyl = prims.cylinders[p_idx - nb]
                rel = torch.from_numpy((cyl[:, :2] - c[:2]).astype(np.float32))
                f32 = lambda a: torch.from_numpy(a.astype(np.float32))  # noqa: E731
                d = d_tiles[t_idx]
                a_xy = d[..., 0] ** 2 + d[..., 1] ** 2
                t = _intersect_cylinders(rel, f32(cyl[:, 2]), f32(cyl[:, 3] - c[2]), f32(cyl[:, 4] - c[2]), d, a_xy)
            else:
                sph = prims.spheres[p_idx - nb - nc]
                rel = torch.from_numpy((sph[:, :3] - c).astype(np.float32))
                d = d_tiles[t_idx]
                t = _intersect_spheres(rel, torch.from_numpy(sph[:, 3].astype(np.float32)), d, (d**2).sum(-1))
            ray = (t_idx[:, None] * (TILE * TILE) + lane).reshape(-1)
            keys.scatter_reduce_(0, ray, _keys(t, torch.from_numpy(p_idx)).reshape(-1), "amin")

    keys = _from_tiles(keys.view(-1, TILE * TILE), V, Hp, Wp)[:, :H, :W].reshape(-1)
    t_obj = (keys >> 32).to(torch.int32).view(torch.float32)
    prim = keys & 0xFFFFFFFF
    dz = torch.from_numpy(dirs[..., 2].astype(np.float32)).reshape(V, -1)
    height = torch.from_numpy(centers[:, 2].astype(np.float32))[:, None]
    t_ground = torch.where(dz < -1e-9, height / -dz.clamp(max=-1e-9), torch.inf).reshape(-1)
    ground = t_ground < t_obj
    t = torch.minimum(t_obj, t_ground)
    prim = torch.where(ground | torch.isinf(t_obj), -1, prim)
    view = torch.arange(V).repeat_interleave(H * W)
    return _Hits(t=t, prim=prim, ground=ground, view=view)


def _box_normals(lo: torch.Tensor, hi: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
    """Outward normal of the face a ray enters: the axis whose slab it enters last. ``(n, 3)``.

    Args:
        lo, hi: ``(n, 3)`` box corners relative to the ray origin. d: ``(n, 3)`` directions.
    """
    safe = torch.where(d.abs() < 1e-12, torch.full_like(d, 1e-12), d)
    t_near = torch.minimum(lo / safe, hi / safe)
    axis = t_near.argmax(1, keepdim=True)
    normal = torch.zeros_like(d)
    normal.scatter_(1, axis, -torch.sign(safe.gather(1, axis)))
    return normal


# ---------------------------------------------------------------------------------------------
# Public API
# ---------------------------------------------------------------------------------------------


def render_views(world: World, T_world_cams, camera: Camera, exposure=1.0) -> tuple[torch.Tensor, torch.Tensor]:
    """Render several views of ``world`` at once (e.g. the two cameras of a stereo frame).

    Each view is a pure function of ``(world, its pose, camera, exposure)``: rendering a view
    alone or together with others gives the same pixels.

    Args:
        world: the scene.
        T_world_cams: ``(V, 4, 4)`` (or ``(4, 4)``) camera poses in the world frame ``W``.
        camera: intrinsics and image size shared by all views.
        exposure: scalar or ``(V,)`` gain on the linear radiance (1 = nominal).

    Returns:
        ``(rgb, depth)``: ``(V, H, W, 3)`` float32 display values in [0, 1] and ``(V, H, W)``
        float32 z-depth in metres (+inf where the ray sees the sky).
    """
    T = np.asarray(T_world_cams, dtype=np.float64)
    if T.shape == (4, 4):
        T = T[None]
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"T_world_cams must be (V, 4, 4) or (4, 4), got {T.shape}")
    V, H, W = len(T), camera.height, camera.width
    R, centers = T[:, :3, :3], T[:, :3, 3]
    dirs = np.einsum("vij,hwj->vhwi", R, _camera_rays(camera))  # (V, H, W, 3) float64
    with torch.no_grad():
        hits = _cast(world, dirs, centers, R, camera)
        d = torch.from_numpy(dirs.astype(np.float32)).reshape(-1, 3)
        o = torch.from_numpy(centers.astype(np.float32))[hits.view]
        rgb = torch.zeros(V * H * W, 3)
        ray_len = d.norm(dim=1)
        pixel_angle = 1.0 / camera.fx

        sky = torch.isinf(hits.t)
        if bool(sky.any()):
            idx = sky.nonzero()[:, 0]
            rgb[idx] = _shade_sky(world, d[idx] / ray_len[idx, None], pixel_angle)

        surface = ~sky
        idx = surface.nonzero()[:, 0]
        t = hits.t[idx]
        p = o[idx] + t[:, None] * d[idx]
        dist = t * ray_len[idx]
        albedo = torch.zeros(len(idx), 3)
        normal = torch.zeros(len(idx), 3)
        normal[:, 2] = 1.0  # ground
        on_ground = hits.ground[idx]
        # Footprint of a pixel on the surface; grazing angles widen it (clamped, as anisotropic
        # filtering would, so that the road keeps some detail along the view direction).
        cos_floor = 0.2
        if bool(on_ground.any()):
            g = on_ground.nonzero()[:, 0]
            cos = (d[idx[g], 2].abs() / ray_len[idx[g]]).clamp(min=cos_floor)
            albedo[g] = _shade_ground(world, p[g], dist[g] * pixel_angle / cos)

        objects = ~on_ground
        if bool(objects.any()):
            j = objects.nonzero()[:, 0]
            prim = hits.prim[idx[j]]
            prims = world.primitives
            nb, nc = len(prims.boxes), len(prims.cylinders)
            bounds = torch.from_numpy(prims.bounds().astype(np.float32))
            lo, hi = bounds[prim, :3], bounds[prim, 3:]
            n = torch.zeros(len(j), 3)
            dj = d[idx[j]]
            is_box, is_cyl = prim < nb, (prim >= nb) & (prim < nb + nc)
            is_sph = prim >= nb + nc
            if bool(is_box.any()):
                b = is_box.nonzero()[:, 0]
                ob = o[idx[j[b]]]
                n[b] = _box_normals(lo[b] - ob, hi[b] - ob, dj[b])
            if bool(is_cyl.any()):
                cidx = is_cyl.nonzero()[:, 0]
                axis = torch.from_numpy(prims.cylinders[:, :2].astype(np.float32))[prim[cidx] - nb]
                radial = p[j[cidx], :2] - axis
                n[cidx, :2] = radial / radial.norm(dim=1, keepdim=True).clamp(min=1e-9)
            if bool(is_sph.any()):
                sidx = is_sph.nonzero()[:, 0]
                centre = torch.from_numpy(prims.spheres[:, :3].astype(np.float32))[prim[sidx] - nb - nc]
                radial = p[j[sidx]] - centre
                n[sidx] = radial / radial.norm(dim=1, keepdim=True).clamp(min=1e-9)
            normal[j] = n
            cos = ((n * dj).sum(1).abs() / ray_len[idx[j]]).clamp(min=cos_floor)
            app = torch.from_numpy(prims.appearance.astype(np.float32))[prim]
            surf = Surface(p=p[j], normal=n, footprint=dist[j] * pixel_angle / cos, app=app, lo=lo, hi=hi)
            albedo[j] = _shade_objects(surf)

        sun = torch.from_numpy(world.sun_direction.astype(np.float32))
        light = world.ambient + world.diffuse * (normal @ sun).clamp(min=0.0)
        rgb[idx] = albedo * light[:, None]

        gain = torch.as_tensor(np.broadcast_to(np.asarray(exposure, dtype=np.float32), (V,)).copy())
        rgb = rgb.view(V, H * W, 3) * gain[:, None, None]
        rgb = rgb.clamp(0.0, 1.0).pow(GAMMA).view(V, H, W, 3)
        depth = hits.t.view(V, H, W)
    return rgb, depth


def _shade_objects(s: Surface) -> torch.Tensor:
    """Albedo ``(n, 3)`` of object surfaces, dispatched on their material."""
    material = s.app[:, APP_MATERIAL].round().long()
    albedo = torch.zeros(len(material), 3)
    for m in torch.unique(material).tolist():
        idx = (material == m).nonzero()[:, 0]
        sub = s.take(idx)
        m = Material(m)
        if m in (Material.BRICK, Material.PLASTER, Material.PANEL):
            albedo[idx] = _shade_facade(sub, m)
        elif m == Material.STONE_WALL:
            albedo[idx] = _shade_stone_wall(sub)
        elif m in (Material.CAR_PAINT, Material.CAR_CABIN):
            albedo[idx] = _shade_car(sub, cabin=m == Material.CAR_CABIN)
        else:
            albedo[idx] = _shade_round(sub, m)
    return albedo.clamp(0.0, 1.0)


def to_uint8(rgb: torch.Tensor) -> np.ndarray:
    """Quantise display values in [0, 1] to uint8 (round to nearest)."""
    return (rgb.clamp(0.0, 1.0) * 255.0 + 0.5).to(torch.uint8).numpy()


def render_frame(world: World, T_world_cam, camera: Camera, exposure: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Render one view.

    Args:
        world: the scene. T_world_cam: ``(4, 4)`` camera pose in ``W``. camera: intrinsics and size.

    Returns:
        ``(rgb, depth)``: ``(H, W, 3)`` uint8 and ``(H, W)`` float32 z-depth in metres (+inf: sky).
    """
    rgb, depth = render_views(world, np.asarray(T_world_cam)[None], camera, exposure)
    return to_uint8(rgb[0]), depth[0].numpy()


def stereo_poses(T_world_cam0: np.ndarray, left_offset: float, baseline: float) -> np.ndarray:
    """``(2, 4, 4)`` poses of the left and right colour cameras, shifted along cam0's x axis."""
    T = np.repeat(np.asarray(T_world_cam0, dtype=np.float64)[None], 2, 0)
    T[0, :3, 3] += left_offset * T[0, :3, 0]
    T[1, :3, 3] += (left_offset + baseline) * T[1, :3, 0]
    return T


def render_stereo(world: World, T_world_cam0, camera: Camera, left_offset: float = 0.06, baseline: float = 0.54,
                  exposure: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Render a rectified stereo frame like KITTI's colour pair (cam2, cam3) from cam0's pose.

    Returns:
        ``(left, right, depth_left)``: two ``(H, W, 3)`` uint8 images and the left view's
        ``(H, W)`` float32 z-depth (+inf: sky).
    """
    rgb, depth = render_views(world, stereo_poses(T_world_cam0, left_offset, baseline), camera, exposure)
    images = to_uint8(rgb)
    return images[0], images[1], depth[0].numpy()
