"""Sliding-window photometric back end: each frame tracked against a window of keyframes, and the
keyframes' poses optimised together (DSO / D3VO in spirit, on the depth network's metric depth).

:mod:`undeepvo.inference.refine` aligns each pair of frames alone, so its errors add up frame by
frame. Here every new frame ``j`` starts at the network's pose (``T_w_j = T_w_(j-1) @ T_(j-1)_j``)
and is aligned against all keyframes of the window at once: sparse high-gradient points of each
keyframe, lifted with that keyframe's predicted depth, are projected into frame ``j`` and their
photometric error is minimised over ``T_j_w`` (keyframe poses fixed). When the frame has moved far
enough from the last keyframe it becomes one, and the poses of all keyframes but the oldest are
optimised jointly on every ordered keyframe pair; the oldest is *fixed* as the gauge (not
marginalised: when it leaves the window its information is dropped). Depth is never optimised,
so the scale is the depth network's metric scale: there is no scale variable and no alignment.
The cost, its Jacobians and what it costs per frame are in ``docs/backends.md``.

Conventions (see :mod:`undeepvo`): ``T_a_b`` maps points of frame ``b`` into frame ``a``; the
state holds ``T_c_w`` (world to camera) per frame, updated by left increments
``T_c_w <- [R(w), v] T_c_w``; pose vectors are ``(tx, ty, tz, rx, ry, rz)`` of ``T_k_k1``; images
``(B, 3, H, W)`` in [0, 1], depth ``(B, 1, H, W)`` metres, ``K`` ``(3, 3)`` at the images' size.
A *stack* is ``(B, 4, h, w)``: grey, its ``d/du`` and ``d/dv``, and inverse depth, at one level.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from undeepvo.geometry.camera import Camera, scale_intrinsics
from undeepvo.geometry.pose import invert_se3, matrix_to_pose_vec, pose_vec_to_matrix
from undeepvo.geometry.warp import project, sample_image, transform_points
from undeepvo.inference.engine import BackendEngine, Engine
from undeepvo.inference.refine import (
    RefineSettings,
    _gray,
    _image_gradients,
    _increment,
    _point_gradient,
    block_maxima,
    huber_rho,
    huber_weight,
    refine_pose,
)


@dataclass(frozen=True)
class WindowSettings:
    """How the window back end tracks, chooses keyframes and optimises.

    Args:
        window: keyframes kept (the oldest is the fixed gauge of the joint optimisation).
        keyframe_translation: metres from the last keyframe beyond which a frame becomes a keyframe.
        keyframe_rotation_deg: degrees of rotation from the last keyframe beyond which it does.
        keyframe_visible_share: a frame also becomes a keyframe when fewer than this share of the
            last keyframe's points are still visible (and not occluded) in it.
        levels: pyramid levels, coarsest first, of tracking a frame against the newest keyframe;
            level ``s`` works at ``1 / 2**s`` of the network size.
        window_levels: levels of the tracking against all keyframes that follows, and of the
            window's joint optimisation (both start close to the optimum).
        track_iterations, window_iterations: damped Gauss-Newton iterations per level when tracking
            a frame and when optimising the window.
        huber: Huber threshold on the intensity residual (images in [0, 1]).
        points: points selected per keyframe at full size (one per block of the image), half as
            many at each coarser level.
        min_gradient: smallest intensity gradient (per pixel, images in [0, 1]) of a selected point.
        max_depth: points predicted farther than this (metres, e.g. sky) are not selected.
        occlusion_tolerance: a point is occluded in a frame when it lies more than this share
            behind the surface that frame's depth shows there.
        convergence: a level's iterations stop at a step whose largest entry is under this
            (metres and radians).
    """

    window: int = 6
    keyframe_translation: float = 1.0
    keyframe_rotation_deg: float = 3.0
    keyframe_visible_share: float = 0.7
    levels: tuple[int, ...] = (3, 2, 1, 0)
    window_levels: tuple[int, ...] = (1, 0)
    track_iterations: int = 5
    window_iterations: int = 3
    huber: float = 0.04
    points: int = 1500
    min_gradient: float = 0.001
    max_depth: float = 60.0
    occlusion_tolerance: float = 0.1
    convergence: float = 1e-4

    def __post_init__(self):
        checks = [
            (self.window >= 2, f"the window must hold at least 2 keyframes, got {self.window}"),
            (self.keyframe_translation > 0, f"keyframe_translation must be positive metres, got {self.keyframe_translation}"),
            (self.keyframe_rotation_deg > 0, f"keyframe_rotation_deg must be positive degrees, got {self.keyframe_rotation_deg}"),
            (0 <= self.keyframe_visible_share <= 1, f"keyframe_visible_share must lie in [0, 1], got {self.keyframe_visible_share}"),
            (len(self.levels) > 0 and all(int(s) == s and s >= 0 for s in self.levels),
             f"levels must be non-negative pyramid levels, got {self.levels}"),
            (len(self.window_levels) > 0 and all(int(s) == s and s >= 0 for s in self.window_levels),
             f"window_levels must be non-negative pyramid levels, got {self.window_levels}"),
            (self.track_iterations >= 1 and self.window_iterations >= 1,
             f"iterations must be >= 1, got track {self.track_iterations}, window {self.window_iterations}"),
            (self.huber > 0, f"the Huber threshold must be positive, got {self.huber}"),
            (self.points >= 1, f"points per keyframe must be >= 1, got {self.points}"),
            (self.min_gradient >= 0, f"min_gradient must be non-negative, got {self.min_gradient}"),
            (self.max_depth > 0, f"max_depth must be positive metres, got {self.max_depth}"),
            (self.occlusion_tolerance >= 0, f"occlusion_tolerance must be non-negative, got {self.occlusion_tolerance}"),
            (self.convergence >= 0, f"convergence must be non-negative, got {self.convergence}"),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(message)


# ---------------------------------------------------------------------------------------------
# Pure functions
# ---------------------------------------------------------------------------------------------


def frame_stacks(image: torch.Tensor, depth: torch.Tensor, levels: int) -> list[torch.Tensor]:
    """Stacks ``(B, 4, H / 2**s, W / 2**s)`` of levels ``s = 0 .. levels - 1`` of frames
    ``image`` ``(B, 3, H, W)`` with depth ``(B, 1, H, W)`` (images area-averaged; so is inverse
    depth, which is what averages well across an edge)."""
    if image.ndim != 4 or depth.shape != (image.shape[0], 1, *image.shape[-2:]):
        raise ValueError(f"image must be (B, 3, H, W) and depth (B, 1, H, W), got {tuple(image.shape)}, {tuple(depth.shape)}")
    H, W = image.shape[-2:]
    gray, inverse = _gray(image.float()), 1.0 / depth.float().clamp(min=1e-3)
    stacks = []
    for s in range(levels):
        size = (max(1, H // 2**s), max(1, W // 2**s))
        g = F.interpolate(gray, size=size, mode="area") if s else gray
        i = F.interpolate(inverse, size=size, mode="area") if s else inverse
        stacks.append(torch.cat([g, _image_gradients(g), i], 1))
    return stacks


def level_intrinsics(K: torch.Tensor, size: tuple[int, int], level: int) -> torch.Tensor:
    """``K`` ``(3, 3)`` of images of ``size = (H, W)`` at pyramid ``level`` (as :func:`frame_stacks` sizes it)."""
    H, W = size
    return scale_intrinsics(K, max(1, W // 2**level) / W, max(1, H // 2**level) / H)


def select_points(stack: torch.Tensor, K: torch.Tensor, count: int, min_gradient: float, max_depth: float):
    """DSO-style sparse points: the highest-gradient pixel of each block of about
    ``h * w / count`` pixels, so that points spread over the whole image.

    Args:
        stack: ``(B, 4, h, w)`` of the keyframes at one level. K: ``(3, 3)`` at that level.

    Returns:
        ``(points, intensity, usable)``: ``(B, M, 3)`` points in the keyframe's frame, ``(B, M)``
        their grey values, ``(B, M)`` bool: gradient at least ``min_gradient`` and depth under
        ``max_depth`` (``M`` is the number of blocks, the same for every keyframe).
    """
    if stack.ndim != 4 or stack.shape[1] != 4 or K.shape != (3, 3):
        raise ValueError(f"stack must be (B, 4, h, w) and K (3, 3), got {tuple(stack.shape)}, {tuple(K.shape)}")
    B, _, h, w = stack.shape
    block = max(1, round(math.sqrt(h * w / count)))
    gradient = (stack[:, 1] ** 2 + stack[:, 2] ** 2).sqrt()  # (B, h, w)
    gradient[:, [0, -1]] = 0.0  # the border's replicated differences are not gradients
    gradient[:, :, [0, -1]] = 0.0
    index = block_maxima(gradient.unsqueeze(1), block, partial=False)  # (B, M): whole blocks only
    v, u = index // w, index % w
    flat = index.unsqueeze(1)  # (B, 1, M)
    values = stack.flatten(2).gather(2, flat.expand(B, 4, -1))  # (B, 4, M)
    gray, z = values[:, 0], 1.0 / values[:, 3]
    grad = gradient.flatten(1).gather(1, flat[:, 0])
    x = (u.float() - K[0, 2]) / K[0, 0] * z
    y = (v.float() - K[1, 2]) / K[1, 1] * z
    usable = (grad >= min_gradient) & (z < max_depth)
    return torch.stack([x, y, z], -1), gray, usable


def photometric_residuals(T_c_w, pairs, points, intensity, usable, target_stacks, K, occlusion_tolerance):
    """Residuals of host-keyframe points projected into target frames.

    For pair ``(t, h)`` a point ``X`` of host ``h`` lands at ``X' = T_t_h X`` with
    ``T_t_h = T_t_w T_h_w^-1``; its residual is ``I_t(pi(X')) - I_h(x)``.

    Args:
        T_c_w: ``(n, 4, 4)`` float64 poses (world to camera) of the frames.
        pairs: ``(P, 2)`` long ``(target, host)`` indices into ``T_c_w``, grouped by target in
            ``G`` runs of equal length (``P = G * m``).
        points, intensity, usable: ``(n_host, M, 3)``, ``(n_host, M)``, ``(n_host, M)`` bool of the
            hosts (:func:`select_points`), indexed by the host index of ``pairs``.
        target_stacks: ``(G, 4, h, w)``: stack ``g`` is that of the ``g``-th run's target.
        K: ``(3, 3)`` at the stacks' level.

    Returns:
        ``(residual (P, M), valid (P, M) bool, linearisation)``; valid: usable, in front of the
        target, inside it and not occluded there; ``linearisation``: what :func:`pair_jacobians` needs.
    """
    P, M = len(pairs), points.shape[1]
    G = target_stacks.shape[0]
    if pairs.shape != (P, 2) or P % G or points.shape[2] != 3 or intensity.shape != points.shape[:2]:
        raise ValueError(f"pairs must be (P, 2) in {G} equal runs and points (n, M, 3), got {tuple(pairs.shape)}, {tuple(points.shape)}")
    target, host = pairs[:, 0], pairs[:, 1]
    T = (T_c_w[target] @ invert_se3(T_c_w[host])).float()  # (P, 4, 4) T_t_h
    X = points[host]  # (P, M, 3)
    moved = transform_points(T, X.transpose(1, 2).unsqueeze(-1))  # (P, 3, M, 1): warp.py's image layout
    Ks = K.float().expand(P, 3, 3)
    pix, in_front = project(moved, Ks)
    # One sampling per target: its runs' points side by side, (G, 2, m * M, 1).
    grid = pix.view(G, P // G, 2, M).transpose(1, 2).reshape(G, 2, -1, 1)
    sampled, inside = sample_image(target_stacks, grid)
    sampled = sampled.view(G, 4, P // G, M).transpose(1, 2).reshape(P, 4, M)
    moved = moved.view(P, 3, M)
    # Occlusion: the point lies behind the surface that the target's depth shows there.
    visible = moved[:, 2] * sampled[:, 3] < 1.0 + occlusion_tolerance
    valid = usable[host] & in_front.view(P, M) & inside.view(P, M) & visible
    return sampled[:, 0] - intensity[host], valid, (sampled[:, 1:3], moved, X, T[:, :3, :3], Ks)


def pair_jacobians(linearisation, with_host: bool = True):
    """``d residual / d xi`` ``(P, M, 6)`` of the target's and (``with_host``) the host's pose, for
    the left increments ``T_t_w <- [R(w), v] T_t_w`` and ``T_h_w <- [R(w), v] T_h_w``.

    With ``g = d r / d X'`` (image gradient times projection derivative) and ``q = R_t_h^T g``:
    ``J_target = [g, X' x g]`` and ``J_host = [-q, q x X]`` (the host's increment moves ``X``
    by ``-(v + w x X)`` in its own frame). Returns ``(J_target, J_host or None)``.
    """
    image_gradient, moved, X, R, Ks = linearisation
    g = _point_gradient(image_gradient, moved, Ks)  # (P, M, 3)
    J_target = torch.cat([g, torch.cross(moved.transpose(1, 2), g, dim=-1)], -1)
    if not with_host:
        return J_target, None
    q = g @ R  # rows: (R^T g)^T
    return J_target, torch.cat([-q, torch.cross(q, X, dim=-1)], -1)


def robust_cost(residual: torch.Tensor, valid: torch.Tensor, usable: torch.Tensor, huber: float) -> torch.Tensor:
    """Mean Huber cost (a scalar) over the ``usable`` points of residuals ``(P, M)``. A usable point
    that is not ``valid`` (it left the image or is occluded) costs what a residual at the threshold
    does: a mean over the valid points alone would let a step lower the cost by pushing points out."""
    lost = usable & ~valid
    return ((huber_rho(residual, huber) * valid).sum() + 0.5 * huber**2 * lost.sum()) / usable.sum().clamp(min=1)


def normal_equations(residual, weight, J_target, J_host, pairs, n: int):
    """Gauss-Newton system ``H xi = -b`` over ``n`` poses.

    Args:
        residual, weight: ``(P, M)``. J_target, J_host: ``(P, M, 6)`` (``J_host`` None: hosts fixed).
        pairs: ``(P, 2)`` ``(target, host)``.

    Returns:
        ``H`` ``(6n, 6n)`` and ``b`` ``(6n,)`` float64: ``sum J^T W J`` and ``sum J^T W r`` with
        ``J = [J_target | J_host]`` placed at the pair's two poses. Each pair's sums over its
        points are float32 products; their accumulation over pairs and the solve are float64.
    """
    J = J_target if J_host is None else torch.cat([J_target, J_host], -1)  # (P, M, 6 or 12)
    Jw = J * weight.unsqueeze(-1)
    blocks = (Jw.transpose(1, 2) @ J).double()  # (P, 6 or 12, 6 or 12)
    grads = (Jw.transpose(1, 2) @ residual.unsqueeze(-1))[..., 0].double()  # (P, 6 or 12)
    H = blocks.new_zeros(n, n, 6, 6)
    b = blocks.new_zeros(n, 6)
    sides = range(J.shape[-1] // 6)
    for i in sides:
        b.index_put_((pairs[:, i],), grads[:, 6 * i : 6 * i + 6], accumulate=True)
        for j in sides:
            H.index_put_((pairs[:, i], pairs[:, j]), blocks[:, 6 * i : 6 * i + 6, 6 * j : 6 * j + 6], accumulate=True)
    return H.transpose(1, 2).reshape(6 * n, 6 * n), b.reshape(6 * n)


def damped_step(H: torch.Tensor, b: torch.Tensor, free: torch.Tensor, damping: float) -> torch.Tensor:
    """Levenberg-Marquardt step ``(n, 6)`` float64 of the ``free`` poses (``(n,)`` bool), zero for the
    fixed ones: ``(H_ff + damping * diag(H_ff)) xi_f = -b_f`` for ``H`` ``(6n, 6n)``, ``b`` ``(6n,)``."""
    n = len(free)
    if H.shape != (6 * n, 6 * n) or b.shape != (6 * n,):
        raise ValueError(f"H must be (6n, 6n) and b (6n,) for n = {n}, got {tuple(H.shape)}, {tuple(b.shape)}")
    keep = free.repeat_interleave(6)
    H_ff = H[keep][:, keep]
    diag = torch.diagonal(H_ff).clamp(min=1e-9)
    xi = torch.zeros(n * 6, dtype=H.dtype, device=H.device)
    xi[keep] = torch.nan_to_num(-torch.linalg.solve(H_ff + damping * torch.diag(diag), b[keep]))
    return xi.view(n, 6)


def align_poses(T_c_w, free, pairs, level_points, level_stacks, level_K, levels, iterations: int, settings: WindowSettings):
    """Minimise the Huber photometric cost of ``pairs`` over the ``free`` poses, coarse to fine.

    Args:
        T_c_w: ``(n, 4, 4)`` float64 starting poses; free: ``(n,)`` bool.
        pairs: ``(P, 2)`` as for :func:`photometric_residuals`.
        level_points: per pyramid level, ``(points, intensity, usable)`` of the hosts.
        level_stacks: per level, the targets' ``(G, 4, h, w)``. level_K: per level, ``(3, 3)``.
        levels: the pyramid levels to run, coarsest first; iterations: the most steps per level.

    Returns:
        ``(T_c_w (n, 4, 4), valid (P, M))``: the optimised poses and the valid mask at the last
        level. A step is kept only when it lowers the cost, so the fit never gets worse; a level
        ends after ``iterations`` steps or at a step under ``settings.convergence``.
    """
    if T_c_w.ndim != 3 or T_c_w.shape[1:] != (4, 4) or free.shape != (len(T_c_w),):
        raise ValueError(f"T_c_w must be (n, 4, 4) and free (n,), got {tuple(T_c_w.shape)}, {tuple(free.shape)}")
    n = len(T_c_w)
    with_host = bool(free[pairs[:, 1]].any())
    for level in levels:
        args = (pairs, *level_points[level], level_stacks[level], level_K[level], settings.occlusion_tolerance)
        usable = level_points[level][2][pairs[:, 1]]
        r, valid, linearisation = photometric_residuals(T_c_w, *args)
        cost = robust_cost(r, valid, usable, settings.huber)
        damping, relinearise = 1e-3, True
        for _ in range(iterations):
            if relinearise:
                H, b = normal_equations(r, huber_weight(r, settings.huber) * valid, *pair_jacobians(linearisation, with_host), pairs, n)
            xi = damped_step(H, b, free, damping)
            if float(xi.abs().max()) < settings.convergence:
                break
            candidate = torch.where(free.view(n, 1, 1), _increment(xi) @ T_c_w, T_c_w)
            new_r, new_valid, new_linearisation = photometric_residuals(candidate, *args)
            new_cost = robust_cost(new_r, new_valid, usable, settings.huber)
            relinearise = bool(new_cost < cost)
            if relinearise:
                T_c_w, r, valid, linearisation, cost = candidate, new_r, new_valid, new_linearisation, new_cost
                damping = max(damping * 0.3, 1e-6)
            else:
                damping = min(damping * 10.0, 1e6)
    return T_c_w, valid


def is_keyframe(T_kf_frame: torch.Tensor, visible_share: float, settings: WindowSettings) -> bool:
    """Whether a frame at ``T_kf_frame`` ``(4, 4)`` from the last keyframe, where ``visible_share``
    of that keyframe's points are still visible, becomes a keyframe."""
    if T_kf_frame.shape != (4, 4):
        raise ValueError(f"T_kf_frame must be (4, 4), got {tuple(T_kf_frame.shape)}")
    cos = ((torch.trace(T_kf_frame[:3, :3]) - 1.0) / 2.0).clamp(-1.0, 1.0)
    return bool(T_kf_frame[:3, 3].norm() > settings.keyframe_translation
                or torch.rad2deg(torch.acos(cos)) > settings.keyframe_rotation_deg
                or visible_share < settings.keyframe_visible_share)


# ---------------------------------------------------------------------------------------------
# The engine
# ---------------------------------------------------------------------------------------------


@dataclass
class _Keyframe:
    """A keyframe: its stream index, stacks per level ``(1, 4, h, w)`` and points per level
    (``(1, M, 3)``, ``(1, M)``, ``(1, M)``)."""

    index: int
    stacks: list[torch.Tensor]
    points: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]


class WindowEngine(BackendEngine):
    """An :class:`~undeepvo.inference.engine.Engine` whose poses come from the sliding-window back
    end on the base engine's depth, started at the base engine's poses; depth is the base's.

    Causal: the pose emitted for frame ``j`` uses frames up to ``j`` only. ``pose_vectors`` of
    consecutive pairs (``frames_k[1:] == frames_k1[:-1]``, what inference passes) continue the
    stream when ``frames_k[0]`` is the last frame seen and start a new window otherwise; each
    emits ``T_(j-1)_j = inv(T_w_(j-1) as emitted) @ T_w_j`` so that chaining the output gives each
    frame's tracked pose. Other pairs are refined pair by pair (:func:`~undeepvo.inference.refine.refine_pose`)
    and leave the window as it is.
    """

    def __init__(self, base: Engine, settings: WindowSettings = WindowSettings()):
        super().__init__(base)
        self.settings = settings
        # One frame at a time: the window is state, so frames must arrive in order.
        self.workers = 1
        self.reset()

    def reset(self) -> None:
        """Forget the window; the next frame starts a new one at ``T_w = I``."""
        self._keyframes: list[_Keyframe] = []
        self._T_c_w = torch.zeros(0, 4, 4, dtype=torch.float64, device=self.device)  # of the keyframes
        self._level_points: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = []  # of the keyframes, per level
        self._T_w_last: torch.Tensor | None = None  # emitted pose of the last frame
        self._frames_seen = 0
        self._camera: Camera | None = None

    @property
    def keyframe_indices(self) -> list[int]:
        """Stream indices (0 = the window's first frame) of the keyframes now in the window."""
        return [kf.index for kf in self._keyframes]

    def pose_vectors(self, frames_k, frames_k1, camera: Camera | None = None):
        if frames_k.ndim != 4 or frames_k.shape != frames_k1.shape:
            raise ValueError(f"frames_k and frames_k1 must be one (N, 3, h, w) shape, got {tuple(frames_k.shape)}, {tuple(frames_k1.shape)}")
        device = self.device
        init = self.base.pose_vectors(frames_k, frames_k1, camera).float().to(device)
        net_camera = (camera if camera is not None else self.train_camera).resized(*self.size)
        K = net_camera.K_tensor(device=device)
        if len(frames_k) > 1 and not torch.equal(frames_k[1:], frames_k1[:-1]):
            depth_k = self.base.depth(frames_k, camera).float().to(device)
            depth_k1 = self.base.depth(frames_k1, camera).float().to(device)
            Ks = K.expand(len(frames_k), 3, 3)
            return refine_pose(frames_k.float().to(device), frames_k1.float().to(device), depth_k, Ks, init, RefineSettings(), depth_k1)
        frames = torch.cat([frames_k, frames_k1[-1:]])
        last = self._last_depth
        continues = (last is not None and self._T_w_last is not None and last[1] == camera and self._camera == camera
                     and torch.equal(last[0][-1], frames[0]))
        if continues:
            depth = torch.cat([last[2][-1:], self.base.depth(frames[1:], camera)])
        else:
            depth = self.base.depth(frames, camera)
            self.reset()
            self._camera = camera
            self._add_frame(frames[:1], depth[:1], None, K)
        self._last_depth = (frames, camera, depth)
        images, depths = frames.float().to(device), depth.float().to(device)
        return torch.cat([self._add_frame(images[j : j + 1], depths[j : j + 1], init[j - 1 : j], K) for j in range(1, len(frames))])

    def map_ordered(self, fn, items):
        return map(fn, items)  # in order, one at a time (see __init__)

    def _add_frame(self, image, depth, pose_from_last, K) -> torch.Tensor | None:
        """Track one frame ``(1, 3, H, W)`` with depth ``(1, 1, H, W)`` started at the network's
        ``T_(j-1)_j`` ``(1, 6)`` (None: the window's first frame); return the emitted pose
        vector ``(1, 6)`` float32 of ``T_(j-1)_j``."""
        s = self.settings
        size = tuple(image.shape[-2:])
        depth_levels = max(s.levels + s.window_levels) + 1
        level_K = [level_intrinsics(K, size, level).float() for level in range(depth_levels)]
        stacks = frame_stacks(image, depth, depth_levels)
        index, self._frames_seen = self._frames_seen, self._frames_seen + 1
        if pose_from_last is None:
            self._insert_keyframe(index, stacks, level_K, torch.eye(4, dtype=torch.float64, device=self.device)[None])
            self._T_w_last = torch.eye(4, dtype=torch.float64, device=self.device)
            return None
        T_w_init = self._T_w_last @ pose_vec_to_matrix(pose_from_last.double())[0]
        n = len(self._keyframes)
        poses = torch.cat([self._T_c_w, invert_se3(T_w_init)[None]])
        free = torch.arange(n + 1, device=self.device) == n
        pairs = torch.stack([torch.full((n,), n, device=self.device), torch.arange(n, device=self.device)], 1)
        # Coarse to fine against the newest keyframe (the least change of view: the widest basin),
        # then against all of the window's keyframes.
        poses, _ = align_poses(poses, free, pairs[-1:], self._level_points, stacks, level_K, s.levels, s.track_iterations, s)
        poses, valid = align_poses(poses, free, pairs, self._level_points, stacks, level_K, s.window_levels, s.track_iterations, s)
        T_c_w = poses[n]
        usable = self._level_points[s.window_levels[-1]][2][-1]  # the newest keyframe's, at valid's level
        visible_share = float(valid[-1].sum() / usable.sum().clamp(min=1))
        if is_keyframe(self._T_c_w[-1] @ invert_se3(T_c_w), visible_share, s):
            T_c_w = self._insert_keyframe(index, stacks, level_K, T_c_w[None])
        T_w = invert_se3(T_c_w)
        emitted = invert_se3(self._T_w_last) @ T_w
        self._T_w_last = T_w
        return matrix_to_pose_vec(emitted[None]).float()

    def _insert_keyframe(self, index, stacks, level_K, T_c_w) -> torch.Tensor:
        """Add a keyframe at ``T_c_w`` ``(1, 4, 4)``, optimise the window (oldest fixed), drop the
        oldest beyond the window size first; return the new keyframe's optimised ``T_c_w`` ``(4, 4)``."""
        s = self.settings
        points = [select_points(stack, K_s, max(1, s.points >> level), s.min_gradient, s.max_depth)
                  for level, (stack, K_s) in enumerate(zip(stacks, level_K))]
        keep = s.window - 1
        self._keyframes = self._keyframes[-keep:] + [_Keyframe(index, stacks, points)]
        self._T_c_w = torch.cat([self._T_c_w[-keep:], T_c_w])
        # The window's points and stacks per level, stacked once per keyframe for every frame tracked.
        self._level_points = [tuple(torch.cat([kf.points[lv][i] for kf in self._keyframes]) for i in range(3))
                              for lv in range(len(stacks))]
        n = len(self._keyframes)
        if n >= 2:
            level_stacks = [torch.cat([kf.stacks[lv] for kf in self._keyframes]) for lv in range(len(stacks))]
            ids = torch.arange(n, device=self.device)
            pairs = torch.stack(torch.meshgrid(ids, ids, indexing="ij"), -1).view(-1, 2)
            pairs = pairs[pairs[:, 0] != pairs[:, 1]]  # every ordered pair, grouped by target
            self._T_c_w, _ = align_poses(self._T_c_w, ids > 0, pairs, self._level_points, level_stacks, level_K,
                                         s.window_levels, s.window_iterations, s)
        return self._T_c_w[-1]
