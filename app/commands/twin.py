"""``juggler twin``: the simulated rig as external hardware (a KUKA controller over RSI/UDP and
two network cameras) for ``juggler serve`` on the real rig; see :mod:`app.twin`."""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    from app.arguments import add_settings_arguments

    p = sub.add_parser(
        "twin",
        help="run the simulated rig as external hardware for `juggler serve` (real-rig path)",
        description="Runs the simulated world, its KUKA controller (RSI over UDP, as a KR C4 "
        "sends it) and its two cameras (MJPEG over HTTP) as a separate process. Start it, "
        "then `juggler serve --config FILE` with the file it writes.",
    )
    p.add_argument(
        "--write-config",
        metavar="FILE",
        required=True,
        help="write the settings `juggler serve --config` needs to reach the twin",
    )
    p.add_argument("--throws", type=int, default=0, help="balls to throw (default 0: none)")
    p.add_argument("--interval", type=float, default=10.0, help="seconds between throws")
    p.add_argument(
        "--settle", type=float, default=5.0, help="first throw this long after the link is up"
    )
    p.add_argument(
        "--bounces", type=int, default=10, help="catch the ball by hand after this many bounces"
    )
    p.add_argument("--report", metavar="FILE", help="what really happened, as JSON, at exit")
    p.add_argument(
        "--keep-running",
        action="store_true",
        help="stay up after the last throw until SIGTERM (for fault experiments)",
    )
    p.add_argument(
        "--rsi-port", type=int, default=0, help="the PC's RSI port (default: a free one)"
    )
    p.add_argument(
        "--camera-port", type=int, default=0, help="the cameras' HTTP port (default: free)"
    )
    p.add_argument(
        "--realtime",
        type=int,
        default=30,
        metavar="PRIORITY",
        help="SCHED_FIFO priority of the twin, above the PC's runtime and responder: the "
        "robot controller and the cameras it stands for do not share the PC's CPU "
        "(default 30, confined to the last CPU when there are several; 0: neither)",
    )
    add_settings_arguments(p)
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from app.arguments import settings_from_args
    from app.twin import Twin, free_udp_port

    for name, value, lo, hi in (
        ("--throws", args.throws, 0, 100000),
        ("--interval", args.interval, 1.0, 3600.0),
        ("--settle", args.settle, 0.0, 3600.0),
        ("--bounces", args.bounces, 1, 100000),
        ("--rsi-port", args.rsi_port, 0, 65535),
        ("--camera-port", args.camera_port, 0, 65535),
        ("--realtime", args.realtime, 0, 98),
    ):
        if not lo <= value <= hi:
            print(f"juggler twin: {name} must be in [{lo}, {hi}], got {value}", file=sys.stderr)
            return 2
    settings = settings_from_args(args)
    # the twin's controller thread must answer its cycle while the world, the renderers and
    # the encoders share the interpreter: hand the GIL over every 0.5 ms, not every 5 ms (a
    # KR C4 runs on its own real-time OS)
    sys.setswitchinterval(5e-4)
    if args.realtime:  # before any thread starts: they inherit it
        from hardware.rsi import raise_priority

        scheduling = raise_priority(args.realtime)
        cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
        if len(cpus) > 1:
            # the hardware's own CPU: the last one, so that at its priority the twin cannot
            # take the CPU the PC's runtime needs (a real controller and cameras never do)
            os.sched_setaffinity(0, {cpus[-1]})
            scheduling += f" on CPU {cpus[-1]}"
        print(f"juggler twin: scheduling {scheduling}", flush=True)
    if not settings.simulated:
        print(
            "juggler twin: the twin runs the simulated rig; leave robot.controller and "
            "camera_rig.source at 'sim'",
            file=sys.stderr,
        )
        return 2
    try:
        twin = Twin(
            settings,
            rsi_port=args.rsi_port or free_udp_port(),
            stream_port=args.camera_port,
            throws=args.throws,
            interval_s=args.interval,
            settle_s=args.settle,
            bounces=args.bounces,
        )
    except OSError as exc:
        print(f"juggler twin: cannot open the cameras' port: {exc.strerror}", file=sys.stderr)
        return 2
    config = Path(args.write_config)
    try:
        twin.write_config(config)
    except OSError as exc:
        print(f"juggler twin: cannot write {config}: {exc.strerror}", file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    twin.start()
    host, port = twin.cameras.address
    print(
        f"juggler twin: cameras at http://{host}:{port}/left.mjpg and /right.mjpg, RSI to "
        f"127.0.0.1:{twin.rsi_port}; settings for `juggler serve --config {config}` written",
        flush=True,
    )
    try:
        while not stop.is_set():
            if args.throws and not args.keep_running and twin.wait(0.2):
                break
            stop.wait(0.2)
    finally:
        twin.stop()
        if args.report:
            twin.write_report(Path(args.report))
    r = twin.report
    print(
        f"juggler twin: {r.throws} throws, {r.caught} caught, {r.juggled} juggled to "
        f"{r.bounces_target} bounces; RSI {r.rsi.get('cycles', 0)} cycles, "
        f"{r.rsi.get('late_replies', 0)} late, {r.rsi.get('stops', 0)} stops",
        flush=True,
    )
    return 0
