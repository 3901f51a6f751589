"""``undeepvo infer``: monocular odometry and metric depth on a sequence, written to a folder.

Input is a KITTI sequence folder (``sequences/NN``: ``image_<camera>/``, ``calib.txt``,
``times.txt``), any folder of images, or a video file (needs ``pip install imageio[ffmpeg]``).
Intrinsics are required (depth and translation are rescaled for the camera's focal length):
``--intrinsics`` or ``--calib``, or the sequence's own ``calib.txt``.

``poses.txt`` is in KITTI's convention. When a KITTI calib is known, it holds cam0's poses
(``T_w_cam0 = T_cam0_cam2 T_w_cam2 T_cam2_cam0``), like ``poses/NN.txt``, so
``undeepvo eval odom --gt poses/NN.txt --est OUT/poses.txt`` compares like with like; otherwise it
holds the input camera's own poses. ``infer.json`` says which (``pose_frame``).
"""

from __future__ import annotations


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "infer",
        help="monocular VO and depth on a KITTI sequence, image folder or video",
        description=(
            "Monocular odometry and metric depth with a trained checkpoint. Input: a KITTI sequence folder "
            "(sequences/NN: image_<camera>/, calib.txt, times.txt), a folder of images, or a video file "
            "(needs: pip install imageio[ffmpeg]). Intrinsics are required, since depth and translation are "
            "rescaled for the camera's focal length: --intrinsics, --calib, or the sequence's calib.txt. "
            "With a KITTI calib, poses.txt holds cam0's trajectory like poses/NN.txt (undeepvo eval odom "
            "--gt poses/NN.txt --est OUT/poses.txt); otherwise the input camera's. infer.json says which."
        ),
    )
    parser.add_argument("source", metavar="SEQUENCE_OR_FOLDER", help="KITTI sequence folder (sequences/NN), folder of images, or video file")
    parser.add_argument("--checkpoint", required=True, help="checkpoint written by undeepvo train (RUN/checkpoints/last.pt)")
    parser.add_argument("--out", required=True, metavar="DIR", help="output folder: poses.txt, poses_tum.txt, depth/, depth_png/, trajectory.png, infer.json")
    intrinsics = parser.add_mutually_exclusive_group()
    intrinsics.add_argument("--intrinsics", metavar="FX,FY,CX,CY", help="pinhole intrinsics in pixels at the images' own size")
    intrinsics.add_argument("--calib", metavar="FILE", help="KITTI calib.txt (row P<camera>); default: the sequence's calib.txt")
    parser.add_argument("--camera", type=int, default=2, choices=(0, 1, 2, 3), help="KITTI camera: image_N folder and P_N row (default 2, left colour)")
    parser.add_argument("--batch", type=int, default=8, help="frames per network call (default 8)")
    parser.add_argument("--device", choices=("cpu", "cuda"), help="default: cuda when available")
    parser.add_argument("--precision", choices=("fp32", "bf16"), default="fp32", help="network arithmetic (default fp32)")
    parser.add_argument("--no-depth", action="store_true", help="odometry only: write no depth maps")
    parser.add_argument("--depth-size", choices=("input", "network"), default="input",
                        help="size of the written depth maps: the input images' (default; what eval depth compares to GT) or the network's")
    parser.add_argument("--max-frames", type=int, help="use only the first N frames")
    parser.add_argument("--fps", type=float, help="frame rate for TUM timestamps (default: times.txt, the video's rate, or 10 Hz)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.set_defaults(func=run)


def run(args) -> int:
    from undeepvo.inference.odometry import run_sequence

    summary = run_sequence(
        args.source, args.checkpoint, args.out, args.intrinsics, calib=args.calib, camera_index=args.camera,
        batch=args.batch, device=args.device, precision=args.precision, depth=not args.no_depth,
        depth_size=args.depth_size, max_frames=args.max_frames, fps=args.fps, progress=not args.no_progress,
    )
    rate = summary["frames_per_s"]
    print(
        f"{summary['frames']} frames, path {summary['path_length_m']:.2f} m, "
        f"{rate:.1f} frames/s on {summary['device']} (networks {summary['network_frames_per_s']:.1f} frames/s), "
        f"poses in {summary['pose_frame']} frame"
    )
    for name, path in summary["paths"].items():
        print(f"  {name}: {path}")
    return 0
