"""Loading settings: defaults ← TOML file ← ``JUGGLER_*`` environment ← command line.

Every error names the field, the value and the allowed range, and is raised as
``SettingsError`` before anything starts.
"""

from __future__ import annotations

import json
import os
import tomllib
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from core.errors import LocatedError
from core.settings import Settings

LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"  # every juggler process's
ENV_PREFIX = "JUGGLER_"
# Short aliases for the variables operators use most; everything else is
# JUGGLER_<SECTION>__<FIELD>[__<FIELD>...], e.g. JUGGLER_ROBOT__RSI__CYCLE_MS=4.
ENV_ALIASES = {
    "JUGGLER_TOKEN": "server.token",
    "JUGGLER_RECORDINGS_DIR": "recordings.dir",
    "JUGGLER_HOST": "server.host",
    "JUGGLER_PORT": "server.port",
    "JUGGLER_VISER_PORT": "server.viser_port",
}


class SettingsError(LocatedError, ValueError):
    """A settings file, variable or flag that cannot be used: ``where: problem``, ``where`` the
    file, ``environment``, ``command line`` or ``--set``; the settings' own checks give
    ``invalid settings:`` and a line for each field (``invalid``)."""

    @classmethod
    def invalid(cls, fields: list[str]) -> SettingsError:
        """One line per field that failed: ``name: why, got value (from where)``."""
        return cls("invalid settings", "".join(f"\n  {line}" for line in fields))


def _parse_value(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def _set_path(tree: dict[str, Any], dotted: str, value: Any, origin: str) -> None:
    keys = [k for k in dotted.split(".") if k]
    if not keys:
        raise SettingsError(origin, "empty setting name")
    node = tree
    for key in keys[:-1]:
        child = node.setdefault(key, {})
        if not isinstance(child, dict):
            raise SettingsError(origin, f"{dotted}: '{key}' is a value, not a section")
        node = child
    node[keys[-1]] = value


def _field_problems(err: ValidationError, sources: Mapping[str, str]) -> list[str]:
    lines = []
    for e in err.errors():
        parts = [str(p) for p in e["loc"]]
        field = ".".join(parts)
        # a tuple's item (controller.target_m.0) comes from where the tuple was set
        named = (".".join(parts[:n]) for n in range(len(parts), 0, -1))
        origin = next((sources[k] for k in named if k in sources), "")
        where = f" (from {origin})" if origin else ""
        got = e.get("input")
        shown = "" if isinstance(got, dict) else f", got {got!r}"
        msg = e["msg"].removeprefix("Value error, ")
        lines.append(f"{field}: {msg}{shown}{where}" if field else msg)
    return lines


def env_overrides(environ: Mapping[str, str]) -> dict[str, str]:
    """``JUGGLER_*`` variables as dotted setting names → raw values."""
    out: dict[str, str] = {}
    for name, value in environ.items():
        if not name.startswith(ENV_PREFIX):
            continue
        if name in ENV_ALIASES:
            out[ENV_ALIASES[name]] = value
        elif "__" in name:
            out[name[len(ENV_PREFIX) :].lower().replace("__", ".")] = value
    return out


def parse_assignments(items: Iterable[str]) -> dict[str, str]:
    """``["robot.rsi.cycle_ms=4", ...]`` (the ``--set`` flag) → dict."""
    out = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name.strip():
            raise SettingsError(f"--set {item!r}", "expected NAME=VALUE, e.g. robot.rsi.cycle_ms=4")
        out[name.strip()] = value
    return out


def load_settings(
    config_file: str | Path | None = None,
    overrides: Mapping[str, Any] | None = None,
    environ: Mapping[str, str] | None = None,
) -> Settings:
    """Build the settings; later sources win: file, environment, ``overrides`` (CLI)."""
    tree: dict[str, Any] = {}
    sources: dict[str, str] = {}
    if config_file is not None:
        path = Path(config_file)
        try:
            tree = tomllib.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise SettingsError(f"config file {path}", "not found") from None
        except tomllib.TOMLDecodeError as exc:
            raise SettingsError(f"config file {path}", f"not valid TOML: {exc}") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise SettingsError(f"config file {path}", f"cannot be read: {exc}") from None
    env = os.environ if environ is None else environ
    for dotted, raw in env_overrides(env).items():
        _set_path(tree, dotted, _parse_value(raw), "environment")
        sources[dotted] = "environment"
    for dotted, value in (overrides or {}).items():
        value = _parse_value(value) if isinstance(value, str) else value
        _set_path(tree, dotted, value, "command line")
        sources[dotted] = "command line"
    try:
        return Settings.model_validate(tree)
    except ValidationError as exc:
        raise SettingsError.invalid(_field_problems(exc, sources)) from None
