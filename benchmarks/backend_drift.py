"""Heading drift of each pose back end with exact depth: what the back end itself adds.

A stub engine returns the synthetic world's exact depth and a shrunk, noisy copy of the true
motion as the "network" pose (``--shrink`` x GT plus noise), so the numbers measure the back end
alone, not a trained network. Each sequence is streamed in batches of 8 through ``infer_frames``,
as ``undeepvo infer`` does, at ``--size`` (256x80, the cpu preset's).

    undeepvo synth --out WORLD --sequences 00 01 02 03 --frames 300 --seed 0
    python benchmarks/backend_drift.py WORLD --sequences 00 01 02 03

Prints, per sequence and back end: the yaw bias of ``motion_fit`` (deg per 100 m, + = right),
the yaw and step gains and the end point error in % of the path. Results: docs/backends.md.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from undeepvo.config import parse_size
from undeepvo.data.dataset import resize_depth, resize_image
from undeepvo.data.kitti import KittiSequence
from undeepvo.evaluation.odometry import motion_fit
from undeepvo.geometry.pose import matrix_to_pose_vec
from undeepvo.inference.backends import BACKENDS, with_backend
from undeepvo.inference.engine import Engine, chain_poses
from undeepvo.inference.odometry import infer_frames

SKY_DEPTH_M = 1000.0
NOISE = torch.tensor([0.02, 0.01, 0.05, 0.002, 0.004, 0.002])  # per-pair sigma: metres, radians


class ExactEngine(Engine):
    """Exact depth of a sequence's frames and ``shrink`` x the true pose + noise; finds frames by index."""

    def __init__(self, images, depths, gt_vectors, camera, shrink: float, seed: int = 0):
        self.images, self.depths, self.camera = images, depths, camera
        self.size, self.train_camera, self.device, self.precision = (camera.width, camera.height), camera, torch.device("cpu"), "fp32"
        noise = torch.randn(gt_vectors.shape, generator=torch.Generator().manual_seed(seed)) * NOISE
        self.poses = shrink * gt_vectors + noise

    def _index(self, frames):
        flat = self.images.view(len(self.images), -1)
        return [int(torch.nonzero((flat == f.view(1, -1)).all(1))[0]) for f in frames]

    def depth(self, frames, camera=None):
        return self.depths[self._index(frames)]

    def pose_vectors(self, frames_k, frames_k1, camera=None):
        return self.poses[self._index(frames_k)]


def yaw_deg(R):
    return np.degrees(np.arctan2(R[..., 0, 2], R[..., 2, 2]))


def score_sequence(root, name: str, size, shrink: float, backends) -> dict:
    seq = KittiSequence(root, name)
    w, h = size
    camera = seq.camera.resized(w, h)
    n = len(seq)
    images = torch.stack([torch.from_numpy(resize_image(seq.read_left(i), w, h)).permute(2, 0, 1).float() / 255 for i in range(n)])
    depths = torch.stack([torch.from_numpy(resize_depth(seq.read_depth(i), w, h))[None] for i in range(n)])
    depths = torch.where(depths > 0, depths, torch.full_like(depths, SKY_DEPTH_M))
    gt = seq.poses_left()
    rel = np.linalg.inv(gt[:-1]) @ gt[1:]
    path = float(np.linalg.norm(rel[:, :3, 3], axis=1).sum())
    stub = ExactEngine(images, depths, matrix_to_pose_vec(torch.from_numpy(rel)).float(), camera, shrink)
    rows = {}
    for backend in backends:
        engine, out, previous = with_backend(stub, backend), [], None
        for s in range(0, n, 8):
            relative, _ = infer_frames(engine, images[s : s + 8], previous, camera, with_depth=False)
            out.append(relative)
            previous = images[s + 7 : s + 8]
        est_rel = np.concatenate(out)
        fit = motion_fit(yaw_deg(rel[:, :3, :3]), yaw_deg(est_rel[:, :3, :3]),
                         np.linalg.norm(rel[:, :3, 3], axis=1), np.linalg.norm(est_rel[:, :3, 3], axis=1))
        end = float(np.linalg.norm(chain_poses(est_rel)[-1, :3, 3] - (np.linalg.inv(gt[0]) @ gt[-1])[:3, 3]))
        rows[backend] = {"yaw_bias_deg_per_100m": fit["yaw_bias_deg_per_100m"], "yaw_gain": fit["yaw_gain"],
                         "step_gain": fit["step_gain"], "endpoint_pct": 100 * end / path, "path_m": path}
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("world", help="an `undeepvo synth` output (with depth_2)")
    parser.add_argument("--sequences", nargs="+", default=["00", "01", "02", "03"])
    parser.add_argument("--size", type=parse_size, default=(256, 80))
    parser.add_argument("--shrink", type=float, default=0.7, help="the stub network's pose: shrink x GT + noise")
    parser.add_argument("--backends", nargs="+", choices=BACKENDS, default=list(BACKENDS))
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    for name in args.sequences:
        for backend, r in score_sequence(args.world, name, args.size, args.shrink, args.backends).items():
            print(f"{name} ({r['path_m']:.0f} m) {backend:<7} yaw bias {r['yaw_bias_deg_per_100m']:+.3f} deg/100 m, "
                  f"yaw gain {r['yaw_gain']:.4f}, step gain {r['step_gain']:.4f}, end point {r['endpoint_pct']:.2f} %", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
