"""`seedloc camera-calibrate`: a camera's intrinsics from a ChArUco board (drivers/camera/calibrate.py)."""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

from seedloc.drivers.base import DeviceConfigError
from seedloc.drivers.camera.calibrate import (
    BoardFinder,
    BoardSpec,
    calibrate,
    coverage_picture,
    views_from_camera,
    views_from_folder,
)

log = logging.getLogger(__name__)


def add_calibrate_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "source",
        help="a folder of board images, or a camera URL (camera+v4l2:///dev/video0?width=1280&height=720, "
        "camera+file:///path/video.avi)",
    )
    parser.add_argument(
        "--out",
        default="camera.yaml",
        help="OpenCV YAML to write (default camera.yaml); "
        "also writes <stem>.camera_info.yaml (ROS) and <stem>.coverage.png",
    )
    parser.add_argument("--board", default="9x6", help="squares across x down (default 9x6)")
    parser.add_argument(
        "--square-mm", type=float, default=25.0, help="chessboard square side, mm (default 25)"
    )
    parser.add_argument("--marker-mm", type=float, default=18.0, help="ArUco marker side, mm (default 18)")
    parser.add_argument("--dict", default="DICT_5X5_100", help="ArUco dictionary (default DICT_5X5_100)")
    parser.add_argument("--legacy", action="store_true", help="board made with OpenCV < 4.6 or calib.io")
    parser.add_argument("--min-corners", type=int, default=8, help="corners a view needs (default 8)")
    parser.add_argument("--views", type=int, default=30, help="live: views to collect (default 30)")
    parser.add_argument("--seconds", type=float, default=120.0, help="live: give up after (default 120 s)")
    parser.add_argument("--rational", action="store_true", help="8-coefficient rational distortion model")
    parser.add_argument("--name", default=None, help="camera name stored in the files")


def run_calibrate(args: argparse.Namespace) -> int:
    try:
        nx, ny = (int(v) for v in str(args.board).lower().split("x"))
    except ValueError:
        raise DeviceConfigError(f"--board must look like 9x6, got {args.board!r}") from None
    spec = BoardSpec(nx, ny, args.square_mm, args.marker_mm, args.dict.upper(), args.legacy)
    finder = BoardFinder(spec)
    src = str(args.source)
    if "://" in src:
        views, size = views_from_camera(src, finder, args.min_corners, args.views, args.seconds)
    else:
        folder = Path(src)
        if not folder.is_dir():
            raise DeviceConfigError(f"{src}: not a folder of images or a camera URL")
        views, size = views_from_folder(folder, finder, args.min_corners)
    out = Path(args.out)
    name = args.name or out.stem
    result = calibrate(views, size, args.rational, name)
    extra: dict[str, float | str] = {
        "avg_reprojection_error": result.rms_px,
        "n_views": float(len(views)),
        "coverage": result.coverage,
        "calibration_time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    result.camera.save_opencv(out, extra)
    ros = out.with_name(out.stem + ".camera_info.yaml")
    result.camera.save_ros(ros)
    picture = out.with_name(out.stem + ".coverage.png")
    coverage_picture(result, picture)
    k = result.camera.K
    std = result.std_intrinsics
    worst = sorted(zip(result.per_view_rms_px, (v.name for v in views), strict=True), reverse=True)[:3]
    report = {
        "views": len(views),
        "image_size": list(size),
        "rms_px": round(result.rms_px, 4),
        "fx_fy_cx_cy": [
            round(float(k[0, 0]), 3),
            round(float(k[1, 1]), 3),
            round(float(k[0, 2]), 3),
            round(float(k[1, 2]), 3),
        ],
        "std_fx_fy_cx_cy": [round(float(x), 3) for x in std[:4]],
        "distortion": [round(float(x), 6) for x in result.camera.dist],
        "coverage": round(result.coverage, 3),
        "worst_views": [{"view": n, "rms_px": round(float(e), 4)} for e, n in worst],
        "wrote": [str(out), str(ros), str(picture)],
    }
    print(json.dumps(report))
    if result.coverage < 0.6:
        log.warning(
            "board seen in only %.0f%% of the image: the model is unreliable near the edges",
            100 * result.coverage,
        )
    return 0
