"""The network boundary of both ports: who may reach the server, and how much they may send.

* ``HostPolicy`` — the names a browser may use for this server (the defence against DNS
  rebinding): for a loopback bind ``127.0.0.1``, ``localhost`` and ``[::1]``; for any other bind
  the bound address; plus ``server.allowed_hosts``. An ``Origin``, when a request carries one,
  must be one of those names *on the port contacted* (same origin), so neither another web site
  nor another local service can drive the API or open a WebSocket through the user's browser.
* ``Guard`` — a pure ASGI middleware in front of the FastAPI app. In this order, before the app
  reads one byte of the body: Host, Origin, the method (405 with every documented method in
  ``Allow``), the bearer token (for the operations the OpenAPI document marks with it), then
  ``Content-Length`` against the operation's limit (413). A chunked body is counted as it streams
  and cut at the same limit (413). Refusals close the connection, so an unread body is never
  drained either.
* ``guarded_viser_server`` — the same Host and Origin checks on the 3D view's port. viser is not
  ASGI: it serves its page and its websocket with ``websockets.asyncio.server.serve``, passing
  its own HTTP server as ``process_request``, from inside ``ViserServer.__init__``. While the
  ``ViserServer`` is built, that one call is wrapped so the checks run ahead of viser's handler
  on every HTTP request and websocket handshake; if viser ever builds its server another way,
  the wrap is not reached and the 3D view refuses to start (fail closed).
"""

from __future__ import annotations

import http
import inspect
import json
import re
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any
from urllib.parse import urlsplit

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from core.errors import JugglerError
from core.settings import ServerSettings

from .auth import ApiToken, is_loopback

LOOPBACK_NAMES = ("127.0.0.1", "localhost", "::1")
WILDCARD_BINDS = frozenset({"0.0.0.0", "::"})
# openapi_extra key of a route whose body may be larger than ``server.max_body_bytes``
# (documented in the schema, read by the Guard).
BODY_LIMIT_KEY = "x-max-body-bytes"
_DEFAULT_PORTS = {"http": 80, "https": 443}


def _normal(name: str) -> str:
    return name.strip().lower().rstrip(".").removeprefix("[").removesuffix("]")


def host_of(header: str) -> str | None:
    """The host name of a ``Host`` header (``name``, ``name:port``, ``[v6]:port``), or None
    when it is malformed."""
    h = header.strip()
    if h.startswith("["):
        end = h.find("]")
        if end < 0:
            return None
        name, rest = h[1:end], h[end + 1 :]
        if rest and not (rest.startswith(":") and rest[1:].isdigit()):
            return None
    else:
        name, sep, port = h.partition(":")
        if sep and not port.isdigit():
            return None  # also an unbracketed IPv6 address
    name = _normal(name)
    return name or None


@dataclass(frozen=True)
class HostPolicy:
    """The host names (lower case, IPv6 without brackets) this server answers to."""

    names: frozenset[str]

    @classmethod
    def from_settings(cls, server: ServerSettings) -> HostPolicy:
        bind = _normal(server.host)
        names = {_normal(n) for n in server.allowed_hosts}
        if bind in WILDCARD_BINDS or is_loopback(bind):
            names.update(LOOPBACK_NAMES)  # a wildcard bind includes this machine's loopback
        if bind not in WILDCARD_BINDS:
            names.add(bind)
        return cls(frozenset(names))

    def host_allowed(self, values: Sequence[str]) -> bool:
        """Exactly one ``Host`` header, naming one of ours."""
        return len(values) == 1 and host_of(values[0]) in self.names

    def origin_allowed(self, values: Sequence[str], scheme: str, port: int | None) -> bool:
        """No ``Origin`` (not a browser, or a same-origin GET), or ours: one of our names,
        on the ``scheme`` and ``port`` the request came in by."""
        if not values:
            return True
        if len(values) > 1 or port is None:
            return False
        try:
            u = urlsplit(values[0].strip())
            origin_port = u.port or _DEFAULT_PORTS.get(u.scheme)
        except ValueError:
            return False
        return (
            u.scheme == scheme
            and not (u.path or u.query or u.fragment or u.username or u.password)
            and u.hostname in self.names
            and origin_port == port
        )

    def origins(self, port: int, scheme: str = "http") -> list[str]:
        """Our origins on ``port`` as Content-Security-Policy sources (the page's
        ``frame-src``). CSP has no syntax for IPv6 literals, so those are left out: under
        ``[::1]`` the page works, its embedded 3D view does not (use localhost)."""
        return [f"{scheme}://{n}:{port}" for n in sorted(self.names) if ":" not in n]


def _header(scope: Scope, name: bytes) -> list[str]:
    return [v.decode("latin-1") for k, v in scope["headers"] if k.lower() == name]


def _bearer(scope: Scope) -> str | None:
    values = _header(scope, b"authorization")
    if len(values) != 1:
        return None
    scheme, _, credentials = values[0].strip().partition(" ")
    return credentials.strip() if scheme.lower() == "bearer" else None


@dataclass(frozen=True)
class RouteRule:
    token: bool  # the bearer token is needed
    limit: int  # largest body, bytes


class _BodyTooLarge(JugglerError):
    pass


async def _refuse(
    send: Send, status: int, detail: str, headers: dict[str, str] | None = None
) -> None:
    """A JSON ``{"detail": …}`` answer that also closes the connection (an unread body is
    then not drained)."""
    body = json.dumps({"detail": detail}).encode()
    raw = [
        (b"content-type", b"application/json"),
        (b"content-length", str(len(body)).encode()),
        (b"connection", b"close"),
    ] + [(k.lower().encode(), v.encode()) for k, v in (headers or {}).items()]
    await send({"type": "http.response.start", "status": status, "headers": raw})
    await send({"type": "http.response.body", "body": body})


def _template(path: str) -> re.Pattern[str]:
    """An OpenAPI path (``/api/recordings/{recording_id}``) as a regular expression."""
    parts = re.split(r"(\{[^}]+\})", path)
    return re.compile(
        "".join(
            ("[^/]+" if ":" not in p else ".*") if p.startswith("{") else re.escape(p)
            for p in parts
        )
        + "$"
    )


class ApiRules:
    """Each documented operation's rule, read from the app's OpenAPI document: the token where
    the operation declares the bearer ``security`` scheme, the body limit ``BODY_LIMIT_KEY``
    where it gives one. So what ``/docs`` says is what is enforced. Paths outside the document
    (the page, static files, the docs) need no token and take the default limit."""

    def __init__(self, openapi: dict[str, Any], scheme: str, body_limit: int):
        self.default = RouteRule(False, body_limit)
        self._rules = self._build(openapi, scheme)

    def _build(
        self, openapi: dict[str, Any], scheme: str
    ) -> list[tuple[re.Pattern[str], dict[str, RouteRule]]]:
        out = []
        for path, item in openapi.get("paths", {}).items():
            by_method = {}
            for method, op in item.items():
                if not isinstance(op, dict):
                    continue
                token = any(scheme in req for req in op.get("security", []))
                limit = int(op.get(BODY_LIMIT_KEY, self.default.limit))
                by_method[method.upper()] = RouteRule(token, limit)
            out.append((_template(path), by_method))
        # literal paths before templated ones, as the router matches them
        out.sort(key=lambda entry: "[^/]+" in entry[0].pattern)
        return out

    def operations(self, path: str) -> dict[str, RouteRule] | None:
        """The documented operations (method → rule) of ``path``; None: not an API path."""
        for pattern, by_method in self._rules:
            if pattern.match(path):
                return by_method
        return None


class Guard:
    """ASGI middleware: Host, Origin, token, body size — all before the app sees the request."""

    def __init__(self, app: ASGIApp, *, hosts: HostPolicy, token: ApiToken, rules: ApiRules):
        self.app = app
        self.hosts = hosts
        self.token = token
        self.rules = rules

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        kind = scope["type"]
        if kind not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        refusal = self._where_refusal(scope)
        if refusal is not None:
            status, detail = refusal
            if kind == "websocket":  # before accept: the server answers the handshake 403
                await send({"type": "websocket.close", "code": 1008, "reason": detail[:120]})
            else:
                await _refuse(send, status, detail)
            return
        if kind == "websocket":  # the telemetry endpoint checks its own token (query/subprotocol)
            await self.app(scope, receive, send)
            return
        operations = self.rules.operations(scope["path"])
        rule = self.rules.default
        if operations is not None:
            found = operations.get(scope["method"])
            if found is None:  # every method of the path in Allow (the router lists one route's)
                allow = ", ".join(sorted(operations))
                await _refuse(send, 405, "Method Not Allowed", {"Allow": allow})
                return
            rule = found
        if rule.token and not self.token.matches(_bearer(scope)):
            await _refuse(
                send,
                401,
                "missing or wrong bearer token (Authorization: Bearer <token>)",
                {"WWW-Authenticate": "Bearer"},
            )
            return
        lengths = _header(scope, b"content-length")
        if lengths:
            if len(lengths) > 1 or not lengths[0].strip().isdigit():
                await _refuse(send, 400, "Content-Length: expected one number of bytes")
                return
            if int(lengths[0]) > rule.limit:
                await _refuse(send, 413, f"request body larger than {rule.limit} bytes")
                return
        await self._bounded(scope, receive, send, rule.limit)

    def _where_refusal(self, scope: Scope) -> tuple[int, str] | None:
        if not self.hosts.host_allowed(_header(scope, b"host")):
            return 400, "Host header not allowed (see server.allowed_hosts)"
        server = scope.get("server")
        port = server[1] if server else None
        scheme = {"ws": "http", "wss": "https"}.get(scope["scheme"], scope["scheme"])
        if not self.hosts.origin_allowed(_header(scope, b"origin"), scheme, port):
            return 403, "cross-origin request refused (Origin is not this server)"
        return None

    async def _bounded(self, scope: Scope, receive: Receive, send: Send, limit: int) -> None:
        """Run the app with a body counter: past ``limit`` bytes the app's reading fails and
        whatever it answers is replaced by 413."""
        received = 0
        too_large = False
        started = False

        async def counted() -> Message:
            nonlocal received, too_large
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > limit:
                    too_large = True
                    raise _BodyTooLarge
            return message

        async def checked_send(message: Message) -> None:
            nonlocal started
            if too_large:
                return  # the app's answer to a body it could not read; 413 goes out instead
            started = started or message["type"] == "http.response.start"
            await send(message)

        try:
            await self.app(scope, counted, checked_send)
        except Exception:
            # past the limit, whatever the app raised (our exception, or the parser's error
            # about it, maybe in an exception group) is the consequence of the cut
            if not too_large:
                raise
        if too_large and not started:
            await _refuse(send, 413, f"request body larger than {limit} bytes")


# -- the 3D view's port (viser, on websockets) ------------------------------------------------

_viser_lock = threading.Lock()


def handshake_check(hosts: HostPolicy) -> Callable[[Any, Any], Any]:
    """A websockets ``process_request`` check: None to go on, else the refusal to send."""

    def check(connection: Any, request: Any) -> Any:
        host = request.headers.get_all("Host")
        if not hosts.host_allowed(host):
            return connection.respond(http.HTTPStatus.BAD_REQUEST, "Host header not allowed\n")
        port = connection.local_address[1] if connection.local_address else None
        if not hosts.origin_allowed(request.headers.get_all("Origin"), "http", port):
            return connection.respond(http.HTTPStatus.FORBIDDEN, "cross-origin request refused\n")
        return None

    return check


class ViserGuardMissing(JugglerError, RuntimeError):
    """viser built its server without the call ``guarded_viser_server`` wraps."""


def guarded_viser_server(hosts: HostPolicy, host: str, port: int) -> Any:
    """A running ``viser.ViserServer`` on ``host:port`` with ``handshake_check(hosts)`` ahead of
    viser's own request handler; ``ViserGuardMissing`` (server stopped) when the wrap was not
    used, so the view never runs unchecked."""
    import viser
    import websockets.asyncio.server as ws_server

    check = handshake_check(hosts)
    used = threading.Event()
    with _viser_lock:  # one ViserServer built at a time; the module attribute restored after
        original = ws_server.serve

        def serve(*args: Any, process_request: Any = None, **kwargs: Any) -> Any:
            inner = process_request

            async def guarded(connection: Any, request: Any) -> Any:
                refusal = check(connection, request)
                if refusal is not None or inner is None:
                    return refusal
                answer = inner(connection, request)
                return await answer if inspect.isawaitable(answer) else answer

            used.set()
            return original(*args, process_request=guarded, **kwargs)

        ws_server.serve = serve  # type: ignore[assignment]
        try:
            # viser calls serve() on its own thread and returns once the port listens
            server = viser.ViserServer(host=host, port=port, verbose=False)
        finally:
            ws_server.serve = original  # type: ignore[assignment]
    if not used.is_set():
        server.stop()
        raise ViserGuardMissing(
            "the 3D view's Host/Origin check could not be installed (viser changed how it "
            "starts its server): the 3D view stays off"
        )
    return server
