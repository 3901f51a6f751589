"""``undeepvo prepare``: rectify one's own stereo frames into a KITTI odometry-layout sequence."""

from __future__ import annotations

from undeepvo.errors import ConfigError


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "prepare",
        help="rectify unrectified stereo frames + calibration into a KITTI odometry-layout sequence",
        description=(
            "Undistort and rectify two folders of stereo frames (cv2.stereoRectify, initUndistortRectifyMap) and "
            "write OUT/sequences/NN/image_0,image_1 (grey) or image_2,image_3 (colour), calib.txt (P0..P3 of the "
            "rectified pair) and times.txt, ready for undeepvo train --data OUT. The calibration is a KITTI raw "
            "calib_cam_to_cam.txt (S/K/D/R/T of the two cameras) or an OpenCV stereo YAML/XML (K1 D1 K2 D2 R T, "
            "T in metres). Prints the median vertical offset of ORB matches before and after. "
            "Needs: pip install 'undeepvo[rectify]'."
        ),
    )
    parser.add_argument("--left", required=True, metavar="DIR", help="folder of unrectified left images")
    parser.add_argument("--right", required=True, metavar="DIR", help="folder of unrectified right images (same names)")
    parser.add_argument("--calib", required=True, metavar="FILE",
                        help="calib_cam_to_cam.txt (KITTI raw) or an OpenCV stereo .yaml/.yml/.xml")
    parser.add_argument("--out", required=True, metavar="DIR", help="dataset root to write (sequences/NN/...)")
    parser.add_argument("--sequence", default="00", help="sequence name (default 00)")
    parser.add_argument("--cameras", default="0,1", metavar="L,R",
                        help="with a KITTI calib: the camera pair, e.g. 0,1 (grey, default) or 2,3 (colour)")
    parser.add_argument("--size", metavar="WxH", help="rectified image size (default: the input size)")
    parser.add_argument("--alpha", type=float, default=0.0,
                        help="0: only valid pixels, zoomed in (default); 1: every input pixel, black borders")
    parser.add_argument("--output", choices=("auto", "grey", "colour"), default="auto",
                        help="image_0/1 (grey) or image_2/3 (colour); auto follows the input images")
    parser.add_argument("--fps", type=float, default=10.0, help="for times.txt without a timestamps.txt (default 10)")
    parser.add_argument("--check-frames", type=int, default=5,
                        help="frames on which to measure the vertical offset before/after (default 5; 0: skip)")
    parser.set_defaults(func=run)


def run(args) -> int:
    from undeepvo.config import parse_size
    from pathlib import Path

    from undeepvo.data.rectify import prepare_sequence
    from undeepvo.utils.paths import check_absent, check_distinct, check_output_folder, only_entries
    from undeepvo.utils.progress import Progress

    # Before any work: --out is new, empty or a KITTI odometry root, and the sequence is a new one
    # there (an existing one cannot be told apart from real KITTI data).
    inputs = {"--left": args.left, "--right": args.right, "--calib": args.calib}
    check_distinct(inputs)
    check_output_folder(args.out, "--out", inputs=inputs, ours=only_entries("sequences", "poses"),
                        what="a KITTI odometry root (sequences/, poses/)")
    check_absent(Path(args.out) / "sequences" / args.sequence, "--out", instead="choose another --sequence or folder")

    try:
        left, right = (int(v) for v in args.cameras.split(","))
    except ValueError:
        raise ConfigError(f"--cameras must look like 0,1; got {args.cameras!r}") from None
    size = parse_size(args.size, "--size") if args.size else None
    with Progress(None, "prepare", unit="pair") as bar:
        def on_frame(done: int, total: int) -> None:
            bar.total = total
            bar.update(done - bar.n)

        summary = prepare_sequence(args.left, args.right, args.calib, args.out, args.sequence, left=left, right=right,
                                   size=size, alpha=args.alpha, cameras=args.output, fps=args.fps,
                                   check_frames=args.check_frames, on_frame=on_frame)
    offsets = summary["vertical_offset_px"]
    print(f"wrote {summary['frames']} rectified pairs ({summary['size'][0]}x{summary['size'][1]}) to "
          f"{summary['sequence_dir']}; baseline {summary['baseline_m']:.4f} m (calibration |T| "
          f"{summary['calib_baseline_m']:.4f} m)")
    if offsets["before"] is not None:
        print(f"median |vertical offset| of ORB matches: {offsets['before']:.3f} px before, {offsets['after']:.3f} px "
              f"after ({summary['matches']['before']} / {summary['matches']['after']} matches)")
    grey = summary["image_dirs"][0].endswith("image_0")
    hint = " --set 'data.cameras=[0,1]'" if grey else ""
    print(f"train with: undeepvo train --data {args.out} --set 'data.train_sequences=[\"{args.sequence}\"]'{hint} ...")
    return 0
