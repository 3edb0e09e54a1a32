"""The simulated rig's process (``SimulatedRigProcess`` launches it; see ``_process``).

    python -m hardware.sim._process_child COMMAND_FD FRAMES_FD LOG_LEVEL

A rig begins with a message on the command socket: the settings (JSON) and the two image
shapes, with the frame ring's file descriptor attached. The child builds the rig, warms its
kernels, answers "ready" and serves calls until "release" (it then waits for the next rig)
or until the socket closes (the runtime stopped or died), when it stops the rig and leaves.
"""

from __future__ import annotations

import logging
import os
import pickle
import socket
import sys
import time

# what the runtime's processes log in (app.config.LOG_FORMAT; hardware does not import app)
LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"


class _Clock:
    """The runtime's clock: monotonic seconds since ``origin`` (set at start)."""

    def __init__(self) -> None:
        self.origin = time.monotonic()

    def now(self) -> float:
        return time.monotonic() - self.origin


def _reply(sock: socket.socket, message: tuple) -> None:
    try:
        data = pickle.dumps(message)
    except Exception as exc:  # an answer that does not pickle: say so, as an error
        kind, value, status = message
        text = f"{type(value).__name__}: {value}" if kind == "err" else f"unpicklable: {exc}"
        data = pickle.dumps(("err", RuntimeError(text), status))
    sock.sendall(data)


def _below_the_runtime() -> None:
    """One real-time priority below the runtime's process it inherits its class from: the
    simulated rig stands for devices outside this computer, so the PC's own load (the web
    server, its clients) must not starve it, nor may it take the CPU from the loop it feeds
    (a real rig's cameras and controller do neither)."""
    try:
        if os.sched_getscheduler(0) in (os.SCHED_FIFO, os.SCHED_RR):
            priority = os.sched_getparam(0).sched_priority
            if priority > 1:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority - 1))
    except OSError:
        pass


def main(argv: list[str]) -> int:
    command_fd, frames_fd, level = (int(a) for a in argv)
    _below_the_runtime()
    logging.basicConfig(level=level, format=LOG_FORMAT)
    commands = socket.socket(fileno=command_fd)
    frames = socket.socket(fileno=frames_fd)
    from core.settings import Settings

    from ._process import ChildServer, FrameRing
    from ._rig import SimulatedRig

    try:
        while _serve_one_rig(commands, frames, Settings, SimulatedRig, ChildServer, FrameRing):
            pass
    except (ConnectionError, OSError):
        pass  # the runtime is gone
    return 0


def _serve_one_rig(commands, frames, settings_type, rig_type, server_type, ring_type) -> bool:
    """Build the rig the next message describes and serve it: True when released (the next
    may come), False when the runtime closed its end."""
    log = logging.getLogger("hardware.sim.process")
    first, fds, _flags, _addr = socket.recv_fds(commands, 1 << 20, 1)
    if not first:
        return False
    settings_json, shapes = pickle.loads(first)
    try:
        clock = _Clock()
        rig = rig_type(settings_type.model_validate_json(settings_json), clock.now)
        rig.warm_up()
        server = server_type(rig, ring_type(fds[0], shapes), frames, clock)
        status = server.status()
    except Exception as exc:
        log.exception("simulated rig: start failed")
        _reply(commands, ("failed", f"{type(exc).__name__}: {exc}", None))
        return False
    finally:
        for fd in fds:
            os.close(fd)  # mapped (or not needed)
    _reply(commands, ("ready", None, status))
    try:
        while True:
            data = commands.recv(1 << 20)
            if not data:
                return False  # the runtime closed its end
            name, args = pickle.loads(data)
            try:
                value = server.handle(name, args)
            except Exception as exc:
                _reply(commands, ("err", exc, server.status()))
            else:
                _reply(commands, ("ok", value, server.status()))
            if name == "release":
                return True
    finally:
        server.stop()
        server.ring.close()


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
