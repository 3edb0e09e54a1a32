"""The API token: generated once with owner-only permissions, explicit tokens win, requests
without it are refused, and a non-loopback bind without an explicit token does not start."""

import os
import stat

import pytest
from fastapi import Depends, FastAPI
from fastapi.testclient import TestClient
from pydantic import SecretStr

from app.auth import (
    ApiToken,
    AuthError,
    check_bind,
    is_loopback,
    make_require_token,
    resolve_token,
    token_from_subprotocols,
    validate_token,
)
from app.cli import main
from core.settings import Settings


def _settings(tmp_path, token: str | None = None) -> Settings:
    s = Settings()
    server = s.server.model_copy(
        update={
            "token_file": tmp_path / "cfg" / "token",
            "token": None if token is None else SecretStr(token),
        }
    )
    return s.model_copy(update={"server": server})


def test_first_start_generates_a_private_token_and_later_starts_reuse_it(tmp_path):
    first = resolve_token(_settings(tmp_path))
    assert first.source == "generated"
    path = tmp_path / "cfg" / "token"
    assert first.path == path
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    validate_token(first.value, "generated")  # long enough, URL-safe
    again = resolve_token(_settings(tmp_path))
    assert again.source == "file" and again.value == first.value


def test_generated_tokens_differ(tmp_path):
    a = resolve_token(_settings(tmp_path / "a")).value
    b = resolve_token(_settings(tmp_path / "b")).value
    assert a != b


def test_explicit_token_wins_and_touches_no_file(tmp_path):
    tok = resolve_token(_settings(tmp_path, "explicit-token-abcdef"))
    assert tok == ApiToken("explicit-token-abcdef", "settings")
    assert not (tmp_path / "cfg").exists()


@pytest.mark.parametrize(
    ("token", "message"),
    [("short", "too short"), ("has spaces in the token!", "may only use"), ("x" * 15, "too short")],
)
def test_bad_explicit_tokens_are_refused_with_the_reason(tmp_path, token, message):
    with pytest.raises(AuthError, match=message):
        resolve_token(_settings(tmp_path, token))


def test_a_token_file_readable_by_others_is_refused(tmp_path):
    resolve_token(_settings(tmp_path))
    path = tmp_path / "cfg" / "token"
    os.chmod(path, 0o644)
    with pytest.raises(AuthError, match="chmod 600"):
        resolve_token(_settings(tmp_path))


def test_a_corrupt_token_file_is_refused(tmp_path):
    path = tmp_path / "cfg" / "token"
    path.parent.mkdir()
    path.write_text("not a token\n")
    os.chmod(path, 0o600)
    with pytest.raises(AuthError, match="token file"):
        resolve_token(_settings(tmp_path))


@pytest.mark.parametrize(
    ("host", "loopback"),
    [
        ("127.0.0.1", True),
        ("127.1.2.3", True),
        ("localhost", True),
        ("::1", True),
        ("[::1]", True),
        ("0.0.0.0", False),
        ("::", False),
        ("192.168.1.20", False),
        ("robot-pc.lab", False),
    ],
)
def test_loopback_detection(host, loopback):
    assert is_loopback(host) is loopback


def test_non_loopback_bind_needs_an_explicit_token():
    with pytest.raises(AuthError, match="--token"):
        check_bind("0.0.0.0", explicit_token=False)
    check_bind("0.0.0.0", explicit_token=True)
    check_bind("127.0.0.1", explicit_token=False)


def test_serve_refuses_a_public_bind_without_token(tmp_path, monkeypatch, capsys):
    monkeypatch.delenv("JUGGLER_TOKEN", raising=False)
    code = main(["serve", "--host", "0.0.0.0", "--set", f"server.token_file={tmp_path}/t"])
    assert code == 2
    assert "refusing to bind '0.0.0.0'" in capsys.readouterr().err
    assert not (tmp_path / "t").exists()


def test_subprotocol_token_extraction():
    assert token_from_subprotocols(["viser", "bearer.abc"]) == ("abc", "bearer.abc")
    assert token_from_subprotocols(["json"]) == (None, None)
    assert token_from_subprotocols([]) == (None, None)


def test_matches_is_exact():
    tok = ApiToken("right-token-0123456789", "settings")
    assert tok.matches("right-token-0123456789")
    for wrong in (
        None,
        "",
        "right-token-012345678",
        "right-token-0123456789x",
        "RIGHT-token-0123456789",
    ):
        assert not tok.matches(wrong)


@pytest.fixture
def guarded_client():
    tok = ApiToken("guard-token-0123456789", "settings")
    app = FastAPI()

    @app.post("/guarded", dependencies=[Depends(make_require_token(tok))])
    def guarded() -> dict:
        return {"ok": True}

    return TestClient(app), tok


@pytest.mark.parametrize(
    "header",
    [None, "Bearer wrong-token-0123456789", "Basic Z3VhcmQ=", "Bearer", "guard-token-0123456789"],
)
def test_requests_without_the_right_bearer_token_get_401(guarded_client, header):
    client, _ = guarded_client
    headers = {} if header is None else {"Authorization": header}
    r = client.post("/guarded", headers=headers)
    assert r.status_code == 401
    assert r.headers["www-authenticate"] == "Bearer"
    assert "bearer token" in r.json()["detail"]


def test_the_right_token_passes(guarded_client):
    client, tok = guarded_client
    r = client.post("/guarded", headers={"Authorization": f"Bearer {tok.value}"})
    assert r.status_code == 200 and r.json() == {"ok": True}
