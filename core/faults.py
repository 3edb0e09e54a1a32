"""The fault grammar of the simulated rig (SPEC Sec. 5 "Faults to inject on demand"): one parser
and one bounds table, used by the rig, the batch simulation, the simulated controller, the CLI
and the REST API (whose schema pattern is written next to each bound below).

``"desync,drop:0.01,udp-loss:0.01,deadtime-jitter:0.005"`` → :class:`FaultPlan`. Parsed at the
boundary (CLI flag, REST body) with an error naming the bad part and the bound it broke.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from .errors import LocatedError


class FaultSpecError(LocatedError, ValueError):
    """A fault specification that cannot be parsed: ``where: problem``, ``where`` the offending
    part (``fault 'drop:2'``) or ``FaultPlan`` field."""


@dataclass(frozen=True)
class FaultBound:
    """One fault of the grammar: the ``FaultPlan`` field its value sets, the closed range of
    that value, and ``pattern``, a regular expression for exactly the plain decimals in that
    range (the REST schema's; ``tests/test_faults.py`` checks the two agree at every edge)."""

    field: str
    lo: float
    hi: float
    what: str  # the value's meaning, for messages: "P" a probability, "S" seconds
    example: str
    pattern: str
    optional: bool = False  # the value may be left out (``desync`` alone)


# Plain decimals: P in [0, 0.5] and S in [0, 0.1] with up to 6 decimals; the desync interval in
# [1, 86400] s with up to 3; the stall in [0, 60] s with up to 6.
_P_HALF = r"(0|0?\.[0-4][0-9]{0,5}|0?\.50{0,5})"
_S_TENTH = r"(0|0?\.0[0-9]{0,5}|0?\.10{0,5})"
_S_DAY = r"(([1-9][0-9]{0,3}|[1-7][0-9]{4}|8[0-5][0-9]{3}|86[0-3][0-9]{2})(\.[0-9]{1,3})?|86400)"
_S_MINUTE = r"(60(\.0{1,6})?|[1-5]?[0-9](\.[0-9]{1,6})?)"

BOUNDS: dict[str, FaultBound] = {
    "desync": FaultBound("desync_interval_s", 1.0, 86400.0, "S", "desync:60", _S_DAY, True),
    "drop": FaultBound("drop", 0.0, 0.5, "P", "drop:0.01", _P_HALF),
    "udp-loss": FaultBound("udp_loss", 0.0, 0.5, "P", "udp-loss:0.01", _P_HALF),
    "deadtime-jitter": FaultBound(
        "deadtime_jitter_s", 0.0, 0.1, "S", "deadtime-jitter:0.005", _S_TENTH
    ),
    "stall": FaultBound("stall_s", 0.0, 60.0, "S", "stall:1.0", _S_MINUTE),
}

MAX_SPEC_CHARS = 200


def _one(name: str, b: FaultBound) -> str:
    return rf"{name}(:{b.pattern})?" if b.optional else rf"{name}:{b.pattern}"


_FAULT = "(" + "|".join(_one(name, b) for name, b in BOUNDS.items()) + ")"
FAULT_SPEC_PATTERN = rf"^{_FAULT}(,{_FAULT})*$"
"""The documented spelling (lower case, plain decimals, no spaces), every value within bounds."""


def grammar_text() -> str:
    """The grammar with its bounds, for messages and the API's description."""
    parts = []
    for name, b in BOUNDS.items():
        head = f"{name}[:{b.what}]" if b.optional else f"{name}:{b.what}"
        parts.append(f"{head} ({b.what} in [{b.lo:g}, {b.hi:g}]{' s' if b.what == 'S' else ''})")
    return ", ".join(parts)


@dataclass(frozen=True)
class FaultPlan:
    """Faults to inject; every value within ``BOUNDS`` (else :class:`FaultSpecError`).

    ``desync``: one camera drops a frame and the pair goes out of step (a one-shot event live;
    in batch runs, repeated every ``desync_interval_s``). ``drop``: per-frame drop probability
    per camera. ``udp_loss``: per-datagram loss probability on the RSI link.
    ``deadtime_jitter_s``: the simulated controller's extra dead-time jitter (s; ``None``: not
    set, none added). ``stall_s``: both cameras deliver nothing for this long (a hung
    transport; once per call).
    """

    desync: bool = False
    drop: float = 0.0
    udp_loss: float = 0.0
    deadtime_jitter_s: float | None = None
    desync_interval_s: float = 60.0
    stall_s: float = 0.0

    def __post_init__(self) -> None:
        for b in BOUNDS.values():
            value = getattr(self, b.field)
            if value is not None and not b.lo <= value <= b.hi:
                raise FaultSpecError(
                    f"FaultPlan.{b.field} = {value!r}", f"must be within [{b.lo:g}, {b.hi:g}]"
                )

    @property
    def names(self) -> tuple[str, ...]:
        """The standing faults as specs (``stall`` is one-shot, not listed)."""
        out = []
        if self.desync:
            out.append("desync")
        if self.drop > 0.0:
            out.append(f"drop:{self.drop:g}")
        if self.udp_loss > 0.0:
            out.append(f"udp-loss:{self.udp_loss:g}")
        if self.deadtime_jitter_s is not None:
            out.append(f"deadtime-jitter:{self.deadtime_jitter_s:g}")
        return tuple(out)


def _number(part: str, text: str, b: FaultBound) -> float:
    try:
        value = float(text)
    except ValueError:
        raise FaultSpecError(f"fault {part!r}", f"{text!r} is not a number") from None
    if not b.lo <= value <= b.hi:  # NaN fails this too
        raise FaultSpecError(f"fault {part!r}", f"value must be within [{b.lo:g}, {b.hi:g}]")
    return value


def parse_faults(spec: str, base: FaultPlan | None = None) -> FaultPlan:
    """Parse a comma-separated fault list on top of ``base`` (empty string → ``base``).

    Lenient in spelling (case, spaces, ``1e-3``), strict in bounds; ``FAULT_SPEC_PATTERN``
    is the strict spelling of the same grammar.
    """
    plan = base if base is not None else FaultPlan()
    if len(spec) > MAX_SPEC_CHARS:
        raise FaultSpecError("fault specification", f"longer than {MAX_SPEC_CHARS} characters")
    for raw in spec.split(","):
        part = raw.strip()
        if not part:
            continue
        name, _, value = part.partition(":")
        name = name.strip().lower()
        b = BOUNDS.get(name)
        if b is None:
            raise FaultSpecError(f"unknown fault {name!r}", f"expected {grammar_text()}")
        update: dict[str, object] = {"desync": True} if name == "desync" else {}
        if value:
            update[b.field] = _number(part, value, b)
        elif not b.optional:
            needs = "a probability" if b.what == "P" else "seconds"
            raise FaultSpecError(f"fault {part!r}", f"needs {needs}, e.g. {b.example}")
        plan = replace(plan, **update)
    return plan
