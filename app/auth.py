"""The API's bearer token: where it comes from, where it is kept, how requests prove it.

One token protects every state-changing endpoint and the telemetry WebSocket. It is taken,
in this order, from ``--token-file FILE`` (which must exist), from ``JUGGLER_TOKEN`` or
``--token`` (``settings.server.token``; the flag is visible to other users in ``ps``), from the
token file (``settings.server.token_file``), or generated on first start and written to that
file with owner-only permissions (0600). The page never has it baked in: the operator types
it into a login prompt. ``app.guard.Guard`` checks it before a request's body is read.

``POST /api/estop`` needs no token, but must not be a request any web page can send across
sites without asking (a CORS "simple" request): ``require_json``.
"""

from __future__ import annotations

import hmac
import ipaddress
import os
import secrets
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

from fastapi import Depends, HTTPException, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from core.errors import LocatedError
from core.settings import Settings

TOKEN_BYTES = 24  # 32 URL-safe characters
MIN_TOKEN_LENGTH = 16
# Characters allowed in a token: URL-safe base64, so it fits a query string and a
# WebSocket subprotocol name unchanged.
_TOKEN_ALPHABET = frozenset("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789-_")
WS_SUBPROTOCOL_PREFIX = "bearer."
# 401 is raised by ``require_token`` itself (auto_error=False), with a message that says how.
_BEARER = HTTPBearer(auto_error=False, description="the API token (see `juggler serve`)")
BEARER_SCHEME = "HTTPBearer"  # its name in the OpenAPI document's security requirements


class AuthError(LocatedError, ValueError):
    """A token or bind address that cannot be used: ``where: problem``, ``where`` the token's
    origin (``token file …``, ``--token``, ``JUGGLER_TOKEN``) or the refused bind."""


@dataclass(frozen=True)
class ApiToken:
    """The token and where it came from: ``"settings"``, ``"file"`` or ``"generated"``."""

    value: str
    source: str
    path: Path | None = None

    def matches(self, candidate: str | None) -> bool:
        """Constant-time comparison, so response timing does not leak the token."""
        if not candidate:
            return False
        return hmac.compare_digest(candidate.encode(), self.value.encode())


def validate_token(token: str, origin: str) -> str:
    token = token.strip()
    if len(token) < MIN_TOKEN_LENGTH:
        raise AuthError(
            origin, f"token too short ({len(token)} characters, need ≥ {MIN_TOKEN_LENGTH})"
        )
    bad = sorted(set(token) - _TOKEN_ALPHABET)
    if bad:
        raise AuthError(origin, f"token may only use A-Z a-z 0-9 - _, found {''.join(bad)!r}")
    return token


def is_loopback(host: str) -> bool:
    """True for ``localhost`` and loopback addresses (127.0.0.0/8, ::1)."""
    if host.strip().lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False  # a host name other than localhost may resolve anywhere


def check_bind(host: str, explicit_token: bool) -> None:
    """Refuse to listen beyond this machine unless the operator chose the token."""
    if not is_loopback(host) and not explicit_token:
        raise AuthError(
            f"refusing to bind {host!r} (not loopback) without an explicit token",
            "pass --token or set JUGGLER_TOKEN",
        )


def read_token_file(path: Path) -> ApiToken:
    """The token of a file the operator named (``--token-file``): it must exist."""
    path = path.expanduser()
    token = _read_token_file(path)
    if token is None:
        raise AuthError(
            f"token file {path}",
            "not found; create it with e.g. "
            f"python3 -c 'import secrets; print(secrets.token_urlsafe(24))' > {path} "
            f"&& chmod 600 {path}",
        )
    return ApiToken(token, "file", path)


def _read_token_file(path: Path) -> str | None:
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        return None
    except (OSError, UnicodeDecodeError) as exc:
        raise AuthError(f"token file {path}", f"cannot be read: {exc}") from None
    if path.stat().st_mode & 0o077:
        raise AuthError(f"token file {path}", f"readable by others; run chmod 600 {path}")
    return validate_token(text, f"token file {path}")


def _write_token_file(path: Path, token: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
    # O_EXCL: never overwrite a token another process just wrote; mode 0600 from creation
    # on, so the token is never briefly world-readable.
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(token + "\n")


def resolve_token(settings: Settings) -> ApiToken:
    """The token to use: from the settings, else the token file, else a new one (stored)."""
    s = settings.server
    if s.token is not None:
        return ApiToken(validate_token(s.token.get_secret_value(), "server.token"), "settings")
    path = s.token_file.expanduser()
    existing = _read_token_file(path)
    if existing is not None:
        return ApiToken(existing, "file", path)
    token = secrets.token_urlsafe(TOKEN_BYTES)
    try:
        _write_token_file(path, token)
    except FileExistsError:
        existing = _read_token_file(path)
        if existing is None:
            raise AuthError(f"token file {path}", "vanished while being created") from None
        return ApiToken(existing, "file", path)
    except OSError as exc:
        raise AuthError(f"token file {path}", f"cannot be written: {exc}") from None
    return ApiToken(token, "generated", path)


def token_from_subprotocols(protocols: list[str]) -> tuple[str | None, str | None]:
    """Find ``bearer.<token>`` among WebSocket subprotocols → (token, protocol to echo)."""
    for proto in protocols:
        if proto.startswith(WS_SUBPROTOCOL_PREFIX):
            return proto[len(WS_SUBPROTOCOL_PREFIX) :], proto
    return None, None


def require_json(request: Request) -> None:
    """415 unless ``Content-Type: application/json``: a browser sends that across sites only
    after a CORS preflight, which this server never grants, so no other web site can send the
    request. (FastAPI alone would parse a body without a Content-Type as JSON.)"""
    media = request.headers.get("content-type", "").partition(";")[0].strip().lower()
    if media != "application/json":
        raise HTTPException(
            status.HTTP_415_UNSUPPORTED_MEDIA_TYPE,
            "send it as JSON (Content-Type: application/json), so that other web sites "
            "cannot send it",
        )


def make_require_token(token: ApiToken) -> Callable[..., None]:
    """A FastAPI dependency: 401 unless the request carries ``Authorization: Bearer <token>``.

    Built on ``HTTPBearer`` so ``/docs`` shows the lock and an "Authorize" button. It also marks
    the routes ``app.guard.Guard`` checks before reading the body; this check after parsing is
    the second line.
    """

    def require_token(
        credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_BEARER)],
    ) -> None:
        given = None if credentials is None else credentials.credentials
        if not token.matches(given):
            raise HTTPException(
                status_code=status.HTTP_401_UNAUTHORIZED,
                detail="missing or wrong bearer token (Authorization: Bearer <token>)",
                headers={"WWW-Authenticate": "Bearer"},
            )

    return require_token
