"""The one fault grammar (core.faults): the parser, the REST schema's pattern and the bounds
table agree at every edge; the simulated controller takes the parsed plan."""

import re

import numpy as np
import pytest
from pydantic import ValidationError

from app.api.models import FaultIn
from core.faults import BOUNDS, FAULT_SPEC_PATTERN, FaultPlan, FaultSpecError, parse_faults
from core.settings import Settings
from hardware.sim import SimKukaController

PATTERN = re.compile(FAULT_SPEC_PATTERN)
DECIMALS = {"desync": 3}  # the pattern's precision per fault; 6 elsewhere


def _plain(value: float, decimals: int) -> str:
    """A plain decimal as a client writes it: no exponent, no trailing zeros."""
    text = f"{value:.{decimals}f}".rstrip("0").rstrip(".") if decimals else f"{value:.0f}"
    return "0" if text in ("", "-0") else text


def _accepted_by_parser(spec: str) -> bool:
    try:
        parse_faults(spec)
    except FaultSpecError:
        return False
    return True


def _accepted_by_api(spec: str) -> bool:
    try:
        FaultIn(spec=spec)
    except ValidationError:
        return False
    return True


def _edges() -> list[tuple[str, str, bool]]:
    out = []
    for name, b in BOUNDS.items():
        d = DECIMALS.get(name, 6)
        step = 10.0**-d
        out += [
            (name, _plain(b.lo, d), True),
            (name, _plain(b.hi, d), True),
            (name, _plain((b.lo + b.hi) / 2, d), True),
            (name, _plain(b.lo - step, d), False),
            (name, _plain(b.hi + step, d), False),
        ]
    return out


@pytest.mark.parametrize(("name", "value", "ok"), _edges())
def test_every_bound_edge_is_the_same_for_parser_pattern_and_api(name, value, ok):
    spec = f"{name}:{value}"
    assert _accepted_by_parser(spec) is ok
    assert bool(PATTERN.fullmatch(spec)) is ok
    assert _accepted_by_api(spec) is ok
    if ok:
        assert getattr(parse_faults(spec), BOUNDS[name].field) == float(value)


def test_random_values_are_accepted_by_the_pattern_exactly_when_the_parser_accepts():
    rng = np.random.default_rng(17)
    for name, b in BOUNDS.items():
        d = DECIMALS.get(name, 6)
        width = b.hi - b.lo
        for v in rng.uniform(b.lo - 0.2 * width, b.hi + 0.2 * width, 300):
            spec = f"{name}:{_plain(float(v), int(rng.integers(0, d + 1)))}"
            assert bool(PATTERN.fullmatch(spec)) == _accepted_by_parser(spec), spec


def test_the_api_names_the_spec_and_the_bound():
    with pytest.raises(ValidationError) as err:
        FaultIn(spec="desync,udp-loss:0.6")
    msg = err.value.errors()[0]["msg"]
    assert "'udp-loss:0.6'" in msg and "[0, 0.5]" in msg
    with pytest.raises(ValidationError, match="unknown fault 'lag'.*deadtime-jitter:S"):
        FaultIn(spec="lag:1")
    with pytest.raises(ValidationError, match="'stall': needs seconds, e.g. stall:1.0"):
        FaultIn(spec="stall")
    # the parser is lenient in spelling only; the API asks for the documented spelling
    assert parse_faults("Drop: 1e-2").drop == 0.01
    with pytest.raises(ValidationError, match="write it as documented"):
        FaultIn(spec="Drop: 1e-2")


def test_a_plan_out_of_bounds_cannot_be_built():
    for name, b in BOUNDS.items():
        with pytest.raises(FaultSpecError, match=rf"FaultPlan\.{b.field} = .*\[{b.lo:g}, "):
            FaultPlan(**{b.field: b.hi * 2 + 1})
        assert getattr(FaultPlan(**{b.field: b.hi}), b.field) == b.hi, name
    with pytest.raises(FaultSpecError):
        FaultPlan(drop=float("nan"))


def test_parsing_layers_on_a_base_plan():
    plan = parse_faults("drop:0.01,udp-loss:0.02")
    plan = parse_faults("deadtime-jitter:0.005,desync:30", plan)
    assert plan == FaultPlan(True, 0.01, 0.02, 0.005, 30.0)
    assert plan.names == ("desync", "drop:0.01", "udp-loss:0.02", "deadtime-jitter:0.005")
    assert parse_faults("", plan) is plan


def test_the_simulated_controller_takes_the_plan():
    ctrl = SimKukaController(Settings(), np.random.default_rng(0), parse_faults("udp-loss:0.5"))
    assert ctrl.faults.udp_loss == 0.5
    assert SimKukaController(Settings(), np.random.default_rng(0)).faults == FaultPlan()
