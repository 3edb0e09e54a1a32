"""``juggler calibrate``: camera intrinsics, stereo extrinsics, the cameras' pose in the
robot frame, and a rendered calibration set from the simulated rig.

Each step reads the current calibration file (or, when there is none yet, the rig in the
settings), updates its part and writes the file back.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from app.arguments import write_json

from . import calibrate_deadtime

DEFAULT_FILE = Path("calibration.json")


def _board(text: str) -> tuple[int, int]:
    cols, sep, rows = text.lower().partition("x")
    try:
        pattern = (int(cols), int(rows))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--board {text!r}: expected COLSxROWS inner corners, e.g. 9x6"
        ) from None
    if not sep or min(pattern) < 3 or max(pattern) > 30:
        raise argparse.ArgumentTypeError(f"--board {text!r}: expected COLSxROWS with 3..30 each")
    return pattern


def _square(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--square {text!r}: expected metres, e.g. 0.025"
        ) from None
    if not 0.001 < v <= 0.5:
        raise argparse.ArgumentTypeError(f"--square {text!r}: expected 0.001 < square <= 0.5 m")
    return v


def register(sub: argparse._SubParsersAction) -> None:
    from app.arguments import add_settings_arguments

    p = sub.add_parser("calibrate", help="calibrate the cameras (intrinsics, stereo, robot frame)")
    calib_subparsers = p.add_subparsers(dest="step", required=True)

    def common(q: argparse.ArgumentParser, board: bool = True) -> None:
        if board:
            q.add_argument(
                "--board", type=_board, default=(9, 6), help="inner corners COLSxROWS (9x6)"
            )
            q.add_argument("--square", type=_square, default=0.025, help="square side, m (0.025)")
        q.add_argument(
            "--calibration",
            type=Path,
            metavar="FILE",
            help="calibration file to update (default: camera_rig.calibration_file, else calibration.json)",
        )
        q.add_argument("--json", metavar="PATH", help="write the result as JSON ('-' = stdout)")
        add_settings_arguments(q)

    q = calib_subparsers.add_parser(
        "intrinsics", help="one camera's intrinsics from chessboard images"
    )
    q.add_argument("--camera", required=True, help="camera name (left/right by default)")
    q.add_argument(
        "--images", nargs="+", required=True, metavar="PATH", help="image files or folders"
    )
    common(q)
    q.set_defaults(handler=run_intrinsics)

    q = calib_subparsers.add_parser(
        "stereo", help="both cameras and their relative pose from image pairs"
    )
    q.add_argument(
        "--left", nargs="+", required=True, metavar="PATH", help="left images (files or folder)"
    )
    q.add_argument(
        "--right", nargs="+", required=True, metavar="PATH", help="right images, same order"
    )
    common(q)
    q.set_defaults(handler=run_stereo)

    q = calib_subparsers.add_parser(
        "robot", help="the cameras' pose in the robot frame (ball on racket)"
    )
    q.add_argument(
        "--samples",
        required=True,
        type=Path,
        metavar="CSV",
        help="x_mm,y_mm,z_mm,a_deg,b_deg,c_deg,u_left,v_left,u_right,v_right per robot pose",
    )
    common(q, board=False)
    q.set_defaults(handler=run_robot)

    q = calib_subparsers.add_parser(
        "simulate", help="render a calibration set with the simulated cameras"
    )
    q.add_argument("--out", required=True, type=Path, metavar="DIR")
    q.add_argument("--views", type=int, default=12, help="chessboard pairs (12)")
    q.add_argument("--seed", type=int, default=0)
    q.add_argument("--board", type=_board, default=(9, 6))
    q.add_argument("--square", type=_square, default=0.08)
    q.add_argument("--json", metavar="PATH")
    add_settings_arguments(q)
    q.set_defaults(handler=run_simulate)

    calibrate_deadtime.register(calib_subparsers)


def _emit(args: argparse.Namespace, result: dict[str, Any], line: str) -> int:
    print(line, file=sys.stderr if args.json == "-" else sys.stdout)
    if args.json:
        write_json(args.json, result)
    return 0


def _guarded(step):
    """Calibration and file errors end the command with a message, not a traceback."""

    def run(args: argparse.Namespace) -> int:
        from app.calibration import CalibrationFileError
        from core.vision import CalibrationError

        try:
            return step(args)
        except (CalibrationFileError, CalibrationError) as exc:
            print(f"juggler calibrate {args.step}: {exc}", file=sys.stderr)
            return 2

    return run


def _target(args: argparse.Namespace, settings) -> Path:
    if args.calibration is not None:
        return args.calibration
    return settings.camera_rig.calibration_file or DEFAULT_FILE


@_guarded
def run_intrinsics(args: argparse.Namespace) -> int:
    from app import calibration as cal
    from app.arguments import settings_from_args

    settings = settings_from_args(args)
    target = _target(args, settings)
    calib = cal.current_calibration(settings, target)
    calib, summary = cal.calibrate_camera_images(
        calib, args.camera, cal.image_paths(args.images), args.board, args.square
    )
    summary["file"] = str(cal.save_calibration(target, calib))
    line = (
        f"calibrate intrinsics {args.camera}: fx {summary['fx']:.2f} fy {summary['fy']:.2f} "
        f"cx {summary['cx']:.2f} cy {summary['cy']:.2f} px, rms {summary['rms_px']:.3f} px over "
        f"{summary['views']} views ({len(summary['rejected'])} without a board) → {summary['file']}"
    )
    return _emit(args, summary, line)


@_guarded
def run_stereo(args: argparse.Namespace) -> int:
    from app import calibration as cal
    from app.arguments import settings_from_args

    settings = settings_from_args(args)
    target = _target(args, settings)
    calib = cal.current_calibration(settings, target)
    calib, summary = cal.calibrate_stereo_images(
        calib, cal.image_paths(args.left), cal.image_paths(args.right), args.board, args.square
    )
    summary["file"] = str(cal.save_calibration(target, calib))
    st = summary["stereo"]
    line = (
        f"calibrate stereo: baseline {1000 * st['baseline_m']:.2f} mm, rms {st['rms_px']:.3f} px over "
        f"{int(st['pairs'])} pairs ({len(summary['rejected'])} rejected) → {summary['file']}"
    )
    return _emit(args, summary, line)


@_guarded
def run_robot(args: argparse.Namespace) -> int:
    from app import calibration as cal
    from app.arguments import settings_from_args

    settings = settings_from_args(args)
    target = _target(args, settings)
    calib = cal.current_calibration(settings, target)
    samples = cal.load_robot_samples(args.samples)
    calib, summary = cal.calibrate_robot_samples(calib, samples, settings.ball.radius_m)
    summary["file"] = str(cal.save_calibration(target, calib))
    r = summary["robot"]
    line = (
        f"calibrate robot: cameras placed from {int(r['samples'])} ball-on-racket samples, "
        f"rms {1000 * r['rms_m']:.2f} mm → {summary['file']}"
    )
    return _emit(args, summary, line)


@_guarded
def run_simulate(args: argparse.Namespace) -> int:
    from app import calibration as cal
    from app.arguments import settings_from_args

    settings = settings_from_args(args)
    summary = cal.render_calibration_set(
        settings, args.out, args.views, args.seed, args.board, args.square
    )
    summary["out"] = str(args.out)
    line = (
        f"calibrate simulate: {summary['views']} chessboard pairs ({args.board[0]}x{args.board[1]}, "
        f"{args.square} m) and {summary['robot_samples']} robot samples in {args.out}"
    )
    return _emit(args, summary, line)
