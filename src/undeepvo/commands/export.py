"""``undeepvo export``: the trained networks as ONNX or TorchScript files plus a manifest.

After writing the files it runs them once (ONNX Runtime or ``torch.jit.load``) on random images
and prints the largest difference from PyTorch, so a broken export is noticed at once.
"""

from __future__ import annotations


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "export", help="export the pose and depth networks to ONNX or TorchScript",
        description=(
            "Write DIR/pose.{onnx,pt} ((frame_k, frame_k1) -> (B, 6) pose T_k_k1), DIR/depth.{onnx,pt} "
            "(image -> (B, 1, H, W) metres) and DIR/export.json (input size, training intrinsics, conventions)."
        ),
    )
    parser.add_argument("--checkpoint", required=True, help="undeepvo checkpoint (e.g. RUN/checkpoints/last.pt)")
    parser.add_argument("--format", choices=("onnx", "torchscript"), default="onnx", help="default: onnx")
    parser.add_argument("--out", required=True, metavar="DIR", help="output folder (created; files are overwritten)")
    parser.add_argument("--opset", type=int, help="ONNX opset version (default: torch's default)")
    parser.add_argument("--no-verify", action="store_true", help="skip running the exported files against PyTorch")
    parser.set_defaults(func=run)


def run(args) -> int:
    from undeepvo.export import export_checkpoint

    manifest = export_checkpoint(args.checkpoint, args.out, args.format, args.opset, verify=not args.no_verify)
    W, H = manifest["input"]["width"], manifest["input"]["height"]
    opset = f", opset {manifest['opset']}" if manifest.get("opset") else ""
    files = ", ".join([*manifest["files"].values(), "export.json"])
    print(f"exported {args.format}{opset} at {W}x{H} to {args.out}: {files}")
    if "check" in manifest:
        check = manifest["check"]
        print(
            f"check against PyTorch: max |pose diff| = {check['pose_max_abs_diff']:.2e}, "
            f"max |depth diff| = {check['depth_max_abs_diff']:.2e} m"
        )
    return 0
