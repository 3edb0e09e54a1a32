"""The HTTP server: REST API (documented at ``/docs`` and ``/redoc``), telemetry WebSocket,
the dashboard page.

``create_app(runtime)`` wires the routers behind ``app.guard.Guard`` (Host, Origin, token and
body size, checked before any body is read); its lifespan starts the runtime, then the 3D view
and the telemetry hub, and stops them in reverse order, so after shutdown no thread or port
of the app is left. The page (package ``web``) and the API docs' Swagger UI and ReDoc bundle
(package ``fastapi_offline``) are served from the installed packages' files: nothing comes
from the internet, and an installed wheel serves them without the source tree.
"""

from __future__ import annotations

import copy
import inspect
import logging
import threading
import time
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from importlib import resources
from pathlib import Path
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse
from fastapi.staticfiles import StaticFiles

from .api import (
    CalibrationJobs,
    ErrorOut,
    Health,
    TelemetryHub,
    make_calibration_router,
    make_control_router,
    make_telemetry_router,
)
from .api.recordings import make_router as make_recordings_router
from .auth import BEARER_SCHEME, ApiToken, make_require_token, resolve_token
from .guard import ApiRules, Guard, HostPolicy
from .recording.store import RecordingStore
from .runtime import Runtime
from .runtime_process import RuntimeProcess
from .scene import Scene3D

log = logging.getLogger(__name__)


def package_files(package: str) -> Path:
    """The folder holding an installed package's files (the page, the docs bundle)."""
    root = resources.files(package)
    if not isinstance(root, Path) or not root.is_dir():
        raise RuntimeError(f"package {package!r} is not installed as files in a folder")
    return root


WEB_DIR = package_files("web")
DOCS_ASSETS_DIR = package_files("fastapi_offline") / "static"
DOCS_ASSETS_URL = "/docs-assets"
FAVICON = "/static/favicon.svg"


_DOCUMENTS: dict[tuple[object, ...], dict[str, Any]] = {}  # see _openapi
RECOVERY_RETRY_S = 30.0  # how often recordings waiting for free space are tried again


def recover_recordings(
    store: RecordingStore, stop: threading.Event, retry_s: float = RECOVERY_RETRY_S
) -> None:
    """Rescue recordings cut off by a crash or kill -9 (seconds per 100 MB: off the loop);
    those the full folder has no room for yet are tried again every ``retry_s`` until
    ``stop``."""
    while True:
        try:
            for report in store.recover_incomplete():
                log.warning("recovered recording: %s", report)
        except Exception:  # a damaged folder must not stop the server
            log.exception("recovering cut-off recordings failed")
            return
        if not store.waiting:
            return
        log.warning(
            "recordings: %d cut-off recording(s) wait for free space in %s; retrying every %g s",
            len(store.waiting),
            store.dir,
            retry_s,
        )
        if stop.wait(retry_s):
            return


def _openapi(app: FastAPI) -> dict[str, Any]:
    """The app's OpenAPI document. Generating it takes 0.3-0.9 s of CPU; apps built with the
    same texts and routes (path, methods, the endpoint's code and signature, models) have the
    same document, so a process that builds many (a test suite, in-process tools) makes it
    once. Each app gets its own copy."""
    from fastapi.routing import APIRoute

    routes = tuple(
        (
            r.path,
            tuple(sorted(r.methods)),
            r.unique_id,
            r.endpoint.__module__,
            r.endpoint.__qualname__,
            repr(inspect.signature(r.endpoint)),
            r.response_model,
            r.status_code,
            tuple(r.tags),
            repr(r.openapi_extra),
            len(r.dependencies),
        )
        for r in app.routes
        if isinstance(r, APIRoute) and r.include_in_schema
    )
    key = (app.title, app.version, app.summary, app.description, repr(app.router.responses), routes)
    if key not in _DOCUMENTS:
        _DOCUMENTS[key] = app.openapi()
    app.openapi_schema = copy.deepcopy(_DOCUMENTS[key])
    return app.openapi_schema


def create_app(
    runtime: Runtime | RuntimeProcess,
    on_started: Callable[[], None] | None = None,
    *,
    token: ApiToken | None = None,
    scene: bool = True,
) -> FastAPI:
    """The app for ``runtime``; ``token`` defaults to ``resolve_token(runtime.settings)``.

    ``scene=False`` leaves the 3D view off (API-only tests, headless scripting).
    """
    settings = runtime.settings
    token = token if token is not None else resolve_token(settings)
    require_token = make_require_token(token)
    hosts = HostPolicy.from_settings(settings.server)
    view = Scene3D(settings, runtime, hosts) if scene else None
    hub = TelemetryHub(runtime.state, settings.server.telemetry_hz)
    jobs = CalibrationJobs()
    store = RecordingStore(settings.recordings.dir)
    recovery_stop = threading.Event()
    recovery = threading.Thread(
        target=recover_recordings,
        args=(store, recovery_stop),
        name="recordings-recovery",
        daemon=True,
    )

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        recovery.start()
        runtime.start()
        try:
            if view is not None:
                view.start()
            hub.start()
            if on_started is not None:
                on_started()
            yield
        finally:
            hub.stop()
            if view is not None:
                view.stop()
            jobs.join()
            runtime.stop()
            recovery_stop.set()
            recovery.join()

    app = FastAPI(
        title="juggler",
        version="0.1.0",
        summary="Ping-pong ball catching and juggling with a KUKA arm: operator API.",
        description=(
            "State-changing endpoints need `Authorization: Bearer <token>`: the token is in "
            "`~/.config/juggler/token` on the machine running `juggler serve` (or the file "
            "`server.token_file` names), unless given with `--token-file` / `JUGGLER_TOKEN`; "
            "`GET /api/auth/check` tells whether a token is right. `POST /api/estop` needs no "
            "token but must be sent as JSON (`Content-Type: application/json`, so other web "
            "sites cannot send it). Telemetry: `WS /ws/telemetry?token=…`. Every request must "
            "name this server in `Host` (and `Origin`, when sent): 400 / 403 otherwise. Bodies "
            f"are limited to {settings.server.max_body_bytes} bytes unless a route says "
            "otherwise (`x-max-body-bytes`): 413 before the body is read."
        ),
        lifespan=lifespan,
        responses=GUARD_RESPONSES,
        docs_url=None,  # served from the packaged bundle below, not FastAPI's CDN pages
        redoc_url=None,
    )
    app.exception_handler(RequestValidationError)(_validation_error)
    app.state.runtime = runtime
    app.state.scene = view
    app.state.telemetry = hub
    started = time.monotonic()

    @app.get("/api/health", response_model=Health, tags=["control"])
    def health() -> Health:
        return Health(
            status="ok",
            uptime_s=time.monotonic() - started,
            rig=settings.rig,
            simulated=settings.simulated,
            viser_port=None if view is None else view.port,
        )

    app.include_router(make_control_router(runtime, require_token))
    app.include_router(make_calibration_router(runtime, require_token, jobs))
    app.include_router(make_telemetry_router(hub, token))
    app.include_router(make_recordings_router(store, require_token))

    @app.get("/", include_in_schema=False)
    def index() -> FileResponse:
        viser_port = None if view is None else view.port
        headers = {
            "Cache-Control": "no-store",
            "Content-Security-Policy": page_policy(hosts, viser_port),
        }
        return FileResponse(WEB_DIR / "index.html", headers=headers)

    @app.get("/favicon.ico", include_in_schema=False)
    def favicon() -> FileResponse:
        return FileResponse(WEB_DIR / "favicon.svg", media_type="image/svg+xml")

    # StaticFiles refuses paths that resolve outside its folder (no ../ escapes).
    app.mount("/static", StaticFiles(directory=WEB_DIR), name="static")
    _add_docs(app)
    # built now, with every route in place: generating the document takes 0.1-0.3 s of CPU,
    # which the first request must not take from the real-time threads
    rules = ApiRules(_openapi(app), BEARER_SCHEME, settings.server.max_body_bytes)
    app.add_middleware(Guard, hosts=hosts, token=token, rules=rules)
    return app


# What ``app.guard.Guard`` (and the body parser) may answer on any operation.
GUARD_RESPONSES: dict[int | str, dict[str, Any]] = {
    400: {"model": ErrorOut, "description": "malformed: Host not ours, body not parsable"},
    403: {"model": ErrorOut, "description": "sent from another web site (Origin)"},
    413: {"model": ErrorOut, "description": "body larger than the operation's limit"},
}


# The docs pages' policy: everything from this server only. Both pages start their bundle
# with an inline script or style; ReDoc's sidebar would fetch its maker's logo from a CDN.
DOCS_POLICY = "; ".join(
    [
        "default-src 'self'",
        "script-src 'self' 'unsafe-inline'",
        "style-src 'self' 'unsafe-inline'",
        "img-src 'self' data:",
        "font-src 'self' data:",
        "worker-src 'self' blob:",
        "connect-src 'self'",
        "base-uri 'none'",
        "frame-ancestors 'none'",
    ]
)


def _add_docs(app: FastAPI) -> None:
    """Swagger UI at ``/docs`` and ReDoc at ``/redoc``, FastAPI's own pages but with the
    scripts and styles from the packaged bundle (FastAPI's defaults load them from a CDN,
    so the pages stay blank offline), without Google Fonts, and a policy that keeps every
    request on this server."""
    app.mount(DOCS_ASSETS_URL, StaticFiles(directory=DOCS_ASSETS_DIR), name="docs-assets")
    openapi_url = app.openapi_url or "/openapi.json"

    def local(page: HTMLResponse) -> HTMLResponse:
        page.headers["Content-Security-Policy"] = DOCS_POLICY
        return page

    @app.get("/docs", include_in_schema=False)
    def swagger_ui() -> HTMLResponse:
        return local(
            get_swagger_ui_html(
                openapi_url=openapi_url,
                title=f"{app.title} API — Swagger UI",
                swagger_js_url=f"{DOCS_ASSETS_URL}/swagger-ui-bundle.js",
                swagger_css_url=f"{DOCS_ASSETS_URL}/swagger-ui.css",
                swagger_favicon_url=FAVICON,
            )
        )

    @app.get("/redoc", include_in_schema=False)
    def redoc() -> HTMLResponse:
        return local(
            get_redoc_html(
                openapi_url=openapi_url,
                title=f"{app.title} API — ReDoc",
                redoc_js_url=f"{DOCS_ASSETS_URL}/redoc.standalone.js",
                redoc_favicon_url=FAVICON,
                with_google_fonts=False,
            )
        )


def page_policy(hosts: HostPolicy, viser_port: int | None) -> str:
    """The page's Content-Security-Policy: only its own files, its own API and WebSocket,
    and the 3D view's port in the frame — nothing from the internet, no framing of the page.
    The frame's origins come from the settings (``HostPolicy``), never from the request."""
    frame = " ".join(hosts.origins(viser_port)) if viser_port else "'none'"
    return "; ".join(
        [
            "default-src 'self'",
            "img-src 'self' data:",
            "connect-src 'self'",
            f"frame-src {frame}",
            "form-action 'self'",
            "base-uri 'none'",
            "frame-ancestors 'none'",
        ]
    )


async def _validation_error(request: Request, exc: Exception) -> JSONResponse:
    """422 with ``detail: [{loc, msg, type}]`` — without echoing the input, which may hold
    values JSON cannot carry (NaN, inf) and would turn a client's mistake into a 500."""
    errors = exc.errors() if isinstance(exc, RequestValidationError) else []
    detail = [{"loc": list(e["loc"]), "msg": e["msg"], "type": e["type"]} for e in errors]
    return JSONResponse(status_code=422, content={"detail": detail})
