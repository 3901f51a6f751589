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
    odom.add_argument("--html", metavar="FILE", help="write a self-contained HTML page: tables, turns, interactive "
                      "top view, plots (opens with no network)")
    odom.set_defaults(func=run_odometry)

    depth = targets.add_parser(
        "depth", help="depth maps: Abs Rel, Sq Rel, RMSE, RMSE log, delta thresholds",
        description="Depth evaluation with monodepth's conventions (GT in (1e-3, 80] m, predictions clipped).",
    )
    depth.add_argument("--gt", help="folder of 16-bit KITTI depth PNGs (or .npy), or an .npz (with --split: the "
                       "export-gt .npz; default: computed from --data)")
    depth.add_argument("--split", help="score a KITTI raw test split with its standard protocol: eigen (velodyne GT, "
                       "Garg crop), eigen_benchmark (annotated GT, no crop), or a list file; needs --data")
    depth.add_argument("--data", metavar="RAW_ROOT", help="with --split: the KITTI raw root (holds the DATE folders)")
    depth.add_argument("--annotated", metavar="DIR", help="with --split eigen_benchmark: where data_depth_annotated "
                       "is (default: inside --data)")
    source = depth.add_mutually_exclusive_group(required=True)
    source.add_argument("--pred", help="folder of .npy depth maps in metres (or PNGs), or an .npz")
    source.add_argument("--checkpoint", help="compute predictions from this checkpoint instead of reading --pred")
    depth.add_argument("--images", help="with --checkpoint: the images to predict from (default: image_N beside "
                       "a KITTI depth_N folder given as --gt)")
    depth.add_argument("--calib", help="with --checkpoint: KITTI calib.txt (row P2) or a raw drive's "
                       "calib_cam_to_cam.txt (row P_rect_02) for the intrinsics (default: the sequence's calib.txt beside --gt)")
    depth.add_argument("--median-scaling", action="store_true",
                       help="scale each prediction by median(gt)/median(pred) (off: depth is metric)")
    depth.add_argument("--crop", choices=("garg", "eigen", "none"), default=None,
                       help="evaluate inside this crop only (default: none; with --split, the split's protocol)")
    depth.add_argument("--min-depth", type=float, default=1e-3, help="valid GT is > this (m); predictions clipped")
    depth.add_argument("--max-depth", type=float, default=80.0, help="valid GT is <= this (m); predictions clipped")
    depth.add_argument("--resize-pred", action="store_true",
                       help="resize predictions bilinearly to GT size (otherwise a size mismatch is an error)")
    depth.add_argument("--json", metavar="FILE", help="write the results as JSON")
    depth.add_argument("--html", metavar="FILE", help="write a self-contained HTML page: metrics and, with --pred, "
                       "depth strips (image | prediction | GT)")
    depth.set_defaults(func=run_depth)

    export = targets.add_parser(
        "export-gt", help="write a KITTI raw test split's ground-truth depth into one .npz",
        description="Project the velodyne scans (or read the annotated depth maps) of every line of a test split "
        "into one compressed .npz (keys 000000, 000001, ...: the split's line numbers), as monodepth2's "
        "export_gt_depth.py does. Then: undeepvo eval depth --split SPLIT --data RAW_ROOT --gt FILE ...",
    )
    export.add_argument("--split", required=True, help="eigen, eigen_benchmark, or a list file (DATE/DRIVE FRAME l)")
    export.add_argument("--data", required=True, metavar="RAW_ROOT", help="the KITTI raw root (holds the DATE folders)")
    export.add_argument("--out", required=True, metavar="FILE", help="the .npz to write, e.g. gt_depths.npz")
    export.add_argument("--source", choices=("velodyne", "annotated"), default=None,
                        help="default: annotated for eigen_benchmark, velodyne otherwise")
    export.add_argument("--convention", choices=("eigen", "exact"), default="eigen",
                        help="velodyne projection: eigen (monodepth2's, default: comparable with published tables) "
                        "or exact (camera z at the rounded pixel); see undeepvo.evaluation.velodyne")
    export.add_argument("--annotated", metavar="DIR", help="where data_depth_annotated is (default: inside --data)")
    export.set_defaults(func=run_export_gt)

    poses = targets.add_parser(
        "export-poses", help="write a KITTI raw drive's ground-truth trajectory (from its oxts GPS/IMU)",
        description="Convert a raw drive's oxts files into the trajectory of a rectified camera with the devkit's "
        "chain (Mercator IMU poses, calib_imu_to_velo, calib_velo_to_cam, R_rect_00, P_rect_0N), in the KITTI "
        "odometry format: one 3x4 row a frame, the first the identity (x right, y down, z forward). Then: "
        "undeepvo eval odom --gt FILE --est ...",
    )
    poses.add_argument("--data", required=True, metavar="RAW_ROOT", help="the KITTI raw root (holds the DATE folders)")
    poses.add_argument("--drive", required=True, help="DATE_drive_NNNN_sync or DATE/DATE_drive_NNNN_sync")
    poses.add_argument("--out", required=True, metavar="FILE", help="the pose file to write, e.g. 0001.txt")
    poses.add_argument("--camera", type=int, choices=(0, 1, 2, 3), default=2,
                       help="the rectified camera whose trajectory it is (default 2, the left colour camera)")
    poses.set_defaults(func=run_export_poses)


def _check_paths(inputs: dict, json=None, html=None, plots=None) -> None:
    """Before any work: the inputs differ, and no output would overwrite an input or a file that
    undeepvo did not write (see :mod:`undeepvo.utils.paths`)."""
    from undeepvo.utils.paths import (
        check_distinct,
        check_output_file,
        check_output_folder,
        undeepvo_files,
        written_html,
        written_json,
    )

    check_distinct(inputs)
    if json is not None:
        check_output_file(json, "--json", inputs=inputs, ours=written_json, what="a JSON file")
    if html is not None:
        check_output_file(html, "--html", inputs=inputs, ours=written_html, what="an HTML page")
    if plots is not None:
        # The demo keeps its plots beside its JSON results and depth samples: all of them are ours.
        check_output_folder(plots, "--plots", inputs=inputs, what="a folder of undeepvo plots and results",
                            ours=undeepvo_files(r"(trajectory|errors|depth_sample)_.+\.png"))
    check_distinct({"--json": json, "--html": html, "--plots": plots})


def _marked(result: dict) -> dict:
    """``result`` with the version that wrote it (a later run recognises its own file by it)."""
    from undeepvo import __version__

    return {**result, "undeepvo_version": __version__}


def _relative_error_notes(result: dict) -> list[str]:
    """Why t_rel and r_rel are n/a: a sequence with no segment, because its path is too short."""
    from undeepvo.evaluation.odometry import SEGMENT_LENGTHS_M

    shortest = SEGMENT_LENGTHS_M[0]
    notes = []
    for name, seq in result["sequences"].items():
        if seq["segments"]:
            continue
        length = seq["path_length_m"]
        why = (f"its GT path ({length:.1f} m) is shorter than the shortest segment ({shortest:g} m)" if length < shortest
               else f"no segment of {shortest:g} m fits its frames")
        notes.append(f"note: t_rel and r_rel of sequence {name} are n/a: {why}")
    return notes


def run_odometry(args) -> int:
    from undeepvo.evaluation.odometry import evaluate_odometry, load_odometry_inputs
    from undeepvo.evaluation.report import (
        format_odometry_extras,
        format_odometry_table,
        format_per_length_table,
        format_motion_fit,
        format_speed_bins,
        write_json,
    )

    _check_paths({"--gt": args.gt, "--est": args.est}, json=args.json, html=args.html, plots=args.plots)
    gt, est, inputs = load_odometry_inputs(args.gt, args.est)
    for name, info in inputs.items():
        if info["format"] == "indexed":
            print(f"{name}: {info['est_file']} is indexed; matched {info['frames']} of "
                  f"{info['gt_frames']} GT frames by index")
    result = evaluate_odometry(gt, est, precision=args.precision)
    result["inputs"] = inputs
    result["headline_align"] = args.align
    from undeepvo.evaluation.turns import format_turn_table, turn_table

    result["turns"] = {name: turn_table(gt[name], est[name]) for name in result["sequences"]}
    print(format_odometry_table(result, args.align))
    for note in _relative_error_notes(result):
        print(note)
    print()
    print(format_per_length_table(result["pooled"]))
    print()
    print(format_odometry_extras(result))
    print()
    print(format_speed_bins(result["pooled"]["speed_bins"]))
    print(format_motion_fit(result["pooled"]["motion_fit"]))
    for name, turns in result["turns"].items():
        print()
        print(format_turn_table(turns, f"turns of sequence {name} (GT heading change >= 20 deg; + = right turn):"))
    if args.json:
        write_json(args.json, _marked(result))
        print(f"wrote {args.json}")
    if args.plots:
        from undeepvo.evaluation.plots import save_odometry_plots

        written = save_odometry_plots(gt, est, result, args.plots, align=args.align)
        print(f"wrote {len(written)} plots to {args.plots}")
    if args.html:
        from undeepvo.evaluation.html import write_odometry_page

        print(f"wrote {write_odometry_page(args.html, result, gt, est, args.align, json_path=args.json)}")
    return 0


def run_depth(args) -> int:
    from undeepvo.errors import ConfigError
    from undeepvo.evaluation.depth import evaluate_depth_files
    from undeepvo.evaluation.report import format_depth_table, write_json

    if not 0 < args.min_depth < args.max_depth:
        raise ConfigError(f"need 0 < --min-depth < --max-depth, got {args.min_depth} and {args.max_depth}")
    inputs = {"--gt": args.gt, "--pred": args.pred, "--checkpoint": args.checkpoint, "--images": args.images,
              "--calib": args.calib, "--data": args.data, "--annotated": args.annotated, "--split": _split_path(args.split)}
    _check_paths(inputs, json=args.json, html=args.html)
    crop = None if args.crop == "none" else args.crop
    options = dict(min_depth=args.min_depth, max_depth=args.max_depth, crop=crop, median_scaling=args.median_scaling)
    if args.split:
        from undeepvo.evaluation.split_depth import evaluate_split_depth

        if not args.data:
            raise ConfigError("--split needs --data RAW_ROOT (the KITTI raw root with the DATE folders)")
        options["crop"] = "protocol" if args.crop is None else crop
        result = evaluate_split_depth(args.data, args.split, checkpoint=args.checkpoint, pred=args.pred, gt=args.gt,
                                      annotated_root=args.annotated, resize_pred=args.resize_pred, **options)
        print(f"split {args.split} ({result['split_file']}), GT: {result['gt']}")
    elif not args.gt:
        raise ConfigError("give --gt (depth maps), or --split with --data for a KITTI raw test split")
    elif args.checkpoint:
        from undeepvo.evaluation.checkpoint_depth import evaluate_checkpoint_depth

        result = evaluate_checkpoint_depth(args.checkpoint, args.gt, args.images, args.calib, **options)
    else:
        result = evaluate_depth_files(args.gt, args.pred, resize_pred=args.resize_pred, **options)
    print(format_depth_table(result))
    if result.get("unused_predictions"):
        print(f"note: {result['unused_predictions']} predictions have no GT frame and were ignored")
    if args.json:
        write_json(args.json, _marked(result))
        print(f"wrote {args.json}")
    if args.html:
        from undeepvo.evaluation.html import depth_strips_from_files, write_depth_page

        plain_files = args.pred and args.gt and not args.split
        strips = depth_strips_from_files(args.gt, args.pred, args.resize_pred, args.images) if plain_files else []
        print(f"wrote {write_depth_page(args.html, result, strips, json_path=args.json)}")
    return 0


def _split_path(split):
    """``--split`` when it names a file or folder (an input), None for a packaged split name."""
    from pathlib import Path

    return split if split and Path(split).exists() else None


def run_export_gt(args) -> int:
    from undeepvo.evaluation.split_depth import export_split_ground_truth
    from undeepvo.utils.paths import check_output_file, written_depth_npz
    from undeepvo.utils.progress import Progress

    inputs = {"--data": args.data, "--annotated": args.annotated, "--split": _split_path(args.split)}
    check_output_file(args.out, "--out", inputs=inputs, ours=written_depth_npz, what="an .npz of `eval export-gt`")
    with Progress(None, "export-gt", unit="frame") as bar:
        def on_frame(done: int, total: int) -> None:
            bar.total = total
            bar.update(done - bar.n)

        summary = export_split_ground_truth(args.data, args.split, args.out, source=args.source,
                                            convention=args.convention, annotated_root=args.annotated,
                                            on_frame=on_frame)
    source = f"velodyne, {summary['convention']} convention" if summary["source"] == "velodyne" else "annotated"
    print(f"wrote {summary['frames']} depth maps ({source}, {summary['valid_pixels']} valid pixels) of "
          f"{summary['split_file']} to {summary['out']}")
    return 0


def run_export_poses(args) -> int:
    from undeepvo.data.oxts import export_drive_ground_truth
    from undeepvo.evaluation.odometry import trajectory_distances
    from undeepvo.evaluation.turns import headings_deg
    from undeepvo.utils.paths import check_output_file, written_poses

    # An earlier export is replaced; KITTI's own pose files (another number format) never are.
    check_output_file(args.out, "--out", inputs={"--data": args.data}, ours=written_poses,
                      what="a pose file written by undeepvo")
    poses = export_drive_ground_truth(args.data, args.drive, args.out, cam=args.camera)
    print(f"wrote {len(poses)} poses of camera {args.camera} ({trajectory_distances(poses)[-1]:.1f} m, heading "
          f"change {headings_deg(poses)[-1]:+.1f} deg, + = right) to {args.out}")
    return 0
