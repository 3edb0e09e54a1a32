"""``juggler calibrate deadtime``: the robot's dead time and T_0 from step commands.

``register(calibrate_subparsers)`` is called by the ``calibrate`` command. Against the
simulated controller it runs live over UDP on 127.0.0.1 (``--batch``: on virtual time, no
sockets); against a real controller it needs ``--yes-move-the-robot``.
"""

from __future__ import annotations

import argparse
import sys

from app.arguments import write_json


def register(calibrate_subparsers: argparse._SubParsersAction) -> None:
    from app.arguments import add_settings_arguments

    p = calibrate_subparsers.add_parser(
        "deadtime", help="measure the robot's dead time and T_0 with step commands"
    )
    p.add_argument("--cycle-ms", type=int, choices=[12, 4], help="RSI cycle (default: settings)")
    p.add_argument("--steps", type=int, default=10, help="up/down step pairs (default 10)")
    p.add_argument(
        "--delta-z", type=float, metavar="M", help="stroke, m (default: controller.delta_z_m)"
    )
    p.add_argument("--json", metavar="PATH", help="write the result as JSON ('-' = stdout)")
    p.add_argument("--batch", action="store_true", help="simulated controller on virtual time")
    p.add_argument(
        "--yes-move-the-robot",
        action="store_true",
        help="required with a real controller: the racket will move up and down",
    )
    add_settings_arguments(p)
    p.set_defaults(handler=run)


def _summary(d: dict) -> str:
    return (
        f"dead time {d['dead_time_s'] * 1e3:.1f} ± {d['dead_time_std_s'] * 1e3:.1f} ms "
        f"(median {d['dead_time_median_s'] * 1e3:.1f}, "
        f"[{d['dead_time_min_s'] * 1e3:.1f}, {d['dead_time_max_s'] * 1e3:.1f}]), "
        f"T_0 {d['t0_s'] * 1e3:.1f} ± {d['t0_std_s'] * 1e3:.1f} ms "
        f"(median {d['t0_median_s'] * 1e3:.1f}), "
        f"peak {d['peak_speed_m_s']:.2f} m/s over {d['steps']} up-strokes of "
        f"{d['delta_z_m'] * 100:.1f} cm at {d['cycle_ms']} ms"
    )


def run(args: argparse.Namespace) -> int:
    import numpy as np
    from tqdm import tqdm

    from app.arguments import settings_from_args
    from hardware.rsi import RsiResponder, RsiResponderProcess, UdpTransport
    from hardware.rsi.experiment import run_deadtime_batch, run_deadtime_live
    from hardware.sim import SimKukaController

    settings = settings_from_args(args, {"robot.rsi.cycle_ms": args.cycle_ms})
    if args.steps < 1 or args.steps > 1000:
        print("juggler calibrate deadtime: --steps must be in 1..1000", file=sys.stderr)
        return 2
    delta_z = settings.controller.delta_z_m if args.delta_z is None else args.delta_z
    if not 0.005 <= delta_z <= 0.2:
        print("juggler calibrate deadtime: --delta-z must be in 0.005..0.2 m", file=sys.stderr)
        return 2
    real = settings.robot.controller != "sim"
    if real and not args.yes_move_the_robot:
        print(
            "juggler calibrate deadtime: this moves the real robot; clear the cell and pass "
            "--yes-move-the-robot",
            file=sys.stderr,
        )
        return 2
    if real and args.batch:
        print("juggler calibrate deadtime: --batch needs the simulated controller", file=sys.stderr)
        return 2
    out = sys.stderr if args.json == "-" else sys.stdout
    bar = tqdm(total=args.steps, desc="dead time", unit="step", file=sys.stderr, leave=False)

    def progress(done: int) -> None:
        bar.update(done - bar.n)

    try:
        if args.batch:
            rng = np.random.default_rng(settings.sim.seed)
            result, _ = run_deadtime_batch(settings, args.steps, delta_z, rng, progress)
        else:
            rsi = settings.robot.rsi
            # a real robot gets the responder process (it holds the cycle whatever this process
            # does); the simulated controller lives in this process, on any free port
            responder = (
                RsiResponderProcess(settings, UdpTransport(rsi.listen_host, rsi.listen_port))
                if real
                else RsiResponder(settings, UdpTransport(rsi.listen_host, 0))
            )
            controller = None
            try:
                responder.start()
                if not real:
                    controller = SimKukaController(
                        settings, np.random.default_rng(settings.sim.seed)
                    )
                    controller.start(responder.address)
                result = run_deadtime_live(
                    settings, responder, args.steps, delta_z, progress=progress
                )
            finally:
                if controller is not None:
                    controller.stop()
                responder.stop()
    except (TimeoutError, ValueError, OSError) as exc:
        bar.close()
        print(f"juggler calibrate deadtime: {exc}", file=sys.stderr)
        return 1
    bar.close()
    d = result.to_dict()
    print(_summary(d), file=out)
    if args.json:
        write_json(args.json, d)
    return 0
