"""``undeepvo synth-raw``: write a synthetic drive in the KITTI raw layout, with velodyne scans."""

from __future__ import annotations


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "synth-raw",
        help="write a synthetic drive in the KITTI raw layout (4 cameras, 64-beam velodyne scans, exact depth)",
        description=(
            "Render one synthetic drive into the KITTI raw layout: DATE/calib_cam_to_cam.txt, calib_velo_to_cam.txt, "
            "DATE/DATE_drive_NNNN_sync/image_00..03/data, timestamps, velodyne_points/data/*.bin (an HDL-64E-like "
            "64-beam scan, float32 x y z reflectance), proj_depth/groundtruth/image_02 (exact depth), and split "
            "lists under OUT/splits/synth_NNNN (for --set data.split=... and eval depth --split ...)."
        ),
    )
    parser.add_argument("--out", required=True, metavar="DIR", help="raw root to write")
    parser.add_argument("--frames", type=int, default=20, help="frames, at 10 Hz (default 20)")
    parser.add_argument("--size", default="416x128", metavar="WxH", help="image size (default 416x128)")
    parser.add_argument("--seed", type=int, default=0, help="world seed (default 0)")
    parser.add_argument("--sequence", default="00", help="which synthetic world/route of the seed (default 00)")
    parser.add_argument("--date", default="2000_01_01", help="date folder name, YYYY_MM_DD (default 2000_01_01)")
    parser.add_argument("--drive", type=int, default=1, help="drive number (default 1)")
    parser.add_argument("--azimuth-steps", type=int, default=2000,
                        help="lidar samples per beam and turn (default 2000: 0.18 deg, like the HDL-64E at 10 Hz)")
    parser.add_argument("--no-lidar", action="store_true", help="write no velodyne scans")
    parser.add_argument("--force", action="store_true",
                        help="write into --out even if it holds other files, or this drive already")
    parser.set_defaults(func=run)


def run(args) -> int:
    from undeepvo.config import parse_size
    from pathlib import Path

    from undeepvo.synth.raw_writer import drive_folder, write_raw_drive
    from undeepvo.utils.paths import check_absent, check_output_folder, only_entries
    from undeepvo.utils.progress import Progress

    # A raw root holds DATE folders and splits/; a drive already there may be real KITTI data.
    check_output_folder(args.out, "--out", ours=only_entries(r"\d{4}_\d{2}_\d{2}", "splits"), force=args.force,
                        force_flag="--force", what="a KITTI raw root (DATE folders, splits/)")
    check_absent(Path(args.out) / drive_folder(args.date, args.drive), "--out", force=args.force, force_flag="--force",
                 instead="choose another --drive or --date")

    with Progress(args.frames, "synth-raw", unit="frame") as bar:
        summary = write_raw_drive(args.out, frames=args.frames, size=parse_size(args.size, "--size"), seed=args.seed,
                                  sequence=args.sequence, date=args.date, drive=args.drive,
                                  azimuth_steps=args.azimuth_steps, lidar=not args.no_lidar,
                                  on_frame=lambda done, total: bar.update(done - bar.n))
    print(f"wrote {summary['frames']} frames of {summary['drive']} ({summary['size'][0]}x{summary['size'][1]}, "
          f"{summary['points_per_scan']:.0f} velodyne points a scan) to {summary['root']}; split lists in "
          f"{summary['split_dir']}")
    return 0
