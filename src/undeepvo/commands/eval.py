"""``undeepvo eval odom`` and ``undeepvo eval depth``: KITTI-standard scores of saved results.

Odometry: ``--gt`` and ``--est`` are two pose files or two folders of ``NN.txt``. The table
headlines the ATE after ``--align`` (default ``se3``: UnDeepVO claims absolute scale, so the
headline must not hide a scale error; the JSON always holds all three alignments). The relative
error (t_rel, r_rel) never uses an alignment: it is the devkit's, on segment-relative motions.
"""

from __future__ import annotations

ODOM_ALIGN_DEFAULT = "se3"


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "eval", help="score trajectories (KITTI devkit) or depth maps",
        description="Score saved results with the KITTI conventions.",
    )
    targets = parser.add_subparsers(dest="eval_target", metavar="TARGET")

    def show_help(args) -> int:
        parser.print_help()
        return 2

    parser.set_defaults(func=show_help)

    odom = targets.add_parser(
        "odom", help="trajectories: KITTI relative error, ATE, RPE, snippet ATE",
        description="KITTI odometry evaluation, exact to the official devkit's relative error.",
    )
    odom.add_argument("--gt", required=True, help="GT pose file, or folder of NN.txt (or a KITTI root with poses/)")
    odom.add_argument("--est", required=True,
                      help="estimated pose file, or folder of NN.txt (12 numbers a line, or 13: frame index + 12)")
    odom.add_argument("--align", choices=("none", "se3", "sim3"), default=ODOM_ALIGN_DEFAULT,
                      help=f"ATE alignment shown in the table and plots (default {ODOM_ALIGN_DEFAULT}; "
                      "JSON has all three)")
    odom.add_argument("--precision", choices=("float32", "float64"), default="float32",
                      help="arithmetic of the relative error: float32 mirrors the devkit (default), float64 is exact")
    odom.add_argument("--json", metavar="FILE", help="write all results as JSON")
    odom.add_argument("--plots", metavar="DIR", help="write top-view trajectory and per-length error plots (PNG)")
    odom.set_defaults(func=run_odometry)

    depth = targets.add_parser(
        "depth", help="depth maps: Abs Rel, Sq Rel, RMSE, RMSE log, delta thresholds",
        description="Depth evaluation with monodepth's conventions (GT in (1e-3, 80] m, predictions clipped).",
    )
    depth.add_argument("--gt", required=True, help="folder of 16-bit KITTI depth PNGs (or .npy), or an .npz")
    source = depth.add_mutually_exclusive_group(required=True)
    source.add_argument("--pred", help="folder of .npy depth maps in metres (or PNGs), or an .npz")
    source.add_argument("--checkpoint", help="compute predictions from this checkpoint instead of reading --pred")
    depth.add_argument("--images", help="with --checkpoint: the images to predict from (default: image_N beside "
                       "a KITTI depth_N folder given as --gt)")
    depth.add_argument("--calib", help="with --checkpoint: KITTI calib.txt for the intrinsics (default: the "
                       "sequence's calib.txt beside --gt)")
    depth.add_argument("--median-scaling", action="store_true",
                       help="scale each prediction by median(gt)/median(pred) (off: depth is metric)")
    depth.add_argument("--crop", choices=("garg", "eigen"), default=None, help="evaluate inside this crop only")
    depth.add_argument("--min-depth", type=float, default=1e-3, help="valid GT is > this (m); predictions clipped")
    depth.add_argument("--max-depth", type=float, default=80.0, help="valid GT is <= this (m); predictions clipped")
    depth.add_argument("--resize-pred", action="store_true",
                       help="resize predictions bilinearly to GT size (otherwise a size mismatch is an error)")
    depth.add_argument("--json", metavar="FILE", help="write the results as JSON")
    depth.set_defaults(func=run_depth)


def run_odometry(args) -> int:
    from undeepvo.evaluation.odometry import evaluate_odometry, load_odometry_inputs
    from undeepvo.evaluation.report import (
        format_odometry_extras,
        format_odometry_table,
        format_per_length_table,
        write_json,
    )

    gt, est, inputs = load_odometry_inputs(args.gt, args.est)
    for name, info in inputs.items():
        if info["format"] == "indexed":
            print(f"{name}: {info['est_file']} is indexed; matched {info['frames']} of "
                  f"{info['gt_frames']} GT frames by index")
    result = evaluate_odometry(gt, est, precision=args.precision)
    result["inputs"] = inputs
    result["headline_align"] = args.align
    print(format_odometry_table(result, args.align))
    print()
    print(format_per_length_table(result["pooled"]))
    print()
    print(format_odometry_extras(result))
    if args.json:
        write_json(args.json, result)
        print(f"wrote {args.json}")
    if args.plots:
        from undeepvo.evaluation.plots import save_odometry_plots

        written = save_odometry_plots(gt, est, result, args.plots, align=args.align)
        print(f"wrote {len(written)} plots to {args.plots}")
    return 0


def run_depth(args) -> int:
    from undeepvo.errors import ConfigError
    from undeepvo.evaluation.depth import evaluate_depth_files
    from undeepvo.evaluation.report import format_depth_table, write_json

    if not 0 < args.min_depth < args.max_depth:
        raise ConfigError(f"need 0 < --min-depth < --max-depth, got {args.min_depth} and {args.max_depth}")
    options = dict(min_depth=args.min_depth, max_depth=args.max_depth, crop=args.crop, median_scaling=args.median_scaling)
    if args.checkpoint:
        result = _evaluate_checkpoint(args, options)
    else:
        result = evaluate_depth_files(args.gt, args.pred, resize_pred=args.resize_pred, **options)
    print(format_depth_table(result))
    if result.get("unused_predictions"):
        print(f"note: {result['unused_predictions']} predictions have no GT frame and were ignored")
    if args.json:
        write_json(args.json, result)
        print(f"wrote {args.json}")
    return 0


def _evaluate_checkpoint(args, options: dict) -> dict:
    """Predict depth for every GT frame with a checkpoint and score it at GT size.

    Images and intrinsics default to the KITTI layout around ``--gt``: ``sequences/NN/depth_2``
    pairs with ``sequences/NN/image_2`` and ``sequences/NN/calib.txt`` (P2).
    """
    from pathlib import Path

    from undeepvo.data.kitti import read_calib, read_image
    from undeepvo.errors import ConfigError, DataError
    from undeepvo.evaluation.depth import evaluate_depth_arrays, load_depth_frames, resize_bilinear
    from undeepvo.inference.engine import InferenceEngine, images_to_tensor

    gt_dir = Path(args.gt)
    cam_index = gt_dir.name.split("_")[-1] if gt_dir.name.startswith("depth_") else "2"
    images_dir = Path(args.images) if args.images else gt_dir.parent / f"image_{cam_index}"
    calib_path = Path(args.calib) if args.calib else gt_dir.parent / "calib.txt"
    if not images_dir.is_dir():
        raise ConfigError(f"{images_dir}: image folder not found (give --images)")
    if not calib_path.is_file():
        raise ConfigError(f"{calib_path}: calib file not found (give --calib)")
    gt_frames = load_depth_frames(gt_dir)
    engine = InferenceEngine.from_checkpoint(args.checkpoint)
    calib = read_calib(calib_path)
    gts, preds = [], []
    for i, name in enumerate(gt_frames.names):
        matches = sorted(images_dir.glob(f"{name}.*"))
        if not matches:
            raise DataError(f"{images_dir}: no image for GT frame {name}")
        image = read_image(matches[0])
        camera = calib.camera(int(cam_index), image.shape[1], image.shape[0])
        depth = engine.depth(images_to_tensor([image], engine.size), camera)[0, 0].cpu().numpy()
        gt = gt_frames[i]
        gts.append(gt)
        preds.append(resize_bilinear(depth, *gt.shape))
    result = evaluate_depth_arrays(gts, preds, names=gt_frames.names, **options)
    result["predictions"] = f"computed from {args.checkpoint} (step {engine.checkpoint_step})"
    return result
