"""Real-time priority for the processes and threads that answer the robot on time."""

from __future__ import annotations

import os


def raise_priority(priority: int | None) -> str:
    """Ask the OS to run the calling process/thread first when it wakes (Linux SCHED_FIFO,
    else a lower nice value); returns what was granted. Safe for code that blocks between
    short bursts, as the RSI loops do; never used for busy loops."""
    if priority is None:
        return "default"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        return f"SCHED_FIFO {priority}"
    except (AttributeError, OSError):
        pass
    try:
        os.nice(-10)
        return "nice -10"
    except OSError:
        return "default"
