"""Test-time pose refinement: direct photometric alignment of each frame pair on the predicted depth.

The pose network regresses ``T_k_k1`` in one pass; like any regressor trained briefly, its outputs
shrink towards the mean motion (small turns and fast steps come out too small). The depth network,
trained on stereo, is metric. Refinement keeps the network's pose as the starting point and
minimises the photometric error of frame ``k`` synthesised from frame ``k+1`` with the predicted
depth of frame ``k`` (and, symmetrically, of ``k+1`` from ``k`` with the depth of ``k+1``) -- the
warp of the training loss -- over the six pose parameters, by Gauss-Newton with
Levenberg-Marquardt damping and Huber weights, coarse to fine. This is what
direct VO front ends (DSO, D3VO) do with a depth prior; scale stays metric because depth is.

Convention: pose vectors are ``(tx, ty, tz, rx, ry, rz)`` of ``T_k_k1`` (metres, radians; see
:mod:`undeepvo.geometry.pose`); images ``(B, 3, H, W)`` in [0, 1]; depth ``(B, 1, H, W)`` metres;
``K`` ``(B, 3, 3)`` at the images' size.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from undeepvo.geometry.camera import Camera, scale_intrinsics
from undeepvo.geometry.pose import invert_se3, matrix_to_pose_vec, pose_vec_to_matrix
from undeepvo.geometry.warp import backproject, project, sample_image, transform_points
from undeepvo.inference.engine import BackendEngine, Engine


@dataclass(frozen=True)
class RefineSettings:
    """How hard to refine.

    Args:
        levels: pyramid levels, coarsest first; level ``s`` works at ``1 / 2**s`` of the network size.
            The coarse levels widen the basin (a 3 deg turn is ~8 px at 256x80, 1 px at level 3).
        iterations: most Gauss-Newton iterations per level.
        huber: Huber threshold on the intensity residual (images in [0, 1]).
        max_depth: pixels predicted farther than this (metres, e.g. sky) are left out: their
            depth carries no translation and is the least reliable.
        occlusion: with the depth of both frames, a point that lands more than this fraction
            behind the surface the other frame sees there is hidden in it and left out. Without
            the test, the background next to a near object (a parked car) is compared with the
            object that covers it in the other frame, and pulls the pose sideways. None: no test.
        outlier_sigmas: residuals larger than this many robust standard deviations
            (``1.4826 * median |r|`` of the pair at the level's start, at least ``huber``) are
            left out: a moving car breaks the static-scene model, and Huber alone only halves
            its pull. None: Huber weights only.
        tolerance: a level ends early once every pair's last update moved it by less than this
            (translation in metres plus rotation in radians).
        max_points: per frame and level, about this many pixels take part: the image is cut into
            square blocks and the strongest gradient of each is kept (DSO's sparse points: the flat
            ones add little but cost as much). None: every usable pixel.
    """

    levels: tuple[int, ...] = (3, 2, 1, 0)
    iterations: int = 6
    huber: float = 0.04
    max_depth: float = 60.0
    occlusion: float | None = 0.1
    outlier_sigmas: float | None = 5.0
    tolerance: float = 1e-5
    max_points: int | None = 1024

    def __post_init__(self):
        if not self.levels or any(int(s) < 0 for s in self.levels):
            raise ValueError(f"levels must be non-negative pyramid levels, got {self.levels}")
        if self.iterations < 1:
            raise ValueError(f"iterations must be >= 1, got {self.iterations}")
        for name in ("occlusion", "outlier_sigmas"):
            value = getattr(self, name)
            if value is not None and not value > 0:
                raise ValueError(f"{name} must be > 0 or None, got {value}")
        if self.max_points is not None and self.max_points < 6:
            raise ValueError(f"max_points must be >= 6 (six pose parameters) or None, got {self.max_points}")
        if not self.tolerance >= 0:
            raise ValueError(f"tolerance must be >= 0, got {self.tolerance}")


def _gray(image: torch.Tensor) -> torch.Tensor:
    return image.mean(1, keepdim=True)


def _image_gradients(image: torch.Tensor) -> torch.Tensor:
    """Central differences ``(B, 2, H, W)`` as ``(d/du, d/dv)`` (replicated at the border)."""
    padded = F.pad(image, (1, 1, 1, 1), mode="replicate")
    du = 0.5 * (padded[..., 1:-1, 2:] - padded[..., 1:-1, :-2])
    dv = 0.5 * (padded[..., 2:, 1:-1] - padded[..., :-2, 1:-1])
    return torch.cat([du, dv], 1)


def _increment(xi: torch.Tensor) -> torch.Tensor:
    """``(B, 4, 4)`` transform ``[R(w), v]`` of an update ``xi = (v, w)`` ``(B, 6)``, ``w`` an axis-angle.

    Rodrigues' formula written out (kornia's general conversion costs several times more, and
    this runs at every Gauss-Newton step): ``R = I + sin(a) [k]x + (1 - cos(a)) [k]x^2``.
    """
    w = xi[:, 3:]
    angle = w.norm(dim=1, keepdim=True)  # (B, 1)
    k = w / angle.clamp(min=1e-12)
    zero = torch.zeros_like(k[:, 0])
    skew = torch.stack([zero, -k[:, 2], k[:, 1], k[:, 2], zero, -k[:, 0], -k[:, 1], k[:, 0], zero], 1).view(-1, 3, 3)
    sin, one_minus_cos = torch.sin(angle).view(-1, 1, 1), (1 - torch.cos(angle)).view(-1, 1, 1)
    T = torch.eye(4, dtype=xi.dtype, device=xi.device).repeat(len(xi), 1, 1)
    T[:, :3, :3] += sin * skew + one_minus_cos * (skew @ skew)
    T[:, :3, 3] = xi[:, :3]
    return T


def block_maxima(score: torch.Tensor, block: int, partial: bool = True) -> torch.Tensor:
    """DSO's sparse points: the flat pixel index ``(B, M)`` (into ``h * w``, in image order) of the
    largest ``score`` ``(B, 1, h, w)`` in each ``block x block`` square, so that the points spread
    over the image (the largest of the whole image would crowd on a few strong edges and bias the
    pose). ``partial``: also the squares cut by the right and bottom borders."""
    if score.ndim != 4 or score.shape[1] != 1 or block < 1:
        raise ValueError(f"score must be (B, 1, h, w) and block >= 1, got {tuple(score.shape)}, {block}")
    _, index = F.max_pool2d(score, block, block, ceil_mode=partial, return_indices=True)
    return index.flatten(1)


def _level_inputs(image_k, image_k1, depth_k, K, level: int, max_depth: float, depth_k1=None, max_points=None):
    """Points of frame k ``(B, 3, N)``, its grey values ``(B, 1, N)``, the source stack (grey, its
    gradients and, given ``depth_k1`` ``(B, 1, H, W)``, its inverse depth for the occlusion test)
    ``(B, 3 or 4, h, w)``, the usable-pixel mask ``(B, 1, N)`` and ``K`` at the level.
    ``max_points``: keep about that many pixels, the strongest gradient of each of as many blocks."""
    H, W = image_k.shape[-2:]
    inverse_k1 = None if depth_k1 is None else 1.0 / depth_k1.clamp(min=1e-3)
    if level:
        h, w = max(1, H // 2**level), max(1, W // 2**level)
        image_k = F.interpolate(image_k, size=(h, w), mode="area")
        image_k1 = F.interpolate(image_k1, size=(h, w), mode="area")
        # Inverse depth is what averages well across an edge; area-average it, then invert.
        depth_k = 1.0 / F.interpolate(1.0 / depth_k.clamp(min=1e-3), size=(h, w), mode="area")
        if inverse_k1 is not None:
            inverse_k1 = F.interpolate(inverse_k1, size=(h, w), mode="area")
        K = scale_intrinsics(K, w / W, h / H)
    gray_k, gray_k1 = _gray(image_k), _gray(image_k1)
    points = backproject(depth_k, K)
    B = points.shape[0]
    usable = (depth_k < max_depth).view(B, 1, -1)
    # Pixels with no texture add nothing but noise; keep those with some gradient.
    grad_k = _image_gradients(gray_k).abs().sum(1, keepdim=True).view(B, 1, -1)
    usable = usable & (grad_k > 1e-3)
    source = torch.cat([gray_k1, _image_gradients(gray_k1)] + ([inverse_k1] if inverse_k1 is not None else []), 1)
    points, gray_k = points.view(B, 3, -1), gray_k.view(B, 1, -1)
    block = 0 if max_points is None else round(math.sqrt(usable.shape[-1] / max_points))
    if block >= 2:
        h, w = gray_k1.shape[-2:]
        keep = block_maxima((grad_k * usable).view(B, 1, h, w), block).unsqueeze(1)  # (B, 1, M)
        points = points.gather(2, keep.expand(B, 3, -1))
        gray_k, usable = gray_k.gather(2, keep), usable.gather(2, keep)
    return points, gray_k, source, usable, K


def _residuals(T_source_target, points, target, source, usable, K, occlusion=None, limit=None):
    """Residuals ``(B, 1, N)``, source gradients at the warped positions ``(B, 2, N)``, the
    points in the source frame ``(B, 3, N)`` and the valid mask ``(B, 1, N)``.

    ``occlusion``: the tolerance of the occlusion test, with the source's inverse depth as the
    4th channel of ``source``. ``limit``: ``(B, 1)`` largest residual kept (outliers), or None.
    """
    B, _, N = points.shape
    moved = transform_points(T_source_target, points.view(B, 3, N, 1))  # (B, 3, N, 1): warp.py's image layout
    pix, in_front = project(moved, K)
    sampled, inside = sample_image(source, pix)
    valid = usable & (in_front & inside).view(B, 1, N)
    sampled = sampled.view(B, -1, N)
    moved = moved.view(B, 3, N)
    if occlusion is not None and sampled.shape[1] == 4:
        # z / z_seen > 1 + tolerance: behind what the source camera sees there.
        valid = valid & (moved[:, 2:3] * sampled[:, 3:4] < 1.0 + occlusion)
    residual = sampled[:, :1] - target
    if limit is not None:
        valid = valid & (residual.abs()[:, 0] < limit).unsqueeze(1)
    return residual, sampled[:, 1:3], moved, valid


def _point_gradient(grad, moved, K):
    """``d residual / d point`` ``(B, N, 3)``: the source image gradient ``(B, 2, N)`` times the
    derivative of the projection at the points ``moved`` ``(B, 3, N)`` in the source frame."""
    x, y, z = moved[:, 0], moved[:, 1], moved[:, 2].clamp(min=1e-3)
    gu, gv = grad[:, 0] * K[:, 0, 0].view(-1, 1), grad[:, 1] * K[:, 1, 1].view(-1, 1)
    return torch.stack([gu / z, gv / z, -(gu * x + gv * y) / z**2], -1)


def _evaluate(T_k1_k, directions, K, occlusion=None, limits=None):
    """Residuals ``(B, N)``, their Jacobian ``(B, N, 6)`` for the left increment
    ``T_k1_k <- [R(w), v] T_k1_k`` and the valid mask ``(B, N)``, over every direction.
    ``occlusion`` and ``limits`` (one ``(B, 1)`` or None per direction): see :func:`_residuals`.

    Forward (frame k from k+1): a point ``X`` of frame k lands at ``X' = T_k1_k X``, and the
    increment moves it by ``v + w x X'``: ``J = [g, X' x g]`` with ``g = d r / d X'``.
    Backward (frame k+1 from k, only with the depth of k+1): ``X' = T_k_k1 X`` with
    ``T_k_k1 = T_k1_k^-1``, which the increment turns into ``T_k_k1 [R(-w), -v]``:
    ``J = [-q, q x X]`` with ``q = R_k_k1^T g``.
    """
    residuals, jacobians, valids = [], [], []
    limits = limits or [None] * len(directions)
    for backward, ((points, target, source, usable), limit) in enumerate(zip(directions, limits)):
        T = invert_se3(T_k1_k) if backward else T_k1_k
        residual, grad, moved, valid = _residuals(T, points, target, source, usable, K, occlusion, limit)
        g = _point_gradient(grad, moved, K)
        if backward:
            q = g @ T[:, :3, :3]  # rows: (R^T g)^T
            J = torch.cat([-q, torch.cross(q, points.transpose(1, 2), dim=-1)], -1)
        else:
            J = torch.cat([g, torch.cross(moved.transpose(1, 2), g, dim=-1)], -1)
        residuals.append(residual[:, 0])
        jacobians.append(J)
        valids.append(valid[:, 0])
    return torch.cat(residuals, 1), torch.cat(jacobians, 1), torch.cat(valids, 1)


def _outlier_limits(residual, valid, directions: int, settings: "RefineSettings"):
    """Per direction, the largest residual ``(B, 1)`` kept: ``outlier_sigmas`` robust standard
    deviations of the valid residuals ``(B, N)`` (at least ``huber``), or None without a cut."""
    if settings.outlier_sigmas is None:
        return None
    limits = []
    for r, v in zip(residual.chunk(directions, 1), valid.chunk(directions, 1)):
        magnitude = torch.where(v, r.abs(), torch.full_like(r, float("nan")))
        sigma = 1.4826 * torch.nan_to_num(magnitude.nanmedian(1).values, nan=settings.huber)
        limits.append((settings.outlier_sigmas * sigma).clamp(min=settings.huber).unsqueeze(1))
    return limits


def huber_rho(residual: torch.Tensor, huber: float) -> torch.Tensor:
    """Huber cost of each residual, same shape: ``r**2 / 2`` inside ``huber``, ``huber (|r| - huber / 2)`` outside."""
    a = residual.abs()
    return torch.where(a <= huber, 0.5 * a**2, huber * (a - 0.5 * huber))


def huber_weight(residual: torch.Tensor, huber: float) -> torch.Tensor:
    """IRLS weight of the Huber cost, same shape as ``residual``: 1 inside ``huber``, ``huber / |r|`` outside."""
    a = residual.abs()
    return torch.where(a <= huber, torch.ones_like(a), huber / a.clamp(min=1e-12))


def _within_limits(residual, valid, limits):
    """``valid`` ``(B, N)`` without the outliers: the entries of each direction's equal share of
    ``N`` whose ``|residual|`` reaches that direction's limit ``(B, 1)`` (None: no cut)."""
    if limits is None:
        return valid
    limit = torch.cat([l.expand(-1, residual.shape[1] // len(limits)) for l in limits], 1)
    return valid & (residual.abs() < limit)


def _huber_cost(residual, valid, huber, usable=None):
    """Mean Huber cost ``(B,)`` of each pair's residuals ``(B, N)``: over the valid entries, or,
    given the ``usable`` mask ``(B, N)``, over the usable ones with each that is not valid (out of
    view, occluded or an outlier) charged ``huber**2 / 2``. Then no step can lower the cost by
    pushing points out of the comparison."""
    rho = huber_rho(residual, huber)
    if usable is None:
        return (rho * valid).sum(1) / valid.sum(1).clamp(min=1)
    lost = (usable & ~valid).sum(1)
    return ((rho * valid).sum(1) + 0.5 * huber**2 * lost) / usable.sum(1).clamp(min=1)


def refine_pose(image_k: torch.Tensor, image_k1: torch.Tensor, depth_k: torch.Tensor, K: torch.Tensor,
                pose_init: torch.Tensor, settings: RefineSettings = RefineSettings(),
                depth_k1: torch.Tensor | None = None) -> torch.Tensor:
    """Refine ``T_k_k1`` so that ``I_k`` is best synthesised from ``I_k1`` with depth ``D_k``
    (and, given ``depth_k1``, also ``I_k1`` from ``I_k`` with ``D_k1``).

    Args:
        image_k, image_k1: ``(B, 3, H, W)`` in [0, 1] (or ``(B, 1, H, W)`` grey).
        depth_k: ``(B, 1, H, W)`` metres, the depth of frame ``k``.
        K: ``(B, 3, 3)`` intrinsics at ``(H, W)``.
        pose_init: ``(B, 6)`` starting pose vectors of ``T_k_k1`` (the pose network's).
        depth_k1: ``(B, 1, H, W)`` or None: the depth of frame ``k+1``, for the symmetric cost
            (errors of the two depth maps then pull the pose in opposite directions).

    Returns:
        ``(B, 6)`` float32 refined pose vectors. An update is kept only when it lowers the pair's
        cost, so refinement never makes the photometric fit at a level worse.
    """
    if image_k.ndim != 4 or image_k.shape != image_k1.shape:
        raise ValueError(f"image_k and image_k1 must be one (B, C, H, W) shape, got {tuple(image_k.shape)}, {tuple(image_k1.shape)}")
    B, _, H, W = image_k.shape
    for name, d in (("depth_k", depth_k), ("depth_k1", depth_k1)):
        if d is not None and d.shape != (B, 1, H, W):
            raise ValueError(f"{name} must be (B, 1, H, W) = {(B, 1, H, W)}, got {tuple(d.shape)}")
    if K.shape != (B, 3, 3) or pose_init.shape != (B, 6):
        raise ValueError(f"K must be (B, 3, 3) and pose_init (B, 6), got {tuple(K.shape)}, {tuple(pose_init.shape)}")
    T = invert_se3(pose_vec_to_matrix(pose_init.detach().float()))  # T_k1_k, refined in place
    huber = settings.huber
    image_k, image_k1, depth_k, K = image_k.float(), image_k1.float(), depth_k.float(), K.float()
    depth_k1 = depth_k1.float() if depth_k1 is not None else None
    occlusion = settings.occlusion if depth_k1 is not None else None
    with torch.no_grad():
        for level in settings.levels:
            points, target, source, usable, K_s = _level_inputs(
                image_k, image_k1, depth_k, K, level, settings.max_depth, depth_k1 if occlusion else None, settings.max_points)
            directions = [(points, target, source, usable)]
            if depth_k1 is not None:
                *back, _ = _level_inputs(image_k1, image_k, depth_k1, K, level, settings.max_depth, depth_k if occlusion else None,
                                         settings.max_points)
                directions.append(tuple(back))
            damping = torch.full((B,), 1e-3, device=T.device)
            r, J, valid = _evaluate(T, directions, K_s, occlusion)
            # The outlier cut is fixed for the level, so that costs within it compare like with like.
            limits = _outlier_limits(r, valid, len(directions), settings)
            valid = _within_limits(r, valid, limits)
            usable_all = torch.cat([d[3][:, 0] for d in directions], 1)  # (B, N) of every direction
            cost = _huber_cost(r, valid, huber, usable_all)
            for _ in range(settings.iterations):
                weight = huber_weight(r, huber) * valid
                Jw = J * weight.unsqueeze(-1)
                hessian = (Jw.transpose(1, 2) @ J).double()
                gradient = (Jw * r.unsqueeze(-1)).sum(1).double()
                diag = torch.diagonal(hessian, dim1=1, dim2=2).clamp(min=1e-9)
                system = hessian + damping.double().view(B, 1, 1) * torch.diag_embed(diag)
                xi = torch.nan_to_num(-torch.linalg.solve(system, gradient.unsqueeze(-1))[..., 0]).float()
                candidate = _increment(xi) @ T
                new_r, new_J, new_valid = _evaluate(candidate, directions, K_s, occlusion, limits)
                new_cost = _huber_cost(new_r, new_valid, huber, usable_all)
                better = new_cost < cost
                T = torch.where(better.view(B, 1, 1), candidate, T)
                r = torch.where(better.view(B, 1), new_r, r)
                J = torch.where(better.view(B, 1, 1), new_J, J)
                valid = torch.where(better.view(B, 1), new_valid, valid)
                cost = torch.where(better, new_cost, cost)
                damping = torch.where(better, damping * 0.3, damping * 10.0).clamp(1e-6, 1e6)
                # Converged: every pair's proposed step is negligible, accepted or not.
                if bool(torch.all(xi[:, :3].norm(dim=1) + xi[:, 3:].norm(dim=1) < settings.tolerance)):
                    break
    return matrix_to_pose_vec(invert_se3(T)).float()


class RefinedEngine(BackendEngine):
    """An :class:`~undeepvo.inference.engine.Engine` whose poses are the base engine's, refined by
    :func:`refine_pose` with the symmetric cost on the base engine's depth of both frames. Depth
    is the base engine's, unchanged.

    Translation comes out in the real camera's metres: the warp uses the camera's intrinsics at the
    network size and the focal-normalised depth (see :mod:`undeepvo.inference.engine`).
    """

    def __init__(self, base: Engine, settings: RefineSettings = RefineSettings()):
        super().__init__(base)
        self.settings = settings

    def _depth_after_last(self, frames, camera: Camera | None):
        """Depth of ``frames``; the first one's is reused if the last call's frames ended with it."""
        if self._last_depth is not None:
            seen, seen_camera, depth = self._last_depth
            if seen_camera == camera and torch.equal(seen[-1], frames[0]):
                return torch.cat([depth[-1:], self.base.depth(frames[1:], camera)])
        return self.base.depth(frames, camera)

    def pose_vectors(self, frames_k, frames_k1, camera: Camera | None = None):
        device = self.device  # refine where the networks run (CUDA when they do)
        init = self.base.pose_vectors(frames_k, frames_k1, camera).float().to(device)
        n = len(frames_k)
        if n == 1 or torch.equal(frames_k[1:], frames_k1[:-1]):
            # Consecutive pairs of one run of frames (what inference passes): each depth once, and
            # the first frame's from the previous call when it ended there (the streaming API, and
            # the boundary between two batches of a sequence).
            frames = torch.cat([frames_k, frames_k1[-1:]])
            depth = self._depth_after_last(frames, camera)
            self._last_depth = (frames, camera, depth)
            depth_k, depth_k1 = depth[:-1].float().to(device), depth[1:].float().to(device)
        else:
            depth_k = self.base.depth(frames_k, camera).float().to(device)
            depth_k1 = self.base.depth(frames_k1, camera).float().to(device)
        net_camera = (camera if camera is not None else self.train_camera).resized(*self.size)
        K = net_camera.K_tensor(device=device).expand(n, 3, 3)
        return refine_pose(frames_k.float().to(device), frames_k1.float().to(device), depth_k, K, init, self.settings, depth_k1)

