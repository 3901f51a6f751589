"""Why does the pose network call every turn the same way?  A controlled experiment.

The pose network alone is trained with the temporal photometric loss on *exact* depth (the
synthetic world's ``depth_2``), so nothing but the pose is learned, and the question is only
whether the gradient of the photometric loss teaches it the direction of a turn. Each variant
trains from the same seed on the same samples, mirrored with probability 0.5 (flip both images
and the depth, ``cx -> W - 1 - cx``, the pose conjugated by ``diag(-1, 1, 1)``), and is scored on
the turning pairs of held-out sequences: the share of left and of right turns whose predicted
yaw has the right sign, and the yaw error.

    python benchmarks/turn_sign_experiment.py --data DATA --train 00 01 02 03 --test 09 \\
        --variants plain equivariant --steps 600

Variants (combine with ``+``): ``plain`` (the paper's network), ``equivariant``
(``model.pose_mirror_equivariant``), ``scale0`` (only the finest loss scale), ``noflip``
(no mirroring), ``bf16`` (autocast).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np
import torch
import torch.nn.functional as F

from undeepvo.config import resolve_config
from undeepvo.data.dataset import resize_depth, resize_image
from undeepvo.data.kitti import KittiSequence
from undeepvo.geometry.camera import scale_intrinsics
from undeepvo.geometry.pose import invert_se3, matrix_to_euler, pose_vec_to_matrix
from undeepvo.geometry.warp import warp_with_pose
from undeepvo.losses.photometric import masked_photometric_loss
from undeepvo.models.factory import build_models

TURN_DEG = 1.0  # pairs turning at least this much are scored for their sign


def load_pairs(root, names, size):
    """Images ``(N, 2, 3, H, W)`` uint8, depth of the first frame ``(N, 1, H, W)``, GT ``T_k_k1``
    ``(N, 4, 4)`` and ``K`` ``(N, 3, 3)`` at ``size`` for every consecutive pair."""
    W, H = size
    images, depths, poses, Ks = [], [], [], []
    for name in names:
        seq = KittiSequence(root, name, require_right=False)
        frames = [resize_image(seq.read_left(i), W, H) for i in range(len(seq))]
        frames = torch.from_numpy(np.stack(frames)).permute(0, 3, 1, 2)
        depth = torch.from_numpy(np.stack([resize_depth(seq.read_depth(i), W, H) for i in range(len(seq) - 1)]))[:, None]
        T = seq.poses_left()
        rel = np.linalg.inv(T[:-1]) @ T[1:]
        images.append(torch.stack([frames[:-1], frames[1:]], 1))
        depths.append(depth)
        poses.append(torch.from_numpy(rel).float())
        Ks.append(torch.from_numpy(seq.camera.resized(W, H).K).float().expand(len(rel), 3, 3))
    return torch.cat(images), torch.cat(depths), torch.cat(poses), torch.cat(Ks)


MIRROR = torch.diag(torch.tensor([-1.0, 1.0, 1.0, 1.0]))


def mirror(images, depth, T, K):
    """The mirrored samples (see the module docstring)."""
    K = K.clone()
    K[:, 0, 2] = images.shape[-1] - 1 - K[:, 0, 2]
    return images.flip(-1), depth.flip(-1), MIRROR @ T @ MIRROR, K


def photometric(pose_vec, images, depth, K, scales):
    """Temporal photometric loss of ``I_k`` synthesised from ``I_k1`` with exact ``D_k``."""
    T_k1_k = invert_se3(pose_vec_to_matrix(pose_vec.float()))
    image_k, image_k1 = images[:, 0].float() / 255, images[:, 1].float() / 255
    H, W = image_k.shape[-2:]
    total = 0.0
    for s in scales:
        h, w = (H + 2**s - 1) // 2**s, (W + 2**s - 1) // 2**s
        ik = F.interpolate(image_k, size=(h, w), mode="area") if s else image_k
        ik1 = F.interpolate(image_k1, size=(h, w), mode="area") if s else image_k1
        d = F.interpolate(depth, size=(h, w), mode="nearest-exact") if s else depth
        warped, valid = warp_with_pose(ik1, d.clamp(min=0.1), T_k1_k, scale_intrinsics(K, w / W, h / H))
        total = total + masked_photometric_loss(warped, ik, valid & (d > 0))
    return total / len(scales)


def evaluate(pose_net, images, T_gt, batch=32):
    pose_net.eval()
    with torch.no_grad():
        yaw = torch.cat([pose_net(images[i:i + batch, 0].float() / 255, images[i:i + batch, 1].float() / 255)[:, 4]
                         for i in range(0, len(images), batch)])
    pose_net.train()
    gt = matrix_to_euler(T_gt[:, :3, :3])[:, 1]
    yaw, gt = np.degrees(yaw.numpy()), np.degrees(gt.numpy())
    left, right = gt <= -TURN_DEG, gt >= TURN_DEG
    return {
        "left_sign_ok": float(np.mean(yaw[left] < 0)) if left.any() else float("nan"),
        "right_sign_ok": float(np.mean(yaw[right] > 0)) if right.any() else float("nan"),
        "turn_yaw_err_deg": float(np.mean(np.abs(yaw - gt)[left | right])),
        "all_yaw_err_deg": float(np.mean(np.abs(yaw - gt))),
        "left_pairs": int(left.sum()), "right_pairs": int(right.sum()),
    }


def run_variant(variant, train, test, steps, batch, seed, log_every):
    flags = set(variant.split("+"))
    config = resolve_config("cpu", overrides=[f"model.pose_mirror_equivariant={'true' if 'equivariant' in flags else 'false'}"])
    torch.manual_seed(seed)
    _, pose_net = build_models(config)
    pose_net.train()
    optimizer = torch.optim.Adam(pose_net.parameters(), lr=config["train"]["lr"], betas=tuple(config["train"]["betas"]))
    scales = (0,) if "scale0" in flags else tuple(range(config["loss"]["num_scales"]))
    images, depth, T, K = train
    rng = np.random.default_rng(seed)
    history = []
    start = time.perf_counter()
    for step in range(1, steps + 1):
        idx = torch.from_numpy(rng.integers(0, len(images), batch))
        im, d, t, k = images[idx], depth[idx], T[idx], K[idx]
        if "noflip" not in flags:
            flip = torch.from_numpy(rng.random(batch) < 0.5)
            fi, fd, ft, fk = mirror(im, d, t, k)
            sel = flip.view(-1, 1, 1, 1, 1)
            im, d = torch.where(sel, fi, im), torch.where(sel[:, 0], fd, d)
            t, k = torch.where(flip.view(-1, 1, 1), ft, t), torch.where(flip.view(-1, 1, 1), fk, k)
        optimizer.zero_grad(set_to_none=True)
        autocast = torch.autocast("cpu", dtype=torch.bfloat16, enabled="bf16" in flags)
        with autocast:
            pose = pose_net(im[:, 0].float() / 255, im[:, 1].float() / 255)
        loss = photometric(pose, im, d, k, scales)
        loss.backward()
        optimizer.step()
        if step % log_every == 0 or step == steps:
            row = {"variant": variant, "step": step, "loss": float(loss), "seconds": time.perf_counter() - start}
            row.update(evaluate(pose_net, test[0], test[2]))
            history.append(row)
            print(json.dumps(row), flush=True)
    return history


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", required=True)
    parser.add_argument("--train", nargs="+", required=True)
    parser.add_argument("--test", nargs="+", required=True)
    parser.add_argument("--variants", nargs="+", default=["plain", "equivariant"])
    parser.add_argument("--steps", type=int, default=600)
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--log-every", type=int, default=100)
    parser.add_argument("--size", default="256x80")
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)
    size = tuple(int(v) for v in args.size.lower().split("x"))
    train, test = load_pairs(args.data, args.train, size), load_pairs(args.data, args.test, size)
    turning = (np.degrees(np.abs(matrix_to_euler(train[2][:, :3, :3])[:, 1].numpy())) >= TURN_DEG).mean()
    print(f"{len(train[0])} training pairs ({100 * turning:.1f} % turning >= {TURN_DEG} deg), {len(test[0])} test pairs", file=sys.stderr)
    results = []
    for seed in args.seeds:
        for variant in args.variants:
            results += [dict(r, seed=seed) for r in run_variant(variant, train, test, args.steps, args.batch, seed, args.log_every)]
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1)
    print(f"{'variant':<24}{'seed':>5}{'step':>6}{'left ok':>9}{'right ok':>9}{'turn yaw err':>14}{'yaw err':>9}")
    for r in results:
        if r["step"] == args.steps:
            print(f"{r['variant']:<24}{r['seed']:>5}{r['step']:>6}{r['left_sign_ok']:>9.2f}{r['right_sign_ok']:>9.2f}"
                  f"{r['turn_yaw_err_deg']:>14.2f}{r['all_yaw_err_deg']:>9.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
