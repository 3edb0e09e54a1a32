"""Racket control: vertical reflection, the hitting stroke, the impact PID, the juggling
state machine (SPEC Sec. 7)."""

from ..events import EventKind
from ._contact import SHELL_INERTIA, apply_contact, contact_impulse
from ._moves import (
    MoveScript,
    Waypoint,
    calibration_poses,
    home_script,
    step_script,
    tour_script,
)
from ._pid import ImpactPid, tilted_direction
from ._reflection import mirror_normal, outgoing_velocity, reflection_bc
from ._stroke import Stroke, launch_speed_for_height, peak_stroke_speed, plan_stroke

_JUGGLER = ("Juggler", "JugglerEvent", "Phase")


def __getattr__(name: str) -> object:
    """The juggling state machine on first use: it imports the predictors (filterpy,
    scipy), which the simulated rig's process, using only the contact model, need not."""
    if name in _JUGGLER:
        from . import _juggler

        return getattr(_juggler, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "SHELL_INERTIA",
    "EventKind",
    "ImpactPid",
    "Juggler",
    "JugglerEvent",
    "MoveScript",
    "Phase",
    "Stroke",
    "apply_contact",
    "calibration_poses",
    "contact_impulse",
    "launch_speed_for_height",
    "mirror_normal",
    "outgoing_velocity",
    "peak_stroke_speed",
    "plan_stroke",
    "reflection_bc",
    "Waypoint",
    "home_script",
    "step_script",
    "tilted_direction",
    "tour_script",
]
