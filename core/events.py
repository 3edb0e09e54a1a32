"""What the juggling state machine reports (``core.control.JugglerEvent``: its ``kind`` and,
for a lost ball, its ``loss``).

A module of its own, free of the predictors, so the recordings store can name the recorded
``/throw`` events without importing the controller. The values are the strings recordings
hold: renaming a member's value breaks every recording made before.
"""

from __future__ import annotations

from enum import StrEnum


class EventKind(StrEnum):
    """One event of the juggler. START, CAUGHT, BOUNCE and LOST are a throw's ``/throw``
    events; PHASE is any other phase change, STROKE a stroke planned."""

    START = "start"  # a new ball is tracked
    CAUGHT = "caught"  # its first hit (a BOUNCE follows)
    BOUNCE = "bounce"  # every hit, the first included
    LOST = "lost"  # the ball is gone: not seen, missed
    PHASE = "phase"
    STROKE = "stroke"


THROW_EVENTS: tuple[EventKind, ...] = (
    EventKind.START,
    EventKind.CAUGHT,
    EventKind.BOUNCE,
    EventKind.LOST,
)
"""The events recorded on ``/throw``, in a throw's order."""


class LossReason(StrEnum):
    """Why the juggler lost a ball (``JugglerEvent.loss`` of a LOST event). The values are
    what evaluations report per drop."""

    NOT_SEEN = "ball not seen"  # no measurement for UNSEEN_S while tracking or juggling
    PASSED = "missed: the ball passed the racket"  # past the planned impact, or below the plane
    NO_REBOUND = "missed: no rebound seen"  # the stroke went out; no rise followed
