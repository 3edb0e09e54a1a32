"""Who the responder answers and how the peer keeps time: the session gate and the cycle meter.

Pure logic on (source, time) pairs, the same live (UDP sources, kernel arrival times) and in
batch (in-process sources, virtual time). Nothing here parses XML: a foreign datagram costs a
tuple comparison.

The gate (SPEC Sec. 4.5 "exactly one legitimate peer"): the session's source is answered; any
other source is foreign while the session lives. A new session starts only from the pinned
peer (``robot.rsi.peer``, IP and optionally port; any source when None), only while
disarmed, and only once the current session has been silent for the controller's Timeout
(``timeout_cycles`` × cycle: by then the controller has surely stopped) — or for a few
cycles after the responder itself stopped it with an ``Error:`` EStr, or at once when told
the controller stopped (``end``: the simulated rig knows it).

The meter: the peer's cycle from the arrival times of its datagrams (the median interval of
the last ``_WINDOW``) and its IPOC step (a clocked controller raises IPOC by its cycle in
ms, a lock-step simulator by 1): gaps are IPOC steps other than the peer's own; a reply is
late after the controller's cycle.
"""

from __future__ import annotations

CURRENT, NEW, FOREIGN = 0, 1, 2

_WINDOW = 64  # arrival intervals the cycle is learned from
_RELEARN = 16  # datagrams between two estimates
_MIN_INTERVALS = 16
_MISMATCH = 0.25  # relative difference from the setting that counts as another cycle
_STOP_GRACE_CYCLES = 3  # silence after our Error: EStr that ends the session


class SessionGate:
    """Decides, per datagram, whether it belongs to the session, starts a new one, or is
    foreign. ``peer``: (IP, port or None) or None (any source may start a session)."""

    def __init__(
        self, peer: tuple[str, int | None] | None, timeout_s: float, cycle_s: float
    ) -> None:
        self.peer = peer
        self.timeout_s = timeout_s
        self.stop_grace_s = _STOP_GRACE_CYCLES * cycle_s
        self.source: object = None
        self.last_t: float | None = None
        self.armed = False
        self.stopped = False  # we sent this session an Error: EStr (the controller stops)

    def allowed(self, source: object) -> bool:
        """Whether ``source`` may ever hold a session (the pinned address)."""
        peer = self.peer
        if peer is None:
            return True
        if not isinstance(source, tuple) or len(source) < 2:
            return False
        return source[0] == peer[0] and (peer[1] is None or source[1] == peer[1])

    def classify(self, source: object, t: float) -> int:
        """CURRENT, NEW (a session may start from it) or FOREIGN; nothing is changed."""
        if self.source is not None and source == self.source:
            return CURRENT
        if not self.allowed(source) or self.armed:
            return FOREIGN
        if self.last_t is not None:
            silent = t - self.last_t
            if silent < (self.stop_grace_s if self.stopped else self.timeout_s):
                return FOREIGN
        return NEW

    def begin(self, source: object, t: float) -> None:
        self.source = source
        self.last_t = t
        self.stopped = False

    def end(self) -> bool:
        """The controller is known to have stopped: the next datagram from the pinned address
        starts a new session at once. Refused (False) while armed."""
        if self.armed:
            return False
        self.last_t = None
        return True

    def seen(self, t: float) -> None:
        """A datagram of the session arrived at ``t``."""
        if self.last_t is None or t > self.last_t:
            self.last_t = t


class CycleMeter:
    """The session's cycle, learned from arrival times, and its IPOC step and gaps."""

    def __init__(self, cycle_ms: int) -> None:
        self.cycle_s = cycle_ms * 1e-3
        self.cycle_ms = cycle_ms
        self.gaps_total = 0  # over every session
        self.reset()

    def reset(self) -> None:
        """A new session: learn again."""
        self._times = [0.0] * _WINDOW
        self._n = 0
        self._last_ipoc: int | None = None
        self._last_delta: int | None = None
        self.ipoc_step: int | None = None
        self.period_s: float | None = None

    @property
    def deadline_s(self) -> float:
        """A reply later than this after its datagram is late: one cycle — the controller's
        own when its IPOC says it (a clocked controller's step is its cycle in ms: a 4 ms
        controller behind a 12 ms setting waits 4 ms), else the setting. The arrival period
        is no deadline: a lock-step peer sends its next datagram only after the reply, so
        its period holds the reply's own latency."""
        step = self.ipoc_step
        if step is not None and step > 1:
            return min(self.cycle_s, step * 1e-3)
        return self.cycle_s

    def arrival(self, t: float) -> None:
        """A datagram of the session arrived at ``t`` s (answered or not)."""
        n = self._n
        self._times[n % _WINDOW] = t
        self._n = n + 1
        if n >= _MIN_INTERVALS and n % _RELEARN == 0:
            self.period_s = self._median_interval()

    def ipoc(self, ipoc: int) -> None:
        """The IPOC of the next datagram answered: a gap when it does not rise by the step."""
        last = self._last_ipoc
        self._last_ipoc = ipoc
        if last is None:
            return
        delta = ipoc - last
        # the step is the smallest rise seen twice in a row: datagrams lost (or a controller
        # thread that overslept) make rises of a multiple of it, in bursts, never a smaller one
        if (
            delta > 0
            and delta == self._last_delta
            and (self.ipoc_step is None or delta < self.ipoc_step)
        ):
            self.ipoc_step = delta
        elif self.ipoc_step is not None and delta != self.ipoc_step:
            self.gaps_total += 1
        self._last_delta = delta

    def _median_interval(self) -> float:
        n = min(self._n, _WINDOW)
        start = self._n - n
        times = [self._times[(start + k) % _WINDOW] for k in range(n)]
        intervals = sorted(b - a for a, b in zip(times, times[1:], strict=False))
        return intervals[len(intervals) // 2]

    @property
    def mismatch(self) -> str | None:
        return cycle_mismatch(self.period_s, self.ipoc_step, self.cycle_ms)


def cycle_mismatch(period_s: float | None, ipoc_step: int | None, cycle_ms: int) -> str | None:
    """A sentence when the peer's cycle disagrees with ``robot.rsi.cycle_ms``, else None.
    A clocked controller's IPOC step is its cycle in ms; a step of 1 (a lock-step
    simulator) says nothing about the cycle, its arrival period does."""
    if ipoc_step is not None and ipoc_step > 1 and ipoc_step != cycle_ms:
        return (
            f"the controller's IPOC rises by {ipoc_step} ms per datagram but "
            f"robot.rsi.cycle_ms is {cycle_ms}: set robot.rsi.cycle_ms = {ipoc_step}"
        )
    if period_s is not None and abs(period_s * 1e3 - cycle_ms) > _MISMATCH * cycle_ms:
        return (
            f"the controller sends every {period_s * 1e3:.1f} ms but robot.rsi.cycle_ms is "
            f"{cycle_ms}"
        )
    return None
