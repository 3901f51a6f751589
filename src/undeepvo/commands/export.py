"""``undeepvo export``: the trained networks as ONNX or TorchScript files plus a manifest.

After writing the files it runs them once (ONNX Runtime or ``torch.jit.load``) on random images
and prints the largest difference from PyTorch, so a broken export is noticed at once.

``--fast`` also writes the fast path (int8 networks for ONNX Runtime, :mod:`undeepvo.export_quantize`),
calibrated on ``--calibration`` frames (default: a short synthetic drive); with ``--accuracy SEQ``
it scores the fast path against fp32 PyTorch on a held-out sequence and stores the table in the
manifest. The folder then serves ``undeepvo infer --checkpoint DIR`` and ``Odometry(DIR, camera)``.

``--format aoti`` compiles both networks ahead of time with TorchInductor (:mod:`undeepvo.export_compiled`;
bf16 on a CPU with native bf16 unless ``--precision fp32``; ``--precision int8`` runs every convolution
on int8 data, calibrated on ``--calibration`` frames like ``--fast``); that folder serves ``infer`` and
``Odometry`` the same way, on the torch version and CPU kind it was built on. ``--accuracy SEQ``
scores it against fp32 PyTorch too.
"""

from __future__ import annotations


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "export", help="export the pose and depth networks to ONNX or TorchScript (and the int8 fast path)",
        description=(
            "Write DIR/pose.{onnx,pt} ((frame_k, frame_k1) -> (B, 6) pose T_k_k1), DIR/depth.{onnx,pt} "
            "(image -> (B, 1, H, W) metres) and DIR/export.json (input size, training intrinsics, conventions). "
            "With --fast also DIR/pose_int8.onnx and DIR/depth_int8.onnx: the fast CPU path that "
            "`undeepvo infer --checkpoint DIR` runs. --format aoti writes DIR/pose.pt2 and DIR/depth.pt2 instead: both "
            "networks compiled ahead of time by TorchInductor for this CPU and torch, which infer runs the same way."
        ),
    )
    parser.add_argument("--checkpoint", required=True, help="undeepvo checkpoint (e.g. RUN/checkpoints/last.pt)")
    parser.add_argument("--format", choices=("onnx", "torchscript", "aoti"), default="onnx",
                        help="default: onnx; aoti: compiled for this CPU by AOTInductor (needs a C++ compiler)")
    parser.add_argument("--precision", choices=("auto", "fp32", "bf16", "int8"),
                        help="arithmetic of --format aoti (default auto: bf16 where the CPU computes it natively; "
                        "int8: every convolution on int8 data, calibrated like --fast)")
    parser.add_argument("--out", required=True, metavar="DIR",
                        help="output folder: new, empty, or an earlier export (replaced once the new one is complete)")
    parser.add_argument("--opset", type=int, help="ONNX opset version (default: torch's default)")
    parser.add_argument("--no-verify", action="store_true", help="skip running the exported files against PyTorch")
    parser.add_argument("--fast", action="store_true",
                        help="also write the fast path: int8 networks (static quantisation) for ONNX Runtime")
    parser.add_argument("--calibration", metavar="SEQUENCE_FOLDER_OR_VIDEO",
                        help="frames that calibrate the int8 ranges: a KITTI sequence folder, image folder or video "
                        "(default: a short drive of the synthetic world, rendered at the network size)")
    parser.add_argument("--calibration-frames", type=int, metavar="N", help="consecutive pairs used for calibration (default 16)")
    parser.add_argument("--accuracy", metavar="SEQUENCE_FOLDER",
                        help="held-out sequence with ground truth (DATA/sequences/NN with depth_2/, DATA/poses/NN.txt): "
                        "score the fast path (or the aoti export) against fp32 PyTorch and store the table in export.json")
    parser.set_defaults(func=run)


def is_export_folder(folder) -> bool:
    """An earlier ``undeepvo export`` output and nothing else (it may be replaced as a whole)."""
    from undeepvo.export import MANIFEST
    from undeepvo.utils.paths import has_entry, only_entries

    return has_entry(MANIFEST)(folder) and only_entries(r"(pose|depth)(_branch)?(_int8)?\.(onnx|pt|pt2)(\.data)?", MANIFEST)(folder)


def run(args) -> int:
    from undeepvo.errors import ConfigError
    from undeepvo.export import export_checkpoint
    from undeepvo.utils.paths import check_output_folder, staged_folder

    int8_aoti = args.format == "aoti" and args.precision == "int8"
    fast_only = [flag for flag, given in (("--calibration", args.calibration), ("--calibration-frames", args.calibration_frames),
                                          ("--accuracy", None if args.format == "aoti" else args.accuracy)) if given is not None]
    if fast_only and not (args.fast or int8_aoti):
        raise ConfigError(f"{', '.join(fast_only)} apply to the int8 paths: add --fast (ONNX Runtime) or "
                          "--format aoti --precision int8")
    if args.precision is not None and args.format != "aoti":
        raise ConfigError("--precision applies to --format aoti (the onnx and torchscript exports are fp32)")
    check_output_folder(args.out, "--out", inputs={"--checkpoint": args.checkpoint, "--calibration": args.calibration,
                                                   "--accuracy": args.accuracy},
                        ours=is_export_folder, staged=True, what="an earlier `undeepvo export` folder (export.json)")
    if args.fast and args.format != "onnx":
        raise ConfigError("--fast needs --format onnx (the fast path runs under ONNX Runtime)")
    with staged_folder(args.out) as stage:  # a failed export leaves no half-written folder
        if args.fast:
            from undeepvo.export_quantize import export_fast_checkpoint

            manifest = export_fast_checkpoint(args.checkpoint, stage, args.opset, verify=not args.no_verify,
                                              calibration=args.calibration, calibration_frames=args.calibration_frames,
                                              accuracy_sequence=args.accuracy)
        elif args.format == "aoti":
            from undeepvo.export_compiled import export_compiled_checkpoint

            manifest = export_compiled_checkpoint(args.checkpoint, stage, args.precision or "auto", verify=not args.no_verify,
                                                  accuracy_sequence=args.accuracy, log=print, calibration=args.calibration,
                                                  calibration_frames=args.calibration_frames)
        else:
            manifest = export_checkpoint(args.checkpoint, stage, args.format, args.opset, verify=not args.no_verify)
    W, H = manifest["input"]["width"], manifest["input"]["height"]
    opset = f", opset {manifest['opset']}" if manifest.get("opset") else ""
    files = [*manifest["files"].values(), *manifest.get("fast", {}).get("files", {}).values(), "export.json"]
    print(f"exported {args.format}{opset} at {W}x{H} to {args.out}: {', '.join(files)}")
    if "check" in manifest:
        check = manifest["check"]
        print(
            f"check against PyTorch: max |pose diff| = {check['pose_max_abs_diff']:.2e}, "
            f"max |depth diff| = {check['depth_max_abs_diff']:.2e} m"
        )
    compiled = manifest.get("compiled")
    if compiled:
        print(f"compiled: {compiled['precision']} for {compiled['cpu_capability']} CPUs and torch {compiled['torch']}, "
              f"batch {compiled['max_batch']} a call (compiling took {sum(compiled['compile_seconds'].values()):.0f} s)")
        if "calibration" in compiled:
            print(f"int8 convolutions calibrated on {compiled['calibration']['pairs']} pairs of {compiled['calibration']['source']}")
        if "check" in compiled:
            c = compiled["check"]
            print(f"compiled against fp32 PyTorch on {c['on']}: depth {100 * c['depth_mean_rel_diff']:.2f} % mean relative "
                  f"difference, pose RMS {100 * c['translation_rel_rms']:.2f} % translation, {100 * c['rotation_rel_rms']:.2f} % rotation")
        if "accuracy" in compiled:
            from undeepvo.evaluation.fast_path import format_accuracy_table

            print(format_accuracy_table(compiled["accuracy"]))
    fast = manifest.get("fast")
    if fast:
        print(f"fast path: depth {fast['depth']['precision']}, pose {fast['pose']['precision']} "
              f"({fast['quantization']['format']}, calibrated on {fast['calibration']['pairs']} pairs of {fast['calibration']['source']})")
        if "check" in fast:
            c = fast["check"]
            print(f"fast path against fp32 PyTorch on the calibration pairs: depth {100 * c['depth_mean_rel_diff']:.2f} % mean "
                  f"relative difference, pose RMS {100 * c['translation_rel_rms']:.2f} % translation, "
                  f"{100 * c['rotation_rel_rms']:.2f} % rotation")
        if "accuracy" in fast:
            from undeepvo.evaluation.fast_path import format_accuracy_table

            print(format_accuracy_table(fast["accuracy"]))
    return 0
