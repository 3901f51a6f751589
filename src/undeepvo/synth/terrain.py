"""The ground of the synthetic world: a smooth height field and its exact ray intersection.

``h(x, y) = slope . (x, y) + sum_i a_i sin(k_i . (x, y) + phi_i)`` in the world frame ``W`` (x east,
y north, z up; metres). Worlds use a few long waves (wavelengths of 150 to 800 m) scaled so that
the grade ``|grad h|`` never exceeds a chosen bound (about 5 %); ``slope`` (a plane) exists for
tests with a closed-form answer, and a terrain without waves or slope is the flat plane ``z = 0``.

Ray intersection (:func:`intersect_terrain`) is exact up to float32 rounding: along a ray
``o + t d`` the gap ``f(t) = o_z + t d_z - h(o + t d)`` is a sum of sinusoids in ``t`` whose second
derivative is bounded by ``C = sum_i a_i (k_i . d)^2``. Stepping by the first root of the lower
bound ``f + f' s - C s^2 / 2`` can never jump over a root, and as soon as the upper bound
``f + f' s + C s^2 / 2`` has a root too, the first root is bracketed in an interval on which
``f`` is strictly decreasing; two safeguarded Halley steps then finish it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

# Rays that reach this horizontal distance without meeting the ground see the sky: beyond
# the 80 m depth cap and the objects' cull distance, and a horizon band only a pixel high.
TERRAIN_RANGE_M = 400.0
_MARCH_STEPS = 40  # safe steps before giving up on a (grazing) ray; typical rays need 2 to 8
_NEWTON_STEPS = 2  # Halley steps from the tangent's root: ~1e-7 relative


@dataclass(frozen=True, eq=False)
class Terrain:
    """``h(x, y) = slope . xy + sum_i amplitude_i sin(wave_i . xy + phase_i)``.

    Attributes:
        wave: ``(K, 2)`` wave vectors in radians per metre.
        amplitude: ``(K,)`` metres. phase: ``(K,)`` radians.
        slope: ``(2,)`` grade of an added plane (0 for generated worlds).
    """

    wave: np.ndarray
    amplitude: np.ndarray
    phase: np.ndarray
    slope: np.ndarray

    def __post_init__(self):
        k = len(self.amplitude)
        if self.wave.shape != (k, 2) or self.phase.shape != (k,) or self.slope.shape != (2,):
            raise ValueError("terrain needs wave (K, 2), amplitude (K,), phase (K,), slope (2,)")

    @classmethod
    def flat(cls, slope=(0.0, 0.0)) -> "Terrain":
        """The plane ``z = slope . xy`` (``z = 0`` by default)."""
        return cls(np.zeros((0, 2)), np.zeros(0), np.zeros(0), np.asarray(slope, dtype=np.float64))

    def _arg(self, xy: np.ndarray) -> np.ndarray:
        return np.asarray(xy, dtype=np.float64) @ self.wave.T + self.phase

    def height(self, xy) -> np.ndarray:
        """Ground height ``(...)`` at points ``xy`` ``(..., 2)``."""
        xy = np.asarray(xy, dtype=np.float64)
        return xy @ self.slope + (self.amplitude * np.sin(self._arg(xy))).sum(-1)

    def gradient(self, xy) -> np.ndarray:
        """``(..., 2)`` gradient ``(dh/dx, dh/dy)``: the grade along x and y."""
        xy = np.asarray(xy, dtype=np.float64)
        return self.slope + (self.amplitude * np.cos(self._arg(xy))) @ self.wave

    def normal(self, xy) -> np.ndarray:
        """``(..., 3)`` upward unit normals."""
        g = self.gradient(xy)
        n = np.concatenate([-g, np.ones(g.shape[:-1] + (1,))], -1)
        return n / np.linalg.norm(n, axis=-1, keepdims=True)

    @property
    def max_grade(self) -> float:
        """An upper bound of ``|grad h|`` everywhere."""
        return float(np.linalg.norm(self.slope) + (self.amplitude * np.linalg.norm(self.wave, axis=1)).sum())


def make_terrain(rng: np.random.Generator, max_grade: float, terms: int = 3) -> Terrain:
    """Rolling hills: ``terms`` waves of 150 to 800 m in random directions, ``|grad h| <= max_grade``.

    The grade budget is split evenly-ish between the waves; each wave's amplitude is its grade
    share divided by its wave number, so long waves make the big height differences.
    """
    wavelength = np.sort(np.exp(rng.uniform(np.log(150.0), np.log(800.0), terms)))[::-1]
    direction = rng.uniform(0, 2 * np.pi, terms)
    k = 2 * np.pi / wavelength
    share = rng.uniform(0.6, 1.0, terms)
    grade = max_grade * share / share.sum()
    wave = np.stack([np.cos(direction), np.sin(direction)], 1) * k[:, None]
    return Terrain(wave=wave, amplitude=grade / k, phase=rng.uniform(0, 2 * np.pi, terms), slope=np.zeros(2))


@dataclass(frozen=True)
class TerrainTensors:
    """A terrain in the float32 tensor form :func:`intersect_terrain` uses (built once per world)."""

    wave: torch.Tensor  # (K, 2)
    amplitude: torch.Tensor  # (K,)
    slope: torch.Tensor  # (2,)
    terrain: Terrain


def terrain_tensors(terrain: Terrain) -> TerrainTensors:
    f32 = lambda a: torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))  # noqa: E731
    return TerrainTensors(f32(terrain.wave), f32(terrain.amplitude), f32(terrain.slope), terrain)


def origin_phases(terrain: Terrain, origins: np.ndarray) -> np.ndarray:
    """``(n, K)`` phases ``k . o_xy + phi`` reduced to ``[0, 2 pi)`` in float64.

    Reducing them before the float32 iterations keeps the sines accurate kilometres from the
    origin; the iterations then only add ``t (k . d)``, a few radians at most.
    """
    return np.mod(np.asarray(origins, dtype=np.float64)[:, :2] @ terrain.wave.T + terrain.phase, 2 * np.pi)


def intersect_terrain(tt: TerrainTensors, origins: np.ndarray, d: torch.Tensor, t_max: torch.Tensor,
                      ray_origin: torch.Tensor | None = None) -> torch.Tensor:
    """First intersection ``t`` of rays ``o + t d`` with the terrain, +inf where there is none.

    Args:
        tt: the terrain's tensors.
        origins: ``(V, 3)`` float64 ray origins (one per group of rays, e.g. per view).
        d: ``(n, 3)`` float32 ray directions (any length; ``t`` is in units of ``|d|``).
        t_max: ``(n,)`` float32: hits beyond this are not wanted (the nearest object, the range).
        ray_origin: ``(n,)`` int64 index into ``origins`` for each ray (all 0 if None).

    Returns:
        ``(n,)`` float32 ``t`` of the first root in ``(0, t_max]``, +inf if none. A ray that
        starts below the ground gets +inf.
    """
    n = d.shape[0]
    if d.shape != (n, 3) or t_max.shape != (n,):
        raise ValueError(f"d must be (n, 3) and t_max (n,), got {tuple(d.shape)}, {tuple(t_max.shape)}")
    terrain = tt.terrain
    origins = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
    idx = torch.zeros(n, dtype=torch.int64) if ray_origin is None else ray_origin
    # Along a ray, f(t) = gap0 + t * climb - sum_k a_k (sin(omega_k t + phase_k) - sin(phase_k)):
    # relative to the origin, so that the float32 numbers stay small kilometres from it.
    # Per origin, one at a time: the same origin gives the same bits whatever else is cast.
    gap0 = np.array([o[2] - terrain.height(o[:2]) for o in origins])  # float64 height above the ground
    phases = np.stack([origin_phases(terrain, o[None])[0] for o in origins])  # (V, K)
    amp = [float(a) for a in terrain.amplitude]
    result = torch.full((n,), torch.inf)
    # Rays climbing faster than the steepest grade anywhere never meet the ground, nor do rays
    # from below it: drop them before any per-wave work (most sky rays). The code below works
    # on 1-D tensors per wave (K is 3 or so): much faster than (n, K) arrays for this torch.
    dx, dy, dz = d.unbind(1)
    sx, sy = (float(v) for v in terrain.slope)
    climb = dz - (dx * sx + dy * sy) if (sx or sy) else dz
    # The gap closes at most at G |d_xy| - climb per unit t (G: the steepest grade), so a ray
    # cannot meet the ground before gap0 / (G |d_xy| - climb): most rays that hit a building
    # near the camera, and every ray climbing faster than G, need no more work.
    closing = terrain.max_grade * torch.sqrt(dx * dx + dy * dy) - climb
    gap_ray = torch.from_numpy(gap0.astype(np.float32)).index_select(0, idx)
    keep = (closing > 0) & (gap_ray < closing * t_max)
    if not np.all(gap0 > 0):
        keep &= gap_ray > 0
    rays = torch.nonzero(keep).squeeze(1)
    if len(rays) == 0:
        return result
    dx, dy, climb, limit = (x.index_select(0, rays) for x in (dx, dy, climb, t_max))
    view = idx.index_select(0, rays)

    def per_view(values: np.ndarray, r: torch.Tensor) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(values, dtype=np.float32)).index_select(0, r)

    waves = [(float(k[0]), float(k[1])) for k in terrain.wave]
    omega = [dx * kx + dy * ky for kx, ky in waves]  # radians per unit t, per wave
    C = sum((a * om * om for a, om in zip(amp, omega)), torch.zeros_like(dx))  # bound on |f''|
    lower = climb - sum((a * om.abs() for a, om in zip(amp, omega)), torch.zeros_like(dx))  # bound on f' from below
    # At t = 0 the gap and its slope need no sines: f = gap0, f' = climb - sum a omega cos(phase).
    f = per_view(gap0, view)
    df = climb - sum(a * om * per_view(np.cos(phases[:, k]), view) for k, (a, om) in enumerate(zip(amp, omega)))
    offset = per_view(gap0 + (np.sin(phases) * terrain.amplitude).sum(1), view)
    phase = [per_view(phases[:, k], view) for k in range(len(amp))]
    # The first step, for every candidate at once (most rays are bracketed by it).
    hit, lo_t, hi_t, guess, go_on, t_next = _safe_step(torch, f, df, C, lower, torch.zeros(len(rays)), limit)
    hit = torch.nonzero(hit).squeeze(1)
    found_rows, found_lo, found_hi, found_guess = [hit], [lo_t[hit]], [hi_t[hit]], [guess[hit]]
    # The rest (grazing rays, a few hundred at most) march on in float64 numpy: per step, small
    # numpy arrays cost a fraction of torch's fixed overhead.
    rows = torch.nonzero(go_on).squeeze(1)
    if len(rows):
        r = rows.numpy()
        t = t_next.numpy()[r].astype(np.float64)
        om64 = [w.numpy()[r].astype(np.float64) for w in omega]
        ph64 = [w.numpy()[r].astype(np.float64) for w in phase]
        off64, cl64 = offset.numpy()[r].astype(np.float64), climb.numpy()[r].astype(np.float64)
        c64, low64, lim64 = (x.numpy()[r].astype(np.float64) for x in (C, lower, limit))
        alive = np.arange(len(r))
        for _ in range(_MARCH_STEPS):
            if len(alive) == 0:
                break
            ta = t[alive]
            arg = [ph[alive] + om[alive] * ta for om, ph in zip(om64, ph64)]
            fa = off64[alive] + ta * cl64[alive] - sum(a * np.sin(x) for a, x in zip(amp, arg))
            dfa = cl64[alive] - sum(a * om[alive] * np.cos(x) for a, om, x in zip(amp, om64, arg))
            hit, lo_t, hi_t, guess, go_on, t_step = _safe_step(np, fa, dfa, c64[alive], low64[alive], ta, lim64[alive])
            if hit.any():
                found_rows.append(torch.from_numpy(r[alive[hit]]))
                found_lo.append(torch.from_numpy(lo_t[hit].astype(np.float32)))
                found_hi.append(torch.from_numpy(hi_t[hit].astype(np.float32)))
                found_guess.append(torch.from_numpy(guess[hit].astype(np.float32)))
            t[alive] = t_step
            alive = alive[go_on]
    rows = torch.cat(found_rows)
    if len(rows) == 0:
        return result
    a, b, x = torch.cat(found_lo), torch.cat(found_hi), torch.cat(found_guess)
    n_found = len(rows)
    # Gather the rows' waves once, padded to whole SIMD blocks (so that the sines are the same
    # bits whatever the batch, see _batch_invariant), and refine them all together.
    pad = -n_found % _SIMD_BLOCK
    if pad:
        rows = torch.cat([rows, rows[-1:].expand(pad)])
        a, b, x = (torch.cat([v, v[-1:].expand(pad)]) for v in (a, b, x))
    om = [w.index_select(0, rows) for w in omega]
    ph = [w.index_select(0, rows) for w in phase]
    off, cl = offset.index_select(0, rows), climb.index_select(0, rows)

    def refine_terms(t):
        f, df, d2f = off + t * cl, cl, torch.zeros_like(t)
        for amp_k, om_k, ph_k in zip(amp, om, ph):
            arg = ph_k + om_k * t  # not addcmul: a fused multiply-add rounds differently
            wave = amp_k * torch.sin(arg)
            f = f - wave
            df = df - amp_k * om_k * torch.cos(arg)
            d2f = d2f + wave * om_k * om_k
        return f, df, d2f

    # A bracket cut at t_max may hold no root: then f(t_max) > 0, and the ray has no hit in range.
    f_b, _, _ = refine_terms(b)
    no_root = (b >= limit.index_select(0, rows)) & (f_b > 0)
    # Safeguarded Halley steps (cubic convergence) from the tangent's root, kept in the bracket
    # on which f is monotone.
    x = torch.minimum(torch.maximum(x, a), b)
    for _ in range(_NEWTON_STEPS):
        f, df, d2f = refine_terms(x)
        positive = f > 0
        a = torch.where(positive, x, a)
        b = torch.where(positive, b, x)
        x = (x - 2 * f * df / (2 * df * df - f * d2f)).clamp(min=a, max=b)
    x = torch.where(no_root, torch.inf, x)[:n_found]
    result[rays.index_select(0, rows[:n_found])] = x
    return result


def _safe_step(xp, f, df, C, lower, t, limit):
    """One step of the root march for rays at ``t`` with gap ``f`` and slope ``df`` (all ``(n,)``).

    ``xp`` is ``torch`` or ``numpy`` (the same formulas for float32 tensors and float64 arrays).

    Returns:
        ``(bracketed, lo, hi, guess, go_on, t_next)``: rays whose first root is now bracketed in
        ``[lo, hi]`` (with the tangent's root ``guess`` inside), rays to step on, and the next ``t``.
    """
    # Lower bound f + f's - Cs^2/2: its first positive root is a step that skips no root.
    root_lo = xp.sqrt(df * df + 2 * C * f)
    step = xp.where(df < 0, 2 * f / (root_lo - df), (df + root_lo) / xp.maximum(C, xp.asarray(1e-30, dtype=C.dtype)))
    step = xp.maximum(step, f / -lower)  # the Lipschitz step is safe too
    # Upper bound f + f's + Cs^2/2: once it reaches 0, a root is bracketed, on an interval where
    # f is strictly decreasing.
    disc = df * df - 2 * C * f
    step_hi = 2 * f / (xp.sqrt(xp.maximum(disc, xp.asarray(0.0, dtype=disc.dtype))) - df)
    done = (df < 0) & (disc >= 0) & (df + C * step_hi < 0)
    t_next = t + step
    in_range = t_next <= limit
    return done & in_range, t_next, xp.minimum(t + step_hi, limit), t - f / df, ~done & in_range & (lower < 0), t_next


_SIMD_BLOCK = 16  # torch's vectorised CPU loops take 2 x 8 floats per step and finish a tail with scalar code


def _batch_invariant(fn, x: torch.Tensor) -> torch.Tensor:
    """``fn(x)`` for a 1-D ``x``, the same bits for an element whatever the batch around it.

    Vectorised and scalar ``sin``/``cos`` may differ in the last bit, and which one an element
    gets depends on its position in the tensor; padding to whole SIMD blocks sends every element
    through the vector code, so a view renders identically alone or in a stereo pair.
    """
    n = x.shape[0]
    pad = -n % _SIMD_BLOCK
    if pad == 0:
        return fn(x)
    return fn(torch.cat([x, x.new_zeros(pad)]))[:n]


def _select(state: tuple, keep: torch.Tensor) -> tuple:
    """Rows ``keep`` of a per-ray state (tensors of ``n`` rows)."""
    return tuple(x.index_select(0, keep) for x in state)


def terrain_normals(tt: TerrainTensors, xy: torch.Tensor) -> torch.Tensor:
    """``(n, 3)`` float32 upward unit normals of the terrain at world points ``xy`` ``(n, 2)``."""
    x, y = xy.unbind(1)
    gx = torch.full_like(x, float(tt.terrain.slope[0]))
    gy = torch.full_like(x, float(tt.terrain.slope[1]))
    for (kx, ky), a, phase in zip(tt.terrain.wave.tolist(), tt.terrain.amplitude.tolist(), tt.terrain.phase.tolist()):
        c = _batch_invariant(torch.cos, x * kx + y * ky + phase) * a
        gx, gy = gx + c * kx, gy + c * ky
    inv = 1.0 / torch.sqrt(gx * gx + gy * gy + 1.0)
    return torch.stack([-gx * inv, -gy * inv, inv], 1)
