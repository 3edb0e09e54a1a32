"""Telemetry WebSocket: authenticated (query token or subprotocol), latest-value only — a slow
client skips messages instead of queueing them — and the hub idles without listeners."""

import asyncio
import threading
import time
from dataclasses import replace

import pytest
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from app.api import TelemetryHub, TelemetryOut
from app.api.telemetry import pump
from app.auth import ApiToken
from app.runtime import Runtime
from app.server import create_app
from app.state import Mode, SystemState
from core.settings import Settings

TOKEN = ApiToken("telemetry-token-0123456789", "settings")


@pytest.fixture
def client():
    s = Settings()
    rsi = s.robot.rsi.model_copy(update={"listen_port": 0})  # any free UDP port
    s = s.model_copy(
        update={
            # the test client's host name is allowed like an operator's would be
            "server": s.server.model_copy(
                update={"telemetry_hz": 60.0, "allowed_hosts": ("testserver",)}
            ),
            "robot": s.robot.model_copy(update={"rsi": rsi}),
        }
    )
    runtime = Runtime(s)
    with TestClient(create_app(runtime, token=TOKEN, scene=False)) as c:
        yield c


def test_query_token_gives_typed_messages_with_rising_seq(client):
    with client.websocket_connect(f"/ws/telemetry?token={TOKEN.value}") as ws:
        msgs = [TelemetryOut.model_validate_json(ws.receive_text()) for _ in range(5)]
    seqs = [m.seq for m in msgs]
    assert seqs == sorted(seqs) and len(set(seqs)) == 5
    ts = [m.t for m in msgs]
    assert ts == sorted(ts) and ts[-1] > ts[0]
    assert all(m.mode == Mode.DISARMED for m in msgs)


def test_subprotocol_token_is_accepted_and_echoed(client):
    proto = f"bearer.{TOKEN.value}"
    with client.websocket_connect("/ws/telemetry", subprotocols=[proto]) as ws:
        assert ws.accepted_subprotocol == proto
        assert '"seq"' in ws.receive_text()


@pytest.mark.parametrize(
    "url",
    [
        "/ws/telemetry",
        "/ws/telemetry?token=wrong-token-0123456789",
        f"/ws/telemetry?token={TOKEN.value}&hz=0",
        f"/ws/telemetry?token={TOKEN.value}&hz=500",
        f"/ws/telemetry?token={TOKEN.value}&hz=fast",
    ],
)
def test_unauthenticated_or_bad_requests_are_closed(client, url):
    with pytest.raises(WebSocketDisconnect) as info, client.websocket_connect(url) as ws:
        ws.receive_text()
    assert info.value.code == 1008


def test_requested_rate_limits_the_stream(client):
    with client.websocket_connect(f"/ws/telemetry?token={TOKEN.value}&hz=5") as ws:
        ws.receive_text()
        t0 = time.monotonic()
        for _ in range(3):
            ws.receive_text()
        assert time.monotonic() - t0 >= 0.45  # 3 periods of 0.2 s, minus scheduling slack


class _States:
    """A runtime stand-in publishing a new snapshot on every call (as the loop does per frame)."""

    def __init__(self):
        self.calls = 0
        self.base = SystemState()

    def __call__(self) -> SystemState:
        self.calls += 1
        return replace(self.base, t=float(self.calls))


def test_slow_client_skips_messages_and_nothing_queues():
    states = _States()
    hub = TelemetryHub(states, rate_hz=60.0)
    hub.subscribe()
    hub.start()
    received, lag = [], []

    async def slow_send(text: str) -> None:
        seq = TelemetryOut.model_validate_json(text).seq
        received.append(seq)
        lag.append(hub.latest.seq - seq)  # how far behind the newest the sent message is
        await asyncio.sleep(0.2)  # a client ~12x slower than the stream

    deadline = time.monotonic() + 1.0
    try:
        asyncio.run(pump(hub, slow_send, 1.0 / 60.0, stop=lambda: time.monotonic() > deadline))
    finally:
        hub.stop()
    published = hub.latest.seq + 1
    assert published > 2 * len(received)  # the stream went on at full rate meanwhile
    gaps = [b - a for a, b in zip(received, received[1:], strict=False)]
    assert min(gaps) >= 1 and max(gaps) > 1  # skipped, never repeated or reordered
    assert max(lag) <= 1  # each send is the newest message (or the one just superseded)


def test_identical_snapshot_is_not_republished():
    snap = SystemState(t=1.0)
    hub = TelemetryHub(lambda: snap, rate_hz=60.0)
    seq, last = hub.publish_once(0, None)
    assert seq == 1 and hub.latest.seq == 0
    seq, last = hub.publish_once(seq, last)
    assert seq == 1 and hub.latest.seq == 0


def test_hub_idles_without_listeners_and_stops():
    states = _States()
    hub = TelemetryHub(states, rate_hz=60.0)
    hub.start()
    time.sleep(0.2)
    assert states.calls == 0 and hub.latest is None
    hub.subscribe()
    time.sleep(0.2)
    assert states.calls > 3
    hub.unsubscribe()
    time.sleep(0.05)
    calls = states.calls
    time.sleep(0.2)
    assert states.calls <= calls + 1
    hub.stop()
    assert not [t for t in threading.enumerate() if t.name == "telemetry"]


@pytest.mark.parametrize("hz", [0.0, -1.0, 61.0])
def test_hub_rate_is_bounded(hz):
    with pytest.raises(ValueError, match="telemetry rate"):
        TelemetryHub(SystemState, hz)
