"""Geometry in kornia's style: known values, round trips, float64 gradcheck, kornia as an oracle."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from undeepvo.geometry import (
    Camera,
    backproject,
    depth_to_disparity,
    euler_to_matrix,
    invert_se3,
    matrix_to_euler,
    matrix_to_pose_vec,
    pose_vec_to_matrix,
    project,
    sample_image,
    scale_intrinsics,
    transform_points,
    warp_stereo,
    warp_with_pose,
)


def K_batch(B=1, fx=100.0, fy=90.0, cx=31.5, cy=15.5, dtype=torch.float32):
    K = torch.tensor([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]], dtype=dtype)
    return K.expand(B, 3, 3).clone()


def test_camera_resize_known_values():
    cam = Camera(fx=718.856, fy=718.856, cx=607.1928, cy=185.2157, width=1241, height=376)
    net = cam.resized(416, 128)
    sx, sy = 416 / 1241, 128 / 376
    assert net.fx == pytest.approx(718.856 * sx)
    assert net.cx == pytest.approx((607.1928 + 0.5) * sx - 0.5)
    assert net.cy == pytest.approx((185.2157 + 0.5) * sy - 0.5)
    # Scaling by 1/2 twice equals scaling once by 1/4 (pyramid consistency).
    a = Camera(100, 100, 63.5, 31.5, 128, 64).scaled(0.5).scaled(0.5)
    b = Camera(100, 100, 63.5, 31.5, 128, 64).scaled(0.25)
    assert (a.fx, a.cx, a.cy, a.width, a.height) == pytest.approx((b.fx, b.cx, b.cy, b.width, b.height))
    # The tensor version agrees with the value object.
    Ks = scale_intrinsics(torch.as_tensor(cam.K)[None], sx, sy)[0].numpy()
    np.testing.assert_allclose(Ks, net.K, rtol=1e-12)


def test_camera_rejects_bad_values():
    with pytest.raises(ValueError, match="focal"):
        Camera(0, 1, 0, 0, 10, 10)


def test_project_unproject_round_trip():
    torch.manual_seed(0)
    B, H, W = 2, 8, 12
    depth = torch.rand(B, 1, H, W) * 20 + 1
    K = K_batch(B)
    pix, in_front = project(backproject(depth, K), K)
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij")
    assert in_front.all()
    torch.testing.assert_close(pix[:, 0], u.expand(B, H, W), atol=1e-4, rtol=0)
    torch.testing.assert_close(pix[:, 1], v.expand(B, H, W), atol=1e-4, rtol=0)


def test_backproject_known_value():
    depth = torch.full((1, 1, 1, 1), 10.0)
    K = torch.tensor([[[100.0, 0, -2.0], [0, 50.0, 1.0], [0, 0, 1]]])
    # pixel (0, 0) with cx = -2, cy = 1 -> x = (0 + 2) / 100 * 10, y = (0 - 1) / 50 * 10
    p = backproject(depth, K)[0, :, 0, 0]
    torch.testing.assert_close(p, torch.tensor([0.2, -0.2, 10.0]))


def test_euler_matches_kornia_and_round_trips():
    kornia = pytest.importorskip("kornia")
    torch.manual_seed(0)
    angles = (torch.rand(16, 3, dtype=torch.float64) - 0.5) * 2.0
    R = euler_to_matrix(angles)
    # Oracle: compose single-axis rotations from kornia's axis-angle map.
    def axis(i, a):
        v = torch.zeros(a.shape[0], 3, dtype=a.dtype)
        v[:, i] = a
        return kornia.geometry.conversions.axis_angle_to_rotation_matrix(v)

    expected = axis(2, angles[:, 2]) @ axis(1, angles[:, 1]) @ axis(0, angles[:, 0])
    torch.testing.assert_close(R, expected, atol=1e-12, rtol=0)
    torch.testing.assert_close(matrix_to_euler(R), angles, atol=1e-10, rtol=0)
    eye = torch.eye(3, dtype=torch.float64).expand(16, 3, 3)
    torch.testing.assert_close(R @ R.transpose(1, 2), eye, atol=1e-12, rtol=0)


def test_yaw_sign_convention():
    # A positive ry turns the camera's z axis towards +x (a right turn for x right, y down, z forward).
    R = euler_to_matrix(torch.tensor([[0.0, math.pi / 2, 0.0]]))[0]
    torch.testing.assert_close(R @ torch.tensor([0.0, 0, 1]), torch.tensor([1.0, 0, 0]), atol=1e-6, rtol=0)


def test_se3_inverse_and_pose_vec_round_trip():
    torch.manual_seed(1)
    vec = torch.cat([torch.randn(5, 3), (torch.rand(5, 3) - 0.5)], 1).double()
    T = pose_vec_to_matrix(vec)
    eye = torch.eye(4, dtype=torch.float64).expand(5, 4, 4)
    torch.testing.assert_close(T @ invert_se3(T), eye, atol=1e-12, rtol=0)
    torch.testing.assert_close(invert_se3(T), torch.linalg.inv(T), atol=1e-12, rtol=0)
    torch.testing.assert_close(matrix_to_pose_vec(T), vec, atol=1e-10, rtol=0)


def test_transform_points_identity_and_translation():
    pts = torch.randn(1, 3, 2, 3)
    T = torch.eye(4)[None].clone()
    torch.testing.assert_close(transform_points(T, pts), pts)
    T[0, :3, 3] = torch.tensor([1.0, -2.0, 3.0])
    torch.testing.assert_close(transform_points(T, pts) - pts, torch.tensor([1.0, -2.0, 3.0]).view(1, 3, 1, 1).expand_as(pts))


def test_transform_points_rotates_with_r_not_its_transpose():
    """Known values of a 90 deg turn about +y: a transposed rotation or a flipped sign fails here."""
    pts = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 2.0, 5.0]]).T.reshape(1, 3, 1, 3)
    T = pose_vec_to_matrix(torch.tensor([[0.5, 0.0, 1.0, 0.0, math.pi / 2, 0.0]]))  # R = Ry(90 deg), t = (0.5, 0, 1)
    moved = transform_points(T, pts).reshape(3, 3).T
    # Ry(90) maps x -> -z and z -> +x; then + t.
    expected = torch.tensor([[0.5, 0.0, 0.0], [1.5, 0.0, 1.0], [5.5, 2.0, 1.0]])
    torch.testing.assert_close(moved, expected, atol=1e-6, rtol=0)


def test_transform_points_round_trip_and_batch_of_rotations():
    torch.manual_seed(3)
    vec = torch.cat([torch.randn(4, 3), 0.6 * (torch.rand(4, 3) - 0.5)], 1).double()
    T = pose_vec_to_matrix(vec)
    pts = torch.randn(4, 3, 5, 7, dtype=torch.float64)
    back = transform_points(invert_se3(T), transform_points(T, pts))
    torch.testing.assert_close(back, pts, atol=1e-12, rtol=0)
    # Each batch element with its own T, as R p + t per pixel.
    expected = torch.einsum("bij,bjhw->bihw", T[:, :3, :3], pts) + T[:, :3, 3, None, None]
    torch.testing.assert_close(transform_points(T, pts), expected, atol=1e-12, rtol=0)


def test_sample_image_integer_positions_are_exact():
    image = torch.arange(12.0).view(1, 1, 3, 4)
    pix = torch.stack(torch.meshgrid(torch.arange(4.0), torch.arange(3.0), indexing="xy"), 0)[None]
    sampled, inside = sample_image(image, pix)
    torch.testing.assert_close(sampled, image)
    assert inside.all()
    out, inside = sample_image(image, pix + 10)
    assert not inside.any() and (out == 0).all()


def test_sample_image_counts_only_positions_with_all_four_taps_inside():
    """The outer half pixel is outside: zero padding darkens a sample there by up to half."""
    image = torch.ones(1, 1, 3, 4)
    pix = torch.tensor([[-0.3, 0.0, 3.0, 3.2, 1.5, 1.5], [1.0, 1.0, 1.0, 1.0, -0.2, 2.0]]).view(1, 2, 1, 6)
    sampled, inside = sample_image(image, pix)
    assert inside.view(-1).tolist() == [False, True, True, False, False, True]
    torch.testing.assert_close(sampled.view(-1)[[1, 2, 5]], torch.ones(3))
    assert float(sampled.view(-1)[0]) == pytest.approx(0.7)  # the darkened sample no loss may use


def test_stereo_warp_of_constant_disparity_is_a_shift():
    torch.manual_seed(0)
    right = torch.rand(1, 3, 6, 20)
    disp = torch.full((1, 1, 6, 20), 3.0)
    left_from_right, valid = warp_stereo(right, disp, target_is_left=True)
    # left(u) = right(u - 3)
    torch.testing.assert_close(left_from_right[..., 3:], right[..., :-3])
    assert not valid[..., :2].any() and valid[..., 3:].all()


def test_pose_warp_equals_stereo_warp_for_pure_baseline():
    # The right camera sits at +b along x: T_right_left = translation (-b, 0, 0).
    torch.manual_seed(0)
    B, H, W, b = 1, 10, 24, 0.5
    right = torch.rand(B, 3, H, W)
    depth = torch.rand(B, 1, H, W) * 5 + 5
    K = K_batch(B, fx=40.0, fy=40.0, cx=11.5, cy=4.5)
    T = torch.eye(4)[None].clone()
    T[0, 0, 3] = -b
    via_pose, valid_pose = warp_with_pose(right, depth, T, K)
    disp = depth_to_disparity(depth, K[:, 0, 0], torch.tensor([b]))
    via_disp, valid_disp = warp_stereo(right, disp, target_is_left=True)
    both = valid_pose & valid_disp
    torch.testing.assert_close(via_pose * both, via_disp * both, atol=1e-5, rtol=0)


def test_warps_in_autocast_stay_fp32():
    depth = torch.rand(1, 1, 4, 6) + 1
    K = K_batch(1)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        p = backproject(depth.bfloat16(), K)
        pix, _ = project(p, K)
    assert p.dtype == torch.float32 and pix.dtype == torch.float32


def test_gradcheck_pose_warp_float64():
    torch.manual_seed(0)
    B, H, W = 1, 4, 5
    source = torch.rand(B, 2, H, W, dtype=torch.float64, requires_grad=True)
    depth = (torch.rand(B, 1, H, W, dtype=torch.float64) * 2 + 4).requires_grad_()
    vec = torch.tensor([[0.05, -0.02, 0.1, 0.01, -0.02, 0.015]], dtype=torch.float64, requires_grad=True)
    K = K_batch(B, fx=4.0, fy=4.0, cx=2.0, cy=1.5, dtype=torch.float64)

    def fn(src, d, v):
        return warp_with_pose(src, d, pose_vec_to_matrix(v), K)[0]

    assert torch.autograd.gradcheck(fn, (source, depth, vec), eps=1e-6, atol=1e-5)


def test_gradcheck_stereo_warp_float64():
    torch.manual_seed(0)
    source = torch.rand(1, 2, 3, 6, dtype=torch.float64, requires_grad=True)
    disp = (torch.rand(1, 1, 3, 6, dtype=torch.float64) + 0.3).requires_grad_()
    assert torch.autograd.gradcheck(lambda s, d: warp_stereo(s, d, True)[0], (source, disp), eps=1e-6, atol=1e-5)


def test_opaque_grid_sample_of_the_compiled_warps_equals_grid_sample():
    """Under torch.compile, sample_image calls grid_sample as one opaque op (geometry/warp.py) with
    ATen's backward: same values and gradients as F.grid_sample, with and without a gradient for
    the image (the stereo warps of disparity need one), and float64 gradcheck."""
    import torch.nn.functional as F

    from undeepvo.geometry.warp import _grid_sample_opaque

    torch.manual_seed(0)
    image = torch.rand(2, 3, 5, 7, dtype=torch.float64)
    grid = (torch.rand(2, 4, 6, 2, dtype=torch.float64) * 2.4 - 1.2)  # some positions outside
    for image_grad in (False, True):
        a_img, b_img = image.clone().requires_grad_(image_grad), image.clone().requires_grad_(image_grad)
        a_grid, b_grid = grid.clone().requires_grad_(), grid.clone().requires_grad_()
        ref = F.grid_sample(a_img, a_grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        got = _grid_sample_opaque(b_img, b_grid)
        assert torch.equal(ref, got)
        weights = torch.rand_like(ref)
        (ref * weights).sum().backward()
        (got * weights).sum().backward()
        assert torch.allclose(a_grid.grad, b_grid.grad, rtol=0, atol=1e-12)
        if image_grad:
            assert torch.allclose(a_img.grad, b_img.grad, rtol=0, atol=1e-12)
        else:
            assert b_img.grad is None
    assert torch.autograd.gradcheck(_grid_sample_opaque, (image.clone().requires_grad_(), grid.clone().requires_grad_()),
                                    eps=1e-6, atol=1e-6)
    # Compiled, through sample_image (which calls the op only when compiling): it agrees with eager.
    pix = torch.rand(2, 2, 6, 7) * torch.tensor([8.0, 6.0]).view(1, 2, 1, 1) - 1.0
    image32 = image.float().requires_grad_()
    pix_e, pix_c = pix.clone().requires_grad_(), pix.clone().requires_grad_()
    eager = sample_image(image32, pix_e)[0]
    compiled = torch.compile(lambda im, p: sample_image(im, p)[0], backend="aot_eager", fullgraph=True)(image32, pix_c)
    assert torch.allclose(eager, compiled, atol=1e-6)
    eager.sum().backward()
    compiled.sum().backward()
    assert torch.allclose(pix_e.grad, pix_c.grad, atol=1e-5)
