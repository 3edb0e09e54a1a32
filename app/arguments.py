"""What every ``juggler`` command shares: the ``--config``/``--set`` arguments, the settings
they give, and the ``--json PATH`` output."""

from __future__ import annotations

import argparse
import json

from core.settings import Settings

from .config import load_settings, parse_assignments


def add_settings_arguments(p: argparse.ArgumentParser) -> None:
    """``--config FILE`` and ``--set NAME=VALUE`` for every command that uses the settings."""
    p.add_argument("--config", metavar="FILE", help="settings file (TOML)")
    p.add_argument(
        "--set",
        metavar="NAME=VALUE",
        action="append",
        default=[],
        help="override one setting, e.g. --set robot.rsi.cycle_ms=4 (repeatable)",
    )


def settings_from_args(
    args: argparse.Namespace, extra: dict[str, object] | None = None
) -> Settings:
    """The settings ``--config`` and ``--set`` name, then ``extra`` (its None values skipped)."""
    overrides: dict[str, object] = dict(parse_assignments(getattr(args, "set", []) or []))
    overrides.update({k: v for k, v in (extra or {}).items() if v is not None})
    return load_settings(getattr(args, "config", None), overrides)


def write_json(path: str, data: object) -> None:
    """The ``--json PATH`` contract of every command: ``-`` is standard output."""
    text = json.dumps(data, indent=2)
    if path == "-":
        print(text)
    else:
        with open(path, "w", encoding="utf-8") as fh:
            fh.write(text + "\n")
