"""``juggler evaluate predictors`` and ``juggler predict``: files, validation, end to end."""

import csv
import json

import numpy as np
import pytest

from app.cli import main
from app.evaluation.predictors import (
    TrajectoryFileError,
    measured_crossing,
    read_trajectory_csv,
    recorded_flights,
    resample,
)
from core.physics import FlightModel, find_impacts
from core.prediction import RecordedFlight, states_at
from core.settings import Settings
from core.throws import sample_throw

PER_N_KEYS = {
    "pos_rse_mean",
    "pos_rse_median",
    "pos_rse_std",
    "speed_rse_mean",
    "speed_rse_median",
    "speed_rse_std",
    "time_abs_mean",
    "time_abs_median",
}


def _write(path, text):
    path.write_text(text, encoding="utf-8")
    return path


# --- CSV validation ----------------------------------------------------------------------


def test_csv_with_and_without_header(tmp_path):
    a = _write(tmp_path / "a.csv", "t,x,y,z\n0,1,2,3\n0.1,1.1,2,2.9\n")
    b = _write(tmp_path / "b.csv", "0,1,2,3\n0.1,1.1,2,2.9\n")
    c = _write(tmp_path / "c.csv", "z_m,t_s,x_m,y_m\n3,0,1,2\n2.9,0.1,1.1,2\n")
    for f in (a, b, c):
        t, p = read_trajectory_csv(f)
        np.testing.assert_array_equal(t, [0.0, 0.1])
        np.testing.assert_array_equal(p, [[1, 2, 3], [1.1, 2, 2.9]])


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("t,x,y,z\n0,1,2,3\n0.1,1,2\n", r":3: expected 4 columns"),
        ("t,x,y,z\n0,1,2,3\n0.2,1,2,3\n0.1,1,2,3\n", r":4: time 0.1 does not increase"),
        ("t,x,y,z\n0,1,2,3\n0.1,1,nan,3\n", r":3: value is NaN"),
        ("t,x,y,z\n0,1,2,3\n0.1,1,abc,3\n", r":3: not a number"),
        ("t,x,y\n0,1,2\n", r":1: header .* lacks column\(s\) z"),
        ("t,x,y,z\n0,1,2,3\n", r"at least 2 samples"),
        ("# comment\n\n0,1,2,3\n0,1,2,3\n", r":4: time 0.0 does not increase"),
    ],
)
def test_csv_errors_name_the_line(tmp_path, text, match):
    f = _write(tmp_path / "bad.csv", text)
    with pytest.raises(TrajectoryFileError, match=match):
        read_trajectory_csv(f)


def test_missing_file_is_a_clear_error(tmp_path):
    with pytest.raises(TrajectoryFileError, match="cannot be read"):
        read_trajectory_csv(tmp_path / "nope.csv")


def test_resample_hits_the_rate():
    t = np.array([0.0, 0.011, 0.019, 0.031, 0.052])
    p = np.stack([t, 2 * t, 3 * t], axis=1)
    tt, pp = resample(t, p, 100.0)
    np.testing.assert_allclose(np.diff(tt), 0.01)
    np.testing.assert_allclose(pp, np.stack([tt, 2 * tt, 3 * tt], axis=1), atol=1e-12)


# --- recorded flights ----------------------------------------------------------------------


def _launcher_like_flight(rng, model, bounce=True):
    """A 180 Hz flight from a launcher across a table at z = 0.76 m, with a bounce."""
    s0 = np.array(
        [0.0, 0.0, 1.07, 4.2 + rng.normal(0, 0.1), rng.normal(0, 0.05), 1.9, 0.0, -80.0, 0.0]
    )
    t = np.cumsum(np.full(130, 1 / 180) + rng.normal(0, 2e-4, 130)) - 1 / 180
    s = states_at(s0, t, model)
    p = s[:, 0:3].copy()
    if bounce:
        hit = np.argmax(p[:, 2] < 0.78)
        p[hit:, 2] = 0.78 + (0.78 - p[hit:, 2]) * 0.8  # mirrored: a bounce
    return t, p + rng.normal(0, 0.001, p.shape), s0


def _data_dir(tmp_path, n=12):
    rng = np.random.default_rng(8)
    model = FlightModel.from_coefficients(0.45, 0.14)
    d = tmp_path / "data"
    d.mkdir()
    for k in range(n):
        t, p, _ = _launcher_like_flight(rng, model)
        with open(d / f"flight_{k:03d}.csv", "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["t_s", "x_m", "y_m", "z_m"])
            w.writerows(np.column_stack([t, p]).tolist())
    _write(d / "index.csv", "file,setting\nflight_000.csv,x\n")
    return d


def test_measured_crossing_is_accurate():
    rng = np.random.default_rng(1)
    model = FlightModel.from_coefficients(0.45, 0.14)
    t, p, s0 = _launcher_like_flight(rng, model, bounce=False)
    flight = RecordedFlight(t, p)
    for z in (0.85, 0.80):  # 2 cm above the lowest sample: still interpolated
        truth = measured_crossing(flight, z)
        assert truth is not None and truth.velocity[2] < 0
        assert truth.position[2] == z
        exact = find_impacts(s0[None, :], z, model, h=0.001)  # the noise-free path
        assert np.linalg.norm(truth.position - exact.states[0, 0:3]) < 0.003
        assert abs(truth.time - exact.dt[0]) < 0.002
        assert np.linalg.norm(truth.velocity - exact.states[0, 3:6]) < 0.05
    assert measured_crossing(flight, float(p[:, 2].min()) - 0.01) is None  # never extrapolated


def test_recorded_flights_cut_before_the_bounce(tmp_path):
    d = _data_dir(tmp_path, n=3)
    _write(d / "broken.csv", "t,x,y,z\n0,1,2,3\n0,1,2,3\n")
    _write(d / "short.csv", "t,x,y,z\n" + "".join(f"{k / 100},0,0,1\n" for k in range(6)))
    data = recorded_flights(d, 0.85, 60.0)
    flights = data.flights
    assert len(flights) == 3 and data.files == 5 and data.impact_height_m == 0.85
    assert data.skipped == [
        "broken.csv:3: time 0.0 does not increase (previous 0.0)",
        "short.csv: 3 samples before the bounce, need at least 8",
    ]
    assert 0.0005 < data.noise_std_m < 0.002  # the 1 mm the flights were made with
    for f in flights:
        m = f.measured
        assert np.all(m.t < m.truth.time)
        assert np.all(np.diff(m.t) > 0.8 / 60)
        assert np.all(m.p[:, 2] > 0.85 - 0.01)


# --- end to end ----------------------------------------------------------------------------


def _check_report(out, n_max, truth):
    rep = json.loads((out / "report.json").read_text())
    for key in (
        "throws",
        "rate_hz",
        "impact_height_m",
        "outliers",
        "cd_cm_fit",
        "per_n",
        "ttest_n15",
        "ms_per_measurement",
        "truth",
    ):
        assert key in rep
    assert rep["truth"] == truth
    assert set(rep["cd_cm_fit"]) >= {"C_D", "C_M"}
    assert rep["per_n"]["N"] == list(range(1, n_max + 1))
    for kind in ("linear", "ukf", "batch_fit"):
        assert set(rep["per_n"][kind]) >= PER_N_KEYS
        for key in PER_N_KEYS:
            assert len(rep["per_n"][kind][key]) == n_max
    assert set(rep["ttest_n15"]) >= {"position_p", "speed_p", "time_p"}
    assert set(rep["ms_per_measurement"]) == {"linear", "ukf"}
    assert (out / "figure.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with open(out / "errors.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert {r["predictor"] for r in rows} == {"linear", "ukf", "batch_fit"}
    assert max(int(r["n"]) for r in rows) <= n_max
    return rep


def test_evaluate_predictors_simulated_end_to_end(tmp_path, capsys):
    out = tmp_path / "ev"
    rc = main(
        [
            "evaluate",
            "predictors",
            "--throws",
            "15",
            "--n-max",
            "20",
            "--seed",
            "1",
            "--out",
            str(out),
            "--no-progress",
        ]
    )
    assert rc == 0
    rep = _check_report(out, 20, "simulator")
    assert rep["throws"] == 15
    assert rep["cd_cm_fit"]["C_D"] == pytest.approx(0.4903, rel=0.05)
    ukf = rep["per_n"]["ukf"]["pos_rse_median"][14]
    lin = rep["per_n"]["linear"]["pos_rse_median"][14]
    assert ukf < lin  # the shape of the paper's result, even on 15 throws
    assert rep["ttest_n15"]["speed_p"] < 0.05
    assert "15 throws" in capsys.readouterr().out
    # the learned priors are written and load back for `juggler predict --prior`
    from core.prediction import Prior

    for kind in ("ukf", "linear"):
        prior = Prior.from_json(json.loads((out / f"prior_{kind}.json").read_text()))
        assert prior.mean[3] < 0.0  # thrown towards the robot, along -x


def test_evaluate_predictors_on_recorded_data(tmp_path):
    d = _data_dir(tmp_path)
    out = tmp_path / "evd"
    rc = main(
        [
            "evaluate",
            "predictors",
            "--data",
            str(d),
            "--n-max",
            "20",
            "--out",
            str(out),
            "--no-progress",
        ]
    )
    assert rc == 0
    rep = _check_report(out, 20, "measured")
    assert rep["throws"] == 12 and rep["files"] == 12 and rep["skipped"] == []
    assert rep["impact_height_m"] == pytest.approx(0.78 + 0.02, abs=0.01)  # above the table
    assert rep["warnings"] and "priors learned from only 9 flights" in rep["warnings"][0]


def test_evaluate_predictors_bad_data_dir(tmp_path, capsys):
    rc = main(
        [
            "evaluate",
            "predictors",
            "--data",
            str(tmp_path / "none"),
            "--out",
            str(tmp_path / "o"),
            "--no-progress",
        ]
    )
    assert rc == 2
    assert "not a directory" in capsys.readouterr().err
    d = tmp_path / "d"
    d.mkdir()
    _write(d / "a.csv", "t,x,y,z\n0,1,2,3\n0,1,2,3\n")
    rc = main(
        ["evaluate", "predictors", "--data", str(d), "--out", str(tmp_path / "o"), "--no-progress"]
    )
    assert rc == 2
    err = capsys.readouterr().err
    assert "skipped a.csv:3: time" in err and "0 usable flights of 1" in err


def test_evaluate_juggling_is_registered_with_its_flags():
    from app.cli import build_parser

    args = build_parser().parse_args(
        [
            "evaluate",
            "juggling",
            "--throws",
            "3",
            "--bounces",
            "4",
            "--predictor",
            "linear",
            "--faults",
            "desync",
            "--seed",
            "2",
            "--out",
            "x",
            "--rendered",
            "--minutes",
            "1.5",
            "--set",
            "robot.rsi.cycle_ms=4",
        ]
    )
    assert (args.throws, args.bounces, args.predictor, args.minutes) == (3, 4, "linear", 1.5)
    assert args.rendered and args.set == ["robot.rsi.cycle_ms=4"]


def _throw_csv(tmp_path, header=True):
    s = Settings()
    rng = np.random.default_rng(4)
    model = FlightModel.from_settings(s.ball, s.air)
    th = sample_throw(rng, model, np.asarray(s.controller.target_m), 0.45)
    t = np.arange(0.0, 0.6, 1 / 120)
    p = states_at(th.state, t, model)[:, 0:3] + rng.normal(0, 0.0015, (t.size, 3))
    f = tmp_path / "throw.csv"
    lines = (["t,x,y,z"] if header else []) + [
        f"{a},{b},{c},{d}" for a, (b, c, d) in zip(t, p, strict=True)
    ]
    _write(f, "\n".join(lines) + "\n")
    return f, th, model


@pytest.mark.parametrize("predictor", ["ukf", "linear"])
def test_predict_command(tmp_path, predictor):
    f, th, model = _throw_csv(tmp_path)
    out = tmp_path / "pred.json"
    rc = main(
        [
            "predict",
            "--input",
            str(f),
            "--predictor",
            predictor,
            "--impact-height",
            "0.5",
            "--rate",
            "60",
            "--json",
            str(out),
        ]
    )
    assert rc == 0
    doc = json.loads(out.read_text())
    preds = doc["predictions"]
    assert len(preds) == 36  # 0.6 s resampled at 60 Hz
    for key in ("n", "t", "impact_position", "impact_velocity", "impact_time", "position_std"):
        assert key in preds[0]
    assert [p["n"] for p in preds] == list(range(1, 37))
    truth = find_impacts(th.state[None, :], 0.5, model, h=0.001)
    err = np.linalg.norm(np.array(preds[-1]["impact_position"]) - truth.states[0, 0:3])
    assert err < (0.01 if predictor == "ukf" else 0.06)  # the ballistic model misses drag
    assert preds[-1]["position_std"][0] < preds[0]["position_std"][0]


def test_predict_rejects_bad_files(tmp_path, capsys):
    f = _write(tmp_path / "bad.csv", "t,x,y,z\n0,0,0,1\n0.1,0,0\n")
    assert main(["predict", "--input", str(f), "--json", str(tmp_path / "o.json")]) == 2
    assert "bad.csv:3: expected 4 columns" in capsys.readouterr().err
    g, _, _ = _throw_csv(tmp_path, header=False)
    prior = _write(tmp_path / "prior.json", json.dumps({"mean": [0] * 9}))
    assert main(["predict", "--input", str(g), "--prior", str(prior)]) == 2
    assert "prior" in capsys.readouterr().err


@pytest.mark.slow
def test_quick_evaluation_meets_the_accuracy_goals(tmp_path):
    """The issue's goals on the 150-throw run (the 746-throw run is the CLI's default)."""
    out = tmp_path / "q"
    assert main(["evaluate", "predictors", "--quick", "--out", str(out), "--no-progress"]) == 0
    rep = json.loads((out / "report.json").read_text())
    per_n = rep["per_n"]
    j = 14
    assert per_n["ukf"]["pos_rse_median"][j] <= 0.5 * per_n["linear"]["pos_rse_median"][j]
    assert per_n["ukf"]["speed_rse_median"][j] <= per_n["linear"]["speed_rse_median"][j] / 3
    assert all(p < 0.05 for p in (rep["ttest_n15"][k] for k in ("position_p", "speed_p", "time_p")))
    for n in range(10, 41):
        ukf, fit = (
            per_n["ukf"]["pos_rse_median"][n - 1],
            per_n["batch_fit"]["pos_rse_median"][n - 1],
        )
        if ukf is not None and fit is not None:
            assert ukf <= 1.5 * fit


def test_offline_commands_take_any_impact_plane(tmp_path, capsys):
    """The robot's range (>= 0.2 m) bounds only the live setting: a recording's table can
    be at z = 0."""
    f, th, model = _throw_csv(tmp_path)
    out = tmp_path / "p.json"
    assert main(["predict", "--input", str(f), "--impact-height", "0.03", "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["impact_height_m"] == 0.03
    assert doc["predictions"][-1]["impact_position"][2] == pytest.approx(0.03)
    for bad in ("nan", "1e9"):
        assert main(["predict", "--input", str(f), "--impact-height", bad]) == 2
        assert "--impact-height must be a number" in capsys.readouterr().err
