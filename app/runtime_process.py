"""The runtime in its own process: the stages that keep deadlines (camera read → detection →
triangulation → predictor → controllers → set-point → RSI reply) share no GIL with the web
server, the 3D view, the telemetry or the clients of the API (``server.runtime = "process"``).

:class:`RuntimeProcess` offers the server the same interface as :class:`app.runtime.Runtime`
(the contract in :mod:`app.state`). The child runs the ``Runtime`` and, beside it:

* a **snapshot publisher**: each new ``SystemState`` is pickled into shared memory under a
  sequence counter (odd while written); readers in the server copy the newest and never block
  the loop, however slow they are;
* a **command server**: calls arrive over a pipe; each runs on a small thread pool (a
  dead-time experiment may take seconds) except ``estop``, which runs at once on the receiving
  thread; answers and exceptions (``TransitionRefused``, ``ValueError`` …) go back by id.

The child leaves when its parent dies (a ``kill -9`` of the server included), stopping its
devices in order, so no RSI port or camera stays taken.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import pickle
import signal
import struct
import sys
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from multiprocessing import shared_memory
from multiprocessing.connection import Connection
from typing import Any

from core.errors import JugglerError
from core.settings import Settings
from core.throws import Throw

from .calibration import settings_with_calibration
from .config import LOG_FORMAT
from .devices import DeviceError
from .loop import apply_params, params_from_settings
from .state import SystemState, TransitionRefused, TunableParams

log = logging.getLogger(__name__)

_SNAPSHOT_BYTES = 1 << 20
_HEADER = struct.Struct("<qq")  # sequence (odd while written), payload length
PUBLISH_HZ = 120.0  # at most; the loop publishes per frame (60 Hz) and per RSI cycle moving
_CALLS = frozenset(
    {
        "arm", "disarm", "reset", "home", "move_test", "deadtime_experiment",
        "robot_camera_tour", "check_move", "wait_ready", "set_params", "throw", "inject_fault",
        "set_auto_throw", "reset_metrics", "metrics_snapshot", "throw_records", "throw_record",
        "auto_throw", "rsi_address", "mode",
    }
)  # fmt: skip


class _Snapshots:
    """One slot of shared memory: the newest pickled ``SystemState`` under a seqlock."""

    def __init__(self, name: str | None = None) -> None:
        if name is None:
            self.shm = shared_memory.SharedMemory(create=True, size=_SNAPSHOT_BYTES)
        else:
            # a spawned child shares its parent's resource tracker: the parent unlinks it
            self.shm = shared_memory.SharedMemory(name=name)
        self.buf = self.shm.buf

    def write(self, payload: bytes) -> None:
        if len(payload) > _SNAPSHOT_BYTES - _HEADER.size:
            return  # cannot happen with a SystemState; never corrupt the slot
        seq, _ = _HEADER.unpack_from(self.buf, 0)
        _HEADER.pack_into(self.buf, 0, seq + 1, len(payload))  # odd: being written
        self.buf[_HEADER.size : _HEADER.size + len(payload)] = payload
        _HEADER.pack_into(self.buf, 0, seq + 2, len(payload))

    def read(self, last_seq: int) -> tuple[int, bytes | None]:
        """``(seq, payload)``; payload None when nothing newer than ``last_seq`` is complete."""
        for _ in range(100):
            seq, n = _HEADER.unpack_from(self.buf, 0)
            if seq == last_seq or seq == 0:
                return last_seq, None
            if seq % 2:
                time.sleep(0)
                continue
            payload = bytes(self.buf[_HEADER.size : _HEADER.size + n])
            if _HEADER.unpack_from(self.buf, 0)[0] == seq:
                return seq, payload
        return last_seq, None

    def close(self, unlink: bool = False) -> None:
        self.buf.release()
        self.shm.close()
        if unlink:
            self.shm.unlink()


def _child(settings_json: str, conn: Connection, shm_name: str, log_level: int) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent stops the runtime in order
    # a spawned child starts with no logging set up: the parent's level and format, so that
    # its warnings (a late compile, a camera reopened) and infos reach the same output
    logging.basicConfig(level=log_level, format=LOG_FORMAT)
    from hardware.rsi import raise_priority

    from .runtime import Runtime

    settings = Settings.model_validate_json(settings_json)
    try:  # more CPU share than the browser and the server's threads when cores are scarce
        os.setpriority(os.PRIO_PROCESS, 0, settings.server.runtime_nice)
    except (OSError, AttributeError):
        log.info("runtime: niceness %d not granted", settings.server.runtime_nice)
    sys.setswitchinterval(settings.server.runtime_switch_interval_s)
    # before any thread starts (threads inherit it): a browser's software WebGL or a burst of
    # API requests must not keep the cameras' frames waiting (a 0.25 s gap trips the watchdog)
    scheduling = raise_priority(settings.server.runtime_realtime_priority)
    log.info("runtime: scheduling %s", scheduling)
    snapshots = _Snapshots(shm_name)
    runtime = Runtime(settings)
    try:
        runtime.start()
    except DeviceError as exc:
        conn.send(("error", exc))  # it pickles with its device and problem
        snapshots.close()
        return
    conn.send(("ready", {"rsi_address": runtime.rsi_address}))
    stop = threading.Event()
    send_lock = threading.Lock()
    parent = os.getppid()

    def publish() -> None:
        last = None
        period = 1.0 / PUBLISH_HZ
        while not stop.wait(period):
            state = runtime.state()
            if state is not last:
                snapshots.write(pickle.dumps(state, protocol=pickle.HIGHEST_PROTOCOL))
                last = state

    def answer(call_id: int, name: str, args: tuple, kwargs: dict) -> None:
        try:
            attr = getattr(runtime, name)
            value = attr(*args, **kwargs) if callable(attr) else attr
            reply = (call_id, True, value)
        except Exception as exc:  # the caller gets the exception, the runtime goes on
            if not isinstance(exc, JugglerError | ValueError):  # a refusal, bad input: expected
                log.exception("runtime command %s failed", name)
            reply = (call_id, False, exc)
        with send_lock:
            try:
                conn.send(reply)
            except (pickle.PicklingError, TypeError) as exc:
                conn.send((call_id, False, RuntimeError(f"{name}: unpicklable answer: {exc}")))

    publisher = threading.Thread(target=publish, name="runtime-publish", daemon=True)
    publisher.start()
    pool = ThreadPoolExecutor(max_workers=4, thread_name_prefix="runtime-call")
    try:
        while os.getppid() == parent:
            if not conn.poll(0.2):
                continue
            try:
                message = conn.recv()
            except EOFError:
                break
            if message == "stop":
                break
            call_id, name, args, kwargs = message
            if name == "estop":  # never queued behind a long experiment
                answer(call_id, name, args, kwargs)
            else:
                pool.submit(answer, call_id, name, args, kwargs)
    finally:
        runtime.stop()  # disarms, stops the devices, frees the ports
        stop.set()
        publisher.join(timeout=2.0)
        pool.shutdown(wait=False, cancel_futures=True)
        snapshots.close()
        try:
            conn.send(("stopped", None))
        except (OSError, EOFError):
            pass


class RuntimeProcess:
    """``app.runtime.Runtime`` served from its own process; see the module docstring."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings_with_calibration(settings)
        self._given = settings  # the child applies the calibration file itself
        self._params = params_from_settings(self.settings)
        self._ctx = mp.get_context("spawn")
        self._proc: mp.process.BaseProcess | None = None
        self._conn: Connection | None = None
        self._snapshots: _Snapshots | None = None
        self._seq = 0
        self._state = SystemState(rig=self.settings.rig)
        self._calls: dict[int, Future] = {}
        self._next_id = 0
        self._lock = threading.Lock()
        self._reader: threading.Thread | None = None
        self._info: dict[str, Any] = {}
        self.recorder = None  # the recorder lives in the runtime's process

    # -- lifecycle ------------------------------------------------------------------------
    @property
    def running(self) -> bool:
        return self._proc is not None and self._proc.is_alive()

    def start(self, timeout_s: float = 120.0) -> None:
        """Spawn the runtime's process and wait until its devices run; ``DeviceError`` (the
        child's one line) when a device cannot be used."""
        if self._proc is not None:
            return
        self._snapshots = _Snapshots()
        parent, child = self._ctx.Pipe(duplex=True)
        self._proc = self._ctx.Process(
            target=_child,
            args=(
                self._given.model_dump_json(),
                child,
                self._snapshots.shm.name,
                logging.getLogger().getEffectiveLevel(),
            ),
            name="juggler-runtime",
            daemon=True,
        )
        self._proc.start()
        child.close()
        self._conn = parent
        if not parent.poll(timeout_s):
            self.stop()
            raise DeviceError("the runtime's process", "did not start in time")
        try:
            status, value = parent.recv()
        except EOFError:
            self.stop()
            raise DeviceError("the runtime's process", "died while starting") from None
        if status == "error":
            self.stop()
            raise value  # the child's DeviceError, as raised there
        self._info = value
        self._reader = threading.Thread(
            target=self._read_answers, name="runtime-answers", daemon=True
        )
        self._reader.start()

    def stop(self) -> None:
        """Stop the runtime (disarm, devices, ports) and its process; idempotent."""
        proc, conn = self._proc, self._conn
        if proc is not None and conn is not None and proc.is_alive():
            try:
                with self._lock:
                    conn.send("stop")
            except (OSError, ValueError):
                pass
            proc.join(timeout=20.0)
        if proc is not None and proc.is_alive():
            proc.terminate()
            proc.join(timeout=5.0)
        self._proc = None
        if self._reader is not None:
            self._reader.join(timeout=5.0)
            self._reader = None
        if conn is not None:
            conn.close()
        self._conn = None
        for fut in list(self._calls.values()):
            if not fut.done():
                fut.set_exception(TransitionRefused("the runtime stopped"))
        self._calls.clear()
        if self._snapshots is not None:
            self._snapshots.close(unlink=True)
            self._snapshots = None

    def _read_answers(self) -> None:
        conn = self._conn
        assert conn is not None
        while True:
            try:
                message = conn.recv()
            except (EOFError, OSError):
                break
            if message[0] == "stopped":
                break
            call_id, ok, value = message
            fut = self._calls.pop(call_id, None)
            if fut is None:
                continue
            if ok:
                fut.set_result(value)
            else:
                fut.set_exception(value)
        for fut in list(self._calls.values()):
            if not fut.done():
                fut.set_exception(TransitionRefused("the runtime's process ended"))

    def _call(self, name: str, *args: Any, timeout_s: float = 30.0, **kwargs: Any) -> Any:
        if name not in _CALLS and name != "estop":
            raise AttributeError(name)
        if self._conn is None or not self.running:
            raise TransitionRefused(f"cannot {name}: the runtime is not running")
        fut: Future = Future()
        with self._lock:
            self._next_id += 1
            call_id = self._next_id
            self._calls[call_id] = fut
            self._conn.send((call_id, name, args, kwargs))
        return fut.result(timeout=timeout_s)

    # -- the contract of app.state -------------------------------------------------------------
    def state(self) -> SystemState:
        snaps = self._snapshots
        if snaps is not None:
            seq, payload = snaps.read(self._seq)
            if payload is not None:
                self._seq = seq
                self._state = pickle.loads(payload)
        return self._state

    @property
    def mode(self):
        return self.state().mode

    @property
    def params(self) -> TunableParams:
        return self._params

    def set_params(self, params: TunableParams) -> None:
        new_settings = apply_params(self.settings, params)  # the 422 is raised here
        self._call("set_params", params)
        self._params, self.settings = params, new_settings

    def arm(self) -> None:
        self._call("arm")

    def disarm(self) -> None:
        self._call("disarm")

    def estop(self, reason: str = "operator e-stop") -> None:
        self._call("estop", reason, timeout_s=5.0)

    def reset(self) -> None:
        self._call("reset")

    def home(self) -> None:
        self._call("home")

    def check_move(self, what: str) -> None:
        self._call("check_move", what)

    def move_test(self, delta_z_m: float = 0.01, timeout_s: float = 10.0) -> dict[str, object]:
        return self._call("move_test", delta_z_m, timeout_s, timeout_s=timeout_s + 10.0)

    def deadtime_experiment(self, steps: int, delta_z_m: float):
        return self._call("deadtime_experiment", steps, delta_z_m, timeout_s=30.0 + steps * 2.0)

    def robot_camera_tour(self, ball_placed: bool, grid: tuple[int, int, int] = (3, 3, 2)):
        return self._call("robot_camera_tour", ball_placed, grid, timeout_s=300.0)

    def wait_ready(self, timeout_s: float = 10.0) -> tuple[str, ...]:
        return self._call("wait_ready", timeout_s, timeout_s=timeout_s + 10.0)

    def throw(self, throw: Throw | None = None):
        return self._call("throw", throw)

    def inject_fault(self, spec: str) -> None:
        self._call("inject_fault", spec)

    def set_auto_throw(self, on: bool) -> None:
        self._call("set_auto_throw", on)

    @property
    def auto_throw(self) -> bool | None:
        return self._call("auto_throw")

    def throw_records(self, limit: int = 50):
        return self._call("throw_records", limit)

    def throw_record(self, throw_id: int):
        return self._call("throw_record", throw_id)

    def reset_metrics(self) -> None:
        self._call("reset_metrics")

    def metrics_snapshot(self) -> dict[str, object]:
        return self._call("metrics_snapshot")

    @property
    def rsi_address(self) -> tuple[str, int]:
        return tuple(self._info["rsi_address"])  # type: ignore[return-value]

    @property
    def pid(self) -> int | None:
        return None if self._proc is None else self._proc.pid
