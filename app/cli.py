"""The ``juggler`` command. Each subcommand lives in its own module under ``app.commands``
with ``register(subparsers)``; a command's heavy imports wait inside its handler, so
``juggler --help`` stays quick."""

from __future__ import annotations

import argparse
import logging
import sys

from .commands import bench, calibrate, evaluate, export, predict, replay, serve, tune, twin
from .config import LOG_FORMAT, SettingsError

COMMANDS = [serve, twin, bench, evaluate, tune, predict, replay, export, calibrate]  # --help order


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="juggler", description="Ping-pong ball catching and juggling with a KUKA arm."
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True)
    for command in COMMANDS:
        command.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format=LOG_FORMAT,
    )
    try:
        return int(args.handler(args) or 0)
    except SettingsError as exc:
        print(f"juggler: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
