"""Back-projection, projection and differentiable image warping.

All functions are pure and batched. They always compute in float32 (or float64 when given
float64, for gradcheck), also inside an autocast region: sub-pixel coordinates in fp16/bf16 are
too coarse for photometric losses (bf16 has 8 bits of mantissa, i.e. ~1.6 px at u = 400).

Sampling uses ``grid_sample(align_corners=False)`` with the pixel-centre convention of
:mod:`undeepvo.geometry.camera`: pixel ``u`` has normalised coordinate ``(2u + 1) / W - 1``.
"""

from __future__ import annotations

import functools

import torch
import torch.nn.functional as F

from undeepvo.utils.precision import fp32_region


def full_precision(fn):
    """Run ``fn`` with autocast disabled and floating tensor arguments promoted to float32."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        def up(x):
            if isinstance(x, torch.Tensor) and x.is_floating_point() and x.dtype not in (torch.float32, torch.float64):
                return x.float()
            return x

        args = tuple(up(a) for a in args)
        kwargs = {k: up(v) for k, v in kwargs.items()}
        device_type = next((a.device.type for a in args if isinstance(a, torch.Tensor)), "cpu")
        with fp32_region(device_type):
            return fn(*args, **kwargs)

    return wrapper


def _bilinear(image: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
    """The one sampling of the warps: ``grid_sample`` with bilinear taps, zero padding and
    ``align_corners=False``. ``image`` ``(B, C, H_s, W_s)``, ``grid`` ``(B, H, W, 2)`` -> ``(B, C, H, W)``."""
    return F.grid_sample(image, grid, mode="bilinear", padding_mode="zeros", align_corners=False)


@torch.library.custom_op("undeepvo::grid_sample_bilinear", mutates_args=())
def _grid_sample_opaque(image: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
    """:func:`_bilinear` as one opaque op, for ``torch.compile`` only.

    Inductor otherwise inlines the bilinear gathers into every consumer, and SSIM's 3x3 windows
    then re-derive each sample in 9 places (and for each of its statistics); as an opaque op the
    sampled image is computed once, by ATen's kernel. Cpu-preset training step, bf16, 2-core Zen 5,
    interleaved in one process: 204 -> 188 ms (an AVX2 Zen 3 saw no gain in the loss alone). Its
    backward is ATen's own ``grid_sampler_2d_backward``, which the compiled step called already.
    """
    return _bilinear(image, grid)


@_grid_sample_opaque.register_fake
def _(image, grid):
    return image.new_empty(image.shape[0], image.shape[1], grid.shape[1], grid.shape[2])


def _grid_sample_setup(ctx, inputs, output):
    ctx.save_for_backward(*inputs)


def _grid_sample_backward(ctx, grad):
    image, grid = ctx.saved_tensors
    # _bilinear's settings: interpolation 0 = bilinear, padding 0 = zeros, align_corners False;
    # output_mask (image, grid)
    grad_image, grad_grid = torch.ops.aten.grid_sampler_2d_backward(
        grad, image, grid, 0, 0, False, [ctx.needs_input_grad[0], ctx.needs_input_grad[1]]
    )
    return grad_image, grad_grid


_grid_sample_opaque.register_autograd(_grid_sample_backward, setup_context=_grid_sample_setup)


def _check(x: torch.Tensor, name: str, shape: str, ndim: int, dim1: int | None = None) -> None:
    if x.ndim != ndim or (dim1 is not None and x.shape[1] != dim1):
        raise ValueError(f"{name} must be {shape}, got {tuple(x.shape)}")


def pixel_grid(height: int, width: int, dtype=torch.float32, device=None) -> torch.Tensor:
    """Homogeneous pixel coordinates ``(3, H, W)``: rows ``u``, ``v`` and ones.

    Cached per size, dtype and device: the loss asks for the same few grids at every step. The
    returned tensor is shared, so callers must not modify it in place.
    """
    device = torch.device(device) if device is not None else torch.device("cpu")
    if torch.compiler.is_compiling():
        return _make_pixel_grid(int(height), int(width), dtype, device)  # a constant of the compiled graph
    return _pixel_grid(int(height), int(width), dtype, device)


@functools.lru_cache(maxsize=32)
def _pixel_grid(height: int, width: int, dtype, device) -> torch.Tensor:
    return _make_pixel_grid(height, width, dtype, device)


def _make_pixel_grid(height: int, width: int, dtype, device) -> torch.Tensor:
    v, u = torch.meshgrid(
        torch.arange(height, dtype=dtype, device=device),
        torch.arange(width, dtype=dtype, device=device),
        indexing="ij",
    )
    return torch.stack([u, v, torch.ones_like(u)], 0)


@full_precision
def backproject(depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Lift every pixel to a 3D point in its camera's frame.

    Args:
        depth: ``(B, 1, H, W)`` z-depth in metres.
        K: ``(B, 3, 3)`` intrinsics.

    Returns:
        ``(B, 3, H, W)`` points ``depth * K^-1 [u, v, 1]^T``.
    """
    _check(depth, "depth", "(B, 1, H, W)", 4, 1)
    _check(K, "K", "(B, 3, 3)", 3)
    B, _, H, W = depth.shape
    grid = pixel_grid(H, W, depth.dtype, depth.device).view(1, 3, H * W)
    rays = torch.linalg.inv(K) @ grid  # (B, 3, HW)
    return rays.view(B, 3, H, W) * depth


@full_precision
def transform_points(T: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Apply rigid transforms ``T_a_b`` to points in frame ``b``.

    Args:
        T: ``(B, 4, 4)``.
        points: ``(B, 3, H, W)``.

    Returns:
        ``(B, 3, H, W)`` points in frame ``a``.
    """
    _check(T, "T", "(B, 4, 4)", 3)
    _check(points, "points", "(B, 3, H, W)", 4, 3)
    B, _, H, W = points.shape
    p = points.reshape(B, 3, H * W)
    out = T[:, :3, :3] @ p + T[:, :3, 3:]
    return out.view(B, 3, H, W)


@full_precision
def project(points: torch.Tensor, K: torch.Tensor, eps: float = 1e-3) -> tuple[torch.Tensor, torch.Tensor]:
    """Project 3D points to pixels.

    Args:
        points: ``(B, 3, H, W)`` in the camera frame.
        K: ``(B, 3, 3)``.
        eps: smallest z treated as in front of the camera (metres).

    Returns:
        ``(pix, in_front)``: pixel coordinates ``(B, 2, H, W)`` as ``(u, v)`` and a ``(B, 1, H, W)``
        bool mask of points with ``z > eps``.
    """
    _check(points, "points", "(B, 3, H, W)", 4, 3)
    _check(K, "K", "(B, 3, 3)", 3)
    B, _, H, W = points.shape
    cam = (K @ points.reshape(B, 3, H * W)).view(B, 3, H, W)
    z = cam[:, 2:3]
    in_front = z > eps
    pix = cam[:, :2] / z.clamp(min=eps)
    return pix, in_front


@full_precision
def sample_image(image: torch.Tensor, pix: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Bilinearly sample ``image`` at sub-pixel positions.

    Args:
        image: ``(B, C, H_s, W_s)`` source image.
        pix: ``(B, 2, H, W)`` positions ``(u, v)`` in source pixels.

    Returns:
        ``(sampled, inside)``: ``(B, C, H, W)`` values (zeros outside) and a ``(B, 1, H, W)`` bool
        mask of positions whose four bilinear taps all lie in the source image
        (``0 <= u <= W_s - 1``, ``0 <= v <= H_s - 1``). Positions in the outer half pixel are
        outside: there the zero padding darkens the sample, and a loss would pull them inwards.
    """
    _check(image, "image", "(B, C, H, W)", 4)
    _check(pix, "pix", "(B, 2, H, W)", 4, 2)
    Hs, Ws = image.shape[-2:]
    gx = (2.0 * pix[:, 0] + 1.0) / Ws - 1.0
    gy = (2.0 * pix[:, 1] + 1.0) / Hs - 1.0
    grid = torch.stack([gx, gy], -1)
    sampled = _grid_sample_opaque(image, grid) if torch.compiler.is_compiling() else _bilinear(image, grid)
    u, v = pix[:, 0], pix[:, 1]
    inside = (u >= 0) & (u <= Ws - 1) & (v >= 0) & (v <= Hs - 1)
    return sampled, inside.unsqueeze(1)


def warp_with_pose(
    source: torch.Tensor, depth_target: torch.Tensor, T_source_target: torch.Tensor, K: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Synthesise the target view from the source view (inverse warping).

    Each target pixel is lifted with its depth, moved into the source frame and projected there.

    Args:
        source: ``(B, C, H, W)`` source image.
        depth_target: ``(B, 1, H, W)`` depth of the target view.
        T_source_target: ``(B, 4, 4)`` maps target-frame points into the source frame.
        K: ``(B, 3, 3)`` intrinsics shared by both views.

    Returns:
        ``(warped, valid)``: ``(B, C, H, W)`` image and ``(B, 1, H, W)`` bool mask of pixels that land
        inside the source image in front of its camera.
    """
    points_source = transform_points(T_source_target, backproject(depth_target, K))
    pix, in_front = project(points_source, K)
    warped, inside = sample_image(source, pix)
    return warped, inside & in_front


@full_precision
def depth_to_disparity(depth: torch.Tensor, fx: torch.Tensor, baseline: torch.Tensor) -> torch.Tensor:
    """Disparity in pixels, ``D_p = B * f / D``.

    Args:
        depth: ``(B, 1, H, W)`` metres.
        fx: ``(B,)`` focal length in pixels at this image size.
        baseline: ``(B,)`` stereo baseline in metres.

    Returns:
        ``(B, 1, H, W)`` disparity in pixels.
    """
    _check(depth, "depth", "(B, 1, H, W)", 4, 1)
    return (baseline * fx).view(-1, 1, 1, 1) / depth.clamp(min=1e-6)


@full_precision
def warp_stereo(source: torch.Tensor, disparity: torch.Tensor, target_is_left: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """Synthesise one view of a rectified stereo pair from the other by a horizontal shift.

    A point at column ``u`` in the left image appears at ``u - d`` in the right image.

    Args:
        source: ``(B, C, H, W)`` the other view (right image when ``target_is_left``).
        disparity: ``(B, 1, H, W)`` disparity of the *target* view, in pixels.
        target_is_left: whether the target is the left view.

    Returns:
        ``(warped, valid)``: ``(B, C, H, W)`` and a ``(B, 1, H, W)`` bool mask of pixels sampled
        from inside the source image.
    """
    _check(source, "source", "(B, C, H, W)", 4)
    _check(disparity, "disparity", "(B, 1, H, W)", 4, 1)
    B, _, H, W = disparity.shape
    grid = pixel_grid(H, W, disparity.dtype, disparity.device)[:2].unsqueeze(0)
    shift = -disparity if target_is_left else disparity
    pix = torch.cat([grid[:, :1] + shift, grid[:, 1:2].expand(B, 1, H, W)], 1)
    return sample_image(source, pix)
