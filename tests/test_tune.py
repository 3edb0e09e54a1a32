"""``juggler tune``: a tiny study end to end, its TOML loadable with --config, resumable."""

import json

import optuna
import pytest

from app.cli import build_parser, main
from app.config import load_settings
from app.evaluation.tuning import tunables, with_values
from core.settings import Settings


def test_tiny_study_writes_loadable_settings_and_resumes(tmp_path):
    out = tmp_path / "tune"
    argv = ["tune", "--throws", "2", "--bounces", "2", "--validate", "2", "--out", str(out)]
    assert main([*argv, "--trials", "2"]) == 0
    rep = json.loads((out / "report.json").read_text())
    assert rep["trials"] == 2 and rep["trials_this_run"] == 2
    assert rep["faults"] == ["drop:0.01", "udp-loss:0.01"]
    names = {t.name for t in tunables(Settings())}
    assert set(rep["best"]["params"]) == names == set(rep["defaults"]["params"])
    assert rep["defaults"]["objective"] is not None  # trial 0 is the defaults
    for label in ("defaults", "tuned"):
        v = rep["validation"][label]
        assert v["throws"] == 2 and 0 <= v["caught"] <= 2 and 0 <= v["mean_bounces"] <= 2
    assert (out / "history.png").read_bytes()[:4] == b"\x89PNG"
    tuned = load_settings(out / "best.toml")  # the --config file
    for name, value in rep["best"]["params"].items():
        section, field = name.split(".")
        assert getattr(getattr(tuned, section), field) == pytest.approx(value)
    # again with more trials: the study continues where it stopped
    assert main([*argv, "--trials", "3"]) == 0
    rep = json.loads((out / "report.json").read_text())
    assert rep["trials"] == 3 and rep["trials_this_run"] == 1
    study = optuna.load_study(study_name="juggler-tune", storage=f"sqlite:///{out / 'study.db'}")
    assert len(study.trials) == 3


def test_tuned_values_stay_inside_the_settings_bounds():
    s = Settings()
    space = tunables(s)
    low = with_values(s, {t.name: t.low for t in space})
    high = with_values(s, {t.name: t.high for t in space})
    assert low.controller.pid_kp == 0.0 and high.predictor.ukf_process_std == 3.0
    linear = s.model_copy(update={"predictor": s.predictor.model_copy(update={"kind": "linear"})})
    assert "predictor.linear_process_std" in {t.name for t in tunables(linear)}


def test_tune_refuses_bad_arguments(tmp_path, capsys):
    with pytest.raises(SystemExit):
        build_parser().parse_args(["tune", "--trials", "0"])
    assert main(["tune", "--faults", "drop:9", "--out", str(tmp_path)]) == 2
    assert "--faults" in capsys.readouterr().err
