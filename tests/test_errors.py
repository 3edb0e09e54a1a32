"""The product's errors: every one under ``JugglerError``; those that name a place
(``LocatedError``) compose ``where[, at]: problem`` themselves, keep the facts as attributes
and pickle as they were raised (to a worker process, from the runtime's process)."""

from __future__ import annotations

import importlib
import pickle
from pathlib import Path

import pytest

from core.errors import JugglerError, LocatedError

ROOT = Path(__file__).resolve().parents[1]
# the modules that define error classes
DEFINING = [
    "app.auth",
    "app.calibration",
    "app.config",
    "app.devices",
    "app.evaluation.predictors",
    "app.api.models",
    "app.recording.errors",
    "core.faults",
    "core.prediction._recorded",
    "core.vision._calibration",
    "hardware.cameras._frame",
    "hardware.rsi._codec",
]


def _subclasses(cls: type) -> set[type]:
    out = set(cls.__subclasses__())
    for sub in list(out):
        out |= _subclasses(sub)
    return out


for name in DEFINING:
    importlib.import_module(name)
LOCATED = sorted(_subclasses(LocatedError), key=lambda c: c.__qualname__)


def test_every_error_class_the_product_defines_is_under_the_root():
    """Any ``class …Error(`` in app, core or hardware subclasses ``JugglerError``."""
    defined = {
        line.split("class ", 1)[1].split("(", 1)[0]
        for package in ("app", "core", "hardware")
        for path in (ROOT / package).rglob("*.py")
        for line in path.read_text(encoding="utf-8").splitlines()
        if line.startswith("class ") and "Error(" in line and "BaseModel" not in line
    }  # (a response body's schema is no error)
    under = {c.__name__ for c in _subclasses(JugglerError)} | {"JugglerError"}
    assert defined - under == set() and len(LOCATED) >= 12


@pytest.mark.parametrize("cls", LOCATED, ids=lambda c: c.__name__)
def test_a_located_error_says_where_and_what_and_pickles_as_raised(cls):
    exc = cls("config file lab.toml", "not valid TOML")
    assert str(exc) == "config file lab.toml: not valid TOML"
    assert (exc.where, exc.problem, exc.at) == ("config file lab.toml", "not valid TOML", None)
    back = pickle.loads(pickle.dumps(exc))
    assert type(back) is cls and str(back) == str(exc) and back.where == exc.where


def test_the_finer_place_reads_as_each_class_says():
    from app.api.models import ThrowsFileError
    from app.calibration import CalibrationFileError
    from app.evaluation.predictors import TrajectoryFileError

    assert str(TrajectoryFileError(Path("a.csv"), "not a number", 7)) == "a.csv:7: not a number"
    assert (
        str(ThrowsFileError("t.json", "spin z: too fast", 2)) == "t.json: throw 2: spin z: too fast"
    )
    exc = CalibrationFileError("samples file s.csv", "NaN or infinity", 4)
    assert str(exc) == "samples file s.csv, line 4: NaN or infinity" and exc.line == 4
    assert str(pickle.loads(pickle.dumps(exc))) == str(exc)


def test_settings_errors_list_each_field_on_its_own_line():
    from app.config import SettingsError, load_settings

    with pytest.raises(SettingsError) as info:
        load_settings(None, {"robot.rsi.cycle_ms": 7, "controller.pid_kp": -1})
    text = str(info.value)
    assert text.startswith("invalid settings:\n  ") and info.value.where == "invalid settings"
    assert len(text.splitlines()) == 3 and "robot.rsi.cycle_ms" in text
    assert "got 7 (from command line)" in text


def test_a_recording_not_found_names_the_id():
    from app.recording.errors import RecordingNotFound

    exc = RecordingNotFound("20990101T000000Z")
    assert str(exc) == "no recording '20990101T000000Z'" and exc.recording_id == "20990101T000000Z"
    assert str(pickle.loads(pickle.dumps(exc))) == str(exc)
