"""``undeepvo infer``: monocular odometry and metric depth on a sequence, written to a folder.

Input is a KITTI sequence folder (``sequences/NN``: ``image_<camera>/``, ``calib.txt``,
``times.txt``), a KITTI raw drive (``RAW_ROOT/DATE/DATE_drive_NNNN_sync``, or its ``image_0<camera>``
or ``image_0<camera>/data`` folder: ``P_rect_0<camera>`` of ``DATE/calib_cam_to_cam.txt``,
``image_0<camera>/timestamps.txt``), any folder of images, or a video file (needs
``pip install "undeepvo[video]"``). Intrinsics are required (depth and translation are rescaled for
the camera's focal length): ``--intrinsics`` or ``--calib``, or the sequence's or drive's own calib.
Grayscale frames are accepted (the channel is repeated to RGB; a note says so once).

``poses.txt`` is in KITTI's convention. When a KITTI calib is known, it holds cam0's poses
(``T_w_cam0 = T_cam0_cam2 T_w_cam2 T_cam2_cam0``), like ``poses/NN.txt``, so
``undeepvo eval odom --gt poses/NN.txt --est OUT/poses.txt`` compares like with like; otherwise it
holds the input camera's own poses. ``infer.json`` says which (``pose_frame``).

``--checkpoint`` also takes an ``undeepvo export --fast`` folder: the int8 fast path (ONNX
Runtime, CPU; see :mod:`undeepvo.inference.fast`).

``--video OUT.mp4`` also writes each frame as image | colour-mapped depth | top view of the
trajectory so far (H.264, at the input's frame rate; the ``[video]`` extra).
"""

from __future__ import annotations

import argparse

from undeepvo.inference.backends import BACKENDS, DEFAULT_BACKEND
from undeepvo.utils.precision import PRECISIONS

def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "infer",
        help="monocular VO and depth on a KITTI sequence, KITTI raw drive, image folder or video",
        description=(
            "Monocular odometry and metric depth with a trained checkpoint. Input: a KITTI sequence folder "
            "(sequences/NN: image_<camera>/, calib.txt, times.txt), a KITTI raw drive (RAW_ROOT/DATE/"
            "DATE_drive_NNNN_sync, or its image_0<camera> or image_0<camera>/data folder: row P_rect_0<camera> of "
            "DATE/calib_cam_to_cam.txt, image_0<camera>/timestamps.txt), a folder of images, or a video file "
            "(needs: pip install \"undeepvo[video]\"). Intrinsics are required, since depth and translation are "
            "rescaled for the camera's focal length: --intrinsics, --calib, or the sequence's or drive's calib. "
            "Grayscale images are accepted (the channel is repeated to RGB). "
            "With a KITTI calib, poses.txt holds cam0's trajectory like poses/NN.txt (undeepvo eval odom "
            "--gt poses/NN.txt --est OUT/poses.txt); otherwise the input camera's. infer.json says which."
        ),
    )
    parser.add_argument("source", metavar="SEQUENCE_FOLDER_OR_VIDEO",
                        help="KITTI sequence folder (sequences/NN), KITTI raw drive folder (or its image_0N folder), "
                        "folder of images, or video file")
    parser.add_argument("--checkpoint", required=True,
                        help="checkpoint written by undeepvo train (RUN/checkpoints/last.pt), or a folder written by "
                        "`undeepvo export --fast`: its int8 networks under ONNX Runtime, the fast CPU path")
    parser.add_argument("--out", required=True, metavar="DIR",
                        help="output folder: poses.txt, poses_tum.txt, depth/, depth_png/, trajectory.png, infer.json; "
                        "new, empty, or an earlier infer output, which is replaced only once the new result is complete")
    intrinsics = parser.add_mutually_exclusive_group()
    intrinsics.add_argument("--intrinsics", metavar="FX,FY,CX,CY",
                            help="pinhole intrinsics in pixels at the images' own size (overrides a sequence's or drive's calib)")
    intrinsics.add_argument("--calib", metavar="FILE",
                            help="KITTI calib.txt (row P<camera>) or raw calib_cam_to_cam.txt (row P_rect_0<camera>); "
                            "default: the sequence's calib.txt or the raw drive's DATE/calib_cam_to_cam.txt")
    parser.add_argument("--camera", type=int, default=2, choices=(0, 1, 2, 3),
                        help="KITTI camera: image_N (raw: image_0N) folder and P_N (raw: P_rect_0N) row (default 2, left colour)")
    parser.add_argument("--batch", type=int, default=8, help="frames per network call (default 8)")
    parser.add_argument("--device", choices=("cpu", "cuda"), help="default: cuda when available")
    parser.add_argument("--precision", choices=PRECISIONS, default="fp32", help="network arithmetic (default fp32; fp16 needs a CUDA GPU)")
    backends = parser.add_mutually_exclusive_group()
    backends.add_argument("--backend", choices=BACKENDS, default=DEFAULT_BACKEND,
                          help="pose back end (docs/backends.md): none = the pose network alone (fastest); "
                          "pair = each frame pair refined by photometric alignment on the predicted depth; "
                          f"window = a sliding window of keyframes optimised jointly (default: {DEFAULT_BACKEND})")
    backends.add_argument("--no-refine", dest="backend", action="store_const", const="none",
                          help="the same as --backend none (the older flag)")
    backends.add_argument("--refine", dest="backend", action="store_const", const="pair",
                          help="the same as --backend pair (the older flag)")
    parser.add_argument("--no-depth", action="store_true", help="odometry only: write no depth maps")
    parser.add_argument("--depth-size", choices=("input", "network"), default="input",
                        help="size of the written depth maps: the input images' (default; what eval depth compares to GT) or the network's")
    parser.add_argument("--max-frames", type=int, help="use only the first N frames")
    parser.add_argument("--video", metavar="FILE.mp4",
                        help="also write a video: image | colour-mapped depth | top view of the trajectory so far, "
                        "at the input's frame rate (H.264; needs the [video] extra)")
    parser.add_argument("--fps", type=float, help="frame rate for TUM timestamps and --video (default: times.txt, the video's rate, or 10 Hz)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.set_defaults(func=run)


def run(args) -> int:
    from undeepvo.inference.odometry import run_sequence

    summary = run_sequence(
        args.source, args.checkpoint, args.out, args.intrinsics, calib=args.calib, camera_index=args.camera,
        batch=args.batch, device=args.device, precision=args.precision, depth=not args.no_depth,
        depth_size=args.depth_size, max_frames=args.max_frames, fps=args.fps, progress=not args.no_progress,
        video=args.video, backend=args.backend,
    )
    rate = summary["frames_per_s"]
    for note in summary["notes"]:
        print(f"note: {note}")
    print(
        f"{summary['frames']} frames, path {summary['path_length_m']:.2f} m, "
        f"{rate:.1f} frames/s on {summary['device']} (networks {summary['network_frames_per_s']:.1f} frames/s), "
        f"poses in {summary['pose_frame']} frame"
    )
    if summary["video"]:
        v = summary["video"]
        print(f"video: {v['frames']} frames, {v['width']}x{v['height']} at {v['fps']:.3g} frames/s "
              f"({v['duration_s']:.1f} s, {v['bytes'] / 1e6:.2f} MB)")
    for name, path in summary["paths"].items():
        print(f"  {name}: {path}")
    return 0
