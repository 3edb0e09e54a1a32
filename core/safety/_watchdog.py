"""Sensor-silence watchdog: pure logic, the caller supplies the time. Its limits may be
derived from each source's nominal period and the gaps it really shows (``GapTracker``)."""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable


class Watchdog:
    """Expires when any watched source (e.g. "camera", "robot") has been silent for longer than
    ``timeout_s``. Sources named at construction must be fed before they count as alive;
    others are watched from their first ``feed``."""

    def __init__(self, timeout_s: float, sources: Iterable[str] = ()) -> None:
        if not timeout_s > 0.0:
            raise ValueError(f"Watchdog: timeout_s must be > 0, got {timeout_s}")
        self.timeout_s = float(timeout_s)
        self._last: dict[str, float | None] = {s: None for s in sources}
        self._limits: dict[str, float] = {}

    def set_timeout(self, source: str, timeout_s: float) -> None:
        """A limit of its own for ``source`` (the others keep ``timeout_s``)."""
        if not timeout_s > 0.0:
            raise ValueError(f"Watchdog: timeout for {source} must be > 0, got {timeout_s}")
        self._limits[source] = float(timeout_s)

    def timeout(self, source: str) -> float:
        return self._limits.get(source, self.timeout_s)

    def feed(self, source: str, t: float) -> None:
        """``source`` delivered something at time ``t`` (s)."""
        last = self._last.get(source)
        if last is None or t > last:
            self._last[source] = t

    def reset(self, t: float) -> None:
        """Count every watched source as alive at ``t`` (on arming: a grace period)."""
        for s in self._last:
            self._last[s] = t

    def expired(self, t: float) -> str | None:
        """Why the watchdog fired at time ``t``, or None while every source is alive."""
        for source, last in self._last.items():
            if last is None:
                return f"no {source} data yet"
            silent = t - last
            limit = self._limits.get(source, self.timeout_s)
            if silent > limit:
                return f"{source} silent for {silent:.3f} s (limit {limit:.3f} s)"
        return None


class GapTracker:
    """The gaps between a source's arrivals over the last ``window`` of them."""

    def __init__(self, window: int = 600) -> None:
        self._gaps: deque[float] = deque(maxlen=window)
        self._last: float | None = None

    def add(self, t: float) -> None:
        if self._last is not None and t > self._last:
            self._gaps.append(t - self._last)
        self._last = t if self._last is None else max(self._last, t)

    def quantile(self, q: float) -> float | None:
        """The ``q`` quantile of the gaps (s), None before ``window / 10`` of them."""
        if len(self._gaps) < max(10, (self._gaps.maxlen or 0) // 10):
            return None
        # numpy's linear interpolation between order statistics; sorted floats cost a
        # third of np.quantile on a window this size
        ordered = sorted(self._gaps)
        pos = (len(ordered) - 1) * min(max(float(q), 0.0), 1.0)
        i = int(pos)
        j = min(i + 1, len(ordered) - 1)
        return ordered[i] + (ordered[j] - ordered[i]) * (pos - i)


def derived_timeout(
    period_s: float,
    gap_p99_s: float | None,
    min_periods: float = 6.0,
    jitter_factor: float = 3.0,
    lo_s: float = 0.25,
    hi_s: float = 1.0,
) -> float:
    """A silence limit from a source's nominal ``period_s`` and its measured p99 gap: at
    least ``min_periods`` periods, at least ``jitter_factor`` × the p99 gap (a loaded machine
    stretches gaps; a dead sensor stops them), within ``[lo_s, hi_s]``."""
    limit = min_periods * period_s
    if gap_p99_s is not None:
        limit = max(limit, jitter_factor * gap_p99_s)
    return float(min(hi_s, max(lo_s, limit)))
