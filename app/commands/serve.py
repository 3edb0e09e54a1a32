"""``juggler serve``: the dashboard, REST API and 3D view on the configured rig.

The API token comes in, best first, from ``--token-file FILE`` (mode 0600), from the
environment (``JUGGLER_TOKEN``, readable only by the same user in ``/proc``), or from the token
file generated at the first start; ``--token`` works too but puts the token in the command
line, which every user of the machine can read with ``ps``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

TOKEN_FLAG_WARNING = (
    "juggler: warning: --token is visible to every user of this machine (ps, /proc/PID/cmdline);"
    " use --token-file FILE or the JUGGLER_TOKEN environment variable instead"
)


def register(sub: argparse._SubParsersAction) -> None:
    from app.arguments import add_settings_arguments

    p = sub.add_parser("serve", help="start the dashboard, API and 3D view")
    p.add_argument("--host", help="bind address (default 127.0.0.1)")
    p.add_argument("--port", type=int, help="HTTP port (default 8000)")
    p.add_argument("--viser-port", type=int, help="3D view port (default 8080)")
    p.add_argument(
        "--auto-throw",
        action="store_true",
        default=None,
        help="simulated rig: throw a random ball every sim.throw_interval_s (default off)",
    )
    p.add_argument(
        "--token-file",
        type=Path,
        metavar="FILE",
        help="read the API token from FILE (owner-only, mode 0600); also counts as the explicit "
        "token a bind beyond loopback needs",
    )
    p.add_argument(
        "--token",
        help="API bearer token; visible to other users in ps: prefer --token-file or "
        "JUGGLER_TOKEN (default: generated once and stored in server.token_file)",
    )
    p.add_argument(
        "--allow-host",
        action="append",
        metavar="NAME",
        help="a host name browsers use to reach this server, besides the bind address "
        "(repeatable; server.allowed_hosts)",
    )
    add_settings_arguments(p)
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    import uvicorn
    from pydantic import SecretStr

    from app.arguments import settings_from_args
    from app.auth import AuthError, check_bind, read_token_file, resolve_token
    from app.devices import DeviceError
    from app.runtime import Runtime
    from app.runtime_process import RuntimeProcess
    from app.server import create_app

    if args.token is not None and args.token_file is not None:
        print("juggler: give either --token or --token-file, not both", file=sys.stderr)
        return 2
    if args.token is not None:
        print(TOKEN_FLAG_WARNING, file=sys.stderr, flush=True)
    settings = settings_from_args(
        args,
        {
            "server.host": args.host,
            "server.port": args.port,
            "server.viser_port": args.viser_port,
            # as given: not parsed as JSON like other flag values (a token may look like a number)
            "server.token": None if args.token is None else SecretStr(args.token),
            "server.token_file": args.token_file,
            "server.allowed_hosts": args.allow_host,
            "sim.auto_throw": args.auto_throw,
        },
    )
    s = settings.server
    try:
        # flags over the environment: --token-file wins over JUGGLER_TOKEN
        check_bind(s.host, explicit_token=s.token is not None or args.token_file is not None)
        token = (
            read_token_file(s.token_file)
            if args.token_file is not None
            else resolve_token(settings)
        )
    except AuthError as exc:
        print(f"juggler: {exc}", file=sys.stderr)
        return 2
    if token.source == "generated":
        # printed once: later starts read it from the file
        print(
            f"juggler: new API token {token.value} (saved to {token.path}, mode 0600)", flush=True
        )
    elif token.source == "file":
        print(f"juggler: API token from {token.path}", flush=True)
    if s.host.strip("[]") in ("0.0.0.0", "::") and not s.allowed_hosts:
        print(
            "juggler: note: bound to every interface, but browsers elsewhere are answered only "
            "under a name in server.allowed_hosts (--allow-host NAME); none is set",
            flush=True,
        )
    try:
        runtime = RuntimeProcess(settings) if s.runtime == "process" else Runtime(settings)
        # the devices start before the server: a missing camera or a taken RSI port is one
        # line naming the setting, and the RSI port listens before anything reports ready
        runtime.start()
    except DeviceError as exc:
        print(f"juggler: {exc}", file=sys.stderr)
        return 2
    rsi = runtime.rsi_address
    where = "its own process" if s.runtime == "process" else "a thread of the server"
    print(
        f"juggler: {settings.rig} rig; RSI listening on {rsi[0]}:{rsi[1]} (UDP); the loop runs "
        f"in {where}",
        flush=True,
    )

    def announce() -> None:  # called from the lifespan, once the 3D view has its port
        view = app.state.scene
        print(
            f"juggler: dashboard at http://{s.host}:{s.port}/  "
            f"(3D view at http://{s.host}:{view.port if view else '-'}/, API docs at /docs)",
            flush=True,
        )

    app = create_app(runtime, on_started=announce, token=token)
    config = uvicorn.Config(app, host=s.host, port=s.port, log_level="warning")
    try:
        uvicorn.Server(config).run()  # handles SIGINT/SIGTERM; lifespan stops the runtime
    finally:
        runtime.stop()  # idempotent: also when uvicorn never started (HTTP port taken)
    return 0
