"""``juggler bench``: speed and accuracy benchmarks, one section each (ratios in one run)."""

from __future__ import annotations

import argparse
import sys

from app.arguments import add_settings_arguments, settings_from_args, write_json

# the sections, in order: modules of app.benchmarks with run(settings, quick) and summary(result)
SECTIONS = ["physics", "prediction", "vision", "rsi", "sim", "recorder", "live"]


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="run benchmarks and write their figures")
    p.add_argument(
        "--section",
        choices=SECTIONS,
        action="append",
        help="section to run (repeatable; default: all)",
    )
    p.add_argument("--quick", action="store_true", help="reduced sizes")
    p.add_argument("--json", metavar="PATH", help="write results as JSON ('-' = stdout)")
    add_settings_arguments(p)
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    # here, not at the top: a section's imports (Playwright, the interop peers) cost start-up
    from app.benchmarks import live, physics, prediction, recorder, rsi, sim, vision

    modules = {
        "physics": physics,
        "prediction": prediction,
        "vision": vision,
        "rsi": rsi,
        "sim": sim,
        "recorder": recorder,
        "live": live,
    }
    settings = settings_from_args(args)
    results: dict[str, dict] = {}
    for name in args.section or SECTIONS:
        mod = modules[name]
        results[name] = mod.run(settings, quick=args.quick)
        print(mod.summary(results[name]), file=sys.stderr if args.json == "-" else sys.stdout)
    if args.json:
        write_json(args.json, results)
    return 0
