"""The 3D view changes nothing on its own (issue 14, items 1 and 2 on the viser port).

A websocket client speaking viser's protocol (``tests.attacks.ViserClient``) reads the panel
the view offers and presses buttons as viser's page would: on a loopback bind it gets Disarm
and E-STOP only, and a forged press of anything else reaches nothing. The view's port refuses
a foreign Host (DNS rebinding) and a foreign Origin (another web site opening its websocket),
on its page and on its websocket handshake.
"""

import threading
import time

import httpx
import pytest

from app.scene import Scene3D
from app.state import Mode, SystemState, TransitionRefused
from core.settings import Settings
from tests.attacks import ViserClient, viser_handshake

from .conftest import free_port, port_is_free


class _Rig:
    """The runtime contract the view could reach, recording every command."""

    def __init__(self, settings: Settings) -> None:
        from app.loop import params_from_settings

        self.params = params_from_settings(settings)
        self.mode = Mode.DISARMED
        self.commands: list[str] = []
        self.changed = threading.Event()

    def state(self) -> SystemState:
        return SystemState(mode=self.mode)

    def _record(self, name: str, mode: Mode) -> None:
        self.commands.append(name)
        self.mode = mode
        self.changed.set()

    def arm(self) -> None:
        self._record("arm", Mode.ARMED)

    def throw(self, throw=None) -> None:
        self._record("throw", self.mode)

    def disarm(self) -> None:
        self._record("disarm", Mode.DISARMED)

    def estop(self, reason: str = "") -> None:
        self._record("estop", Mode.ESTOPPED)

    def reset(self) -> None:
        raise TransitionRefused("not from the view")


@pytest.fixture(scope="module")
def view():
    port = free_port()
    s = Settings()
    s = s.model_copy(update={"server": s.server.model_copy(update={"viser_port": port})})
    rig = _Rig(s)
    scene = Scene3D(s, rig)
    scene.start()
    yield scene, rig, port
    scene.stop()


def _press(client: ViserClient, rig: _Rig, uuid: str) -> bool:
    """Press a button; True when it reached the runtime within 2 s."""
    rig.changed.clear()
    client.click(uuid)
    return rig.changed.wait(2.0)


def test_the_panel_offers_only_disarm_and_estop_on_loopback(view):
    _, rig, port = view
    with ViserClient(f"ws://127.0.0.1:{port}/", origin=f"http://127.0.0.1:{port}") as client:
        panel = client.panel()
        assert set(panel) == {"Disarm", "E-STOP"}
        # a forged press of a button that is not there (any uuid, or the markdown's) does nothing
        others = [
            m["uuid"] for m in client.messages if "uuid" in m and m["uuid"] not in panel.values()
        ]
        for uuid in [*others, "not-a-button"]:
            client.click(uuid)
        assert rig.mode is Mode.DISARMED
        # the client speaks the protocol: the offered buttons do reach the runtime, and as
        # one connection's messages are handled in order, the forged presses came first
        assert _press(client, rig, panel["E-STOP"])
        assert rig.commands == ["estop"]
        assert _press(client, rig, panel["Disarm"])
    assert rig.commands == ["estop", "disarm"]
    assert "arm" not in rig.commands and "throw" not in rig.commands


def test_the_views_page_and_websocket_refuse_a_foreign_host(view):
    _, _, port = view
    base = f"http://127.0.0.1:{port}"
    assert httpx.get(f"{base}/", timeout=5).status_code == 200
    for host in ("evil.example", f"evil.example:{port}", "127.0.0.1.evil.example", ""):
        assert httpx.get(f"{base}/", headers={"Host": host}, timeout=5).status_code == 400, host
        assert viser_handshake(base, {"Host": host}).status == 400, host
    for host in (f"localhost:{port}", f"127.0.0.1:{port}"):
        assert viser_handshake(base, {"Host": host}).status == 101, host


def test_the_views_websocket_refuses_a_foreign_origin(view):
    _, _, port = view
    base = f"http://127.0.0.1:{port}"
    host = {"Host": f"127.0.0.1:{port}"}
    for origin in (
        "http://evil.example",
        f"http://evil.example:{port}",
        "null",
        "http://127.0.0.1:8000",
        f"https://127.0.0.1:{port}x",
    ):
        assert viser_handshake(base, host | {"Origin": origin}).status == 403, origin
    # its own page's origin (any of our names), and non-browser clients without an Origin
    for origin in (f"http://127.0.0.1:{port}", f"http://localhost:{port}"):
        assert viser_handshake(base, host | {"Origin": origin}).status == 101, origin
    assert viser_handshake(base, host).status == 101


def test_the_view_does_not_start_unchecked(monkeypatch):
    """Were viser to reach ``serve()`` some other way than the wrapped module attribute, the
    check would be missing: then the view refuses to start and nothing listens."""
    from types import SimpleNamespace

    import viser.infra._infra as infra
    import websockets.asyncio.server as ws_server

    from app.guard import HostPolicy, ViserGuardMissing, guarded_viser_server

    real = infra.websockets
    server = SimpleNamespace(serve=ws_server.serve, ServerConnection=ws_server.ServerConnection)

    class _Bypass:  # viser's ``websockets`` holding serve() itself, out of the wrap's reach
        asyncio = SimpleNamespace(server=server)

        def __getattr__(self, name):
            return getattr(real, name)

    monkeypatch.setattr(infra, "websockets", _Bypass())
    port = free_port()
    with pytest.raises(ViserGuardMissing):
        guarded_viser_server(HostPolicy.from_settings(Settings().server), "127.0.0.1", port)
    deadline = time.monotonic() + 5
    while not port_is_free(port) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert port_is_free(port)
