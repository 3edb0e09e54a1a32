"""What a recording says about its run, in MCAP metadata records: their names, the index of
throws built from ``/throw`` events, and the run summary of a finished or recovered file."""

from __future__ import annotations

import json
from datetime import UTC, datetime
from typing import Any

from core.events import EventKind

from .channels import validate

METADATA_START = "juggler.run_start"
METADATA_RUN = "juggler.run"
METADATA_INDEX = "juggler.throws"
METADATA_RECOVERY = "juggler.recovery"
# rewritten from what was actually recovered when a cut-off file is rescued
REBUILT_METADATA = frozenset({METADATA_RUN, METADATA_INDEX, METADATA_RECOVERY})


class ThrowIndex:
    """The throws of one run, built from ``/throw`` events."""

    def __init__(self) -> None:
        self._throws: dict[int, dict[str, Any]] = {}

    def add(self, t: float, payload: Any) -> None:
        """One ``/throw`` message at run time ``t`` (s); ValueError (naming the field) if it
        is not a ``channels.ThrowEvent``."""
        event = validate("/throw", payload)
        throw_id, kind = event["throw_id"], event["event"]
        entry = self._throws.setdefault(
            throw_id,
            {"throw_id": throw_id, "t_start": t, "t_end": t, "bounces": 0, "outcome": None},
        )
        entry["t_end"] = max(entry["t_end"], t)
        entry["bounces"] = max(entry["bounces"], event["bounces"])
        if kind in (EventKind.CAUGHT, EventKind.LOST):
            entry["outcome"] = kind.value

    def add_json(self, t: float, data: bytes) -> bool:
        """``add`` for a message as recorded; False (left out of the index) when malformed."""
        try:
            self.add(t, json.loads(data))
        except ValueError:  # bad JSON or UTF-8, or not a ThrowEvent
            return False
        return True

    @property
    def throws(self) -> int:
        return len(self._throws)

    @property
    def bounces(self) -> int:
        return sum(e["bounces"] for e in self._throws.values())

    def entries(self) -> list[dict[str, Any]]:
        return [dict(e) for _, e in sorted(self._throws.items())]

    def to_metadata(self) -> dict[str, str]:
        return {"throws": json.dumps(self.entries(), separators=(",", ":"))}


def finished_run(
    index: ThrowIndex,
    started_utc: datetime,
    ended_utc: datetime,
    duration_s: float,
    messages: int,
    dropped: int,
    offset_ns: int | None,
) -> list[tuple[str, dict[str, str]]]:
    """The run summary the recorder writes when it finishes a file."""
    return [
        (METADATA_INDEX, index.to_metadata()),
        (
            METADATA_RUN,
            {
                "start_utc": started_utc.isoformat(),
                "end_utc": ended_utc.isoformat(),
                "duration_s": repr(duration_s),
                "throws": str(index.throws),
                "bounces": str(index.bounces),
                "messages": str(messages),
                "dropped": str(dropped),
                "recovered": "false",
                # log time (ns, Unix epoch) = t_mono (s) * 1e9 + this
                "t_mono_offset_ns": "" if offset_ns is None else str(offset_ns),
            },
        ),
    ]


def recovered_run(
    index: ThrowIndex, start_meta: dict[str, str], messages: int, duration: float, source: str
) -> list[tuple[str, dict[str, str]]]:
    """The run summary of a recovered file, rebuilt from what was actually recovered."""
    return [
        (METADATA_INDEX, index.to_metadata()),
        (
            METADATA_RUN,
            {
                "start_utc": start_meta.get("start_utc", ""),
                "end_utc": "",
                "duration_s": repr(duration),
                "throws": str(index.throws),
                "bounces": str(index.bounces),
                "messages": str(messages),
                "recovered": "true",
            },
        ),
        (
            METADATA_RECOVERY,
            {
                "source": source,
                "recovered_utc": datetime.now(UTC).isoformat(),
                "messages": str(messages),
            },
        ),
    ]
