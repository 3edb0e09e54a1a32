"""``juggler replay`` and ``juggler export`` on recordings of simulated throws."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from app.cli import main
from app.evaluation.predictors import read_trajectory_csv
from app.recording.channels import DERIVED_CHANNELS, RECORDED_CHANNELS
from app.recording.writer import Recorder
from core.physics import FlightModel
from core.prediction import ImpactPrediction, bounce_prior, make_predictor, measure_throw
from core.settings import RecordingSettings, Settings
from core.throws import sample_throw

from .conftest import record_batch_run

THROWS = 3
RECORDED_AND_DERIVED = {**RECORDED_CHANNELS, **DERIVED_CHANNELS}


def _prediction_payload(throw_id: int, kind: str, out) -> dict:
    if isinstance(out, ImpactPrediction):
        return {
            "throw_id": throw_id,
            "predictor": kind,
            "n": out.n,
            "ok": True,
            "reason": None,
            "position": out.position,
            "velocity": out.velocity,
            "time": out.time,
            "cov": out.cov.ravel(),
        }
    return {
        "throw_id": throw_id,
        "predictor": kind,
        "n": out.n,
        "ok": False,
        "reason": out.reason,
        "position": None,
        "velocity": None,
        "time": None,
        "cov": None,
    }


def record_simulated_run(folder: Path, kind: str = "linear") -> tuple[Path, dict[int, np.ndarray]]:
    """Record THROWS simulated throws with live predictions, the last one followed by an
    upward flight after its catch; returns the file and each throw's measurements (K, 4)."""
    settings = Settings()
    model = FlightModel.from_settings(settings.ball, settings.air)
    z_i = settings.controller.impact_height_m
    rng = np.random.default_rng(0)
    std = settings.predictor.measurement_std_m
    cov = np.eye(3).ravel() * std**2
    rec = Recorder(RecordingSettings(dir=folder, flush_interval_s=0.05), settings)
    rec.start()
    measured: dict[int, list] = {}
    try:
        rec.begin_run({"predictor": kind})
        rec.record("/params", 0.1, {"params": {"impact_height_m": z_i, "predictor": kind}})
        for k in range(THROWS):
            throw_id, t0 = k + 1, 1.0 + 3.0 * k
            flight = measure_throw(
                sample_throw(rng, model, np.array(settings.controller.target_m), z_i),
                model,
                z_i,
                rng,
            )
            live = make_predictor(kind, settings)
            rec.record("/throw", t0, {"throw_id": throw_id, "event": "start", "bounces": 0})
            rows = []
            for t, p in zip(flight.t + t0, flight.p, strict=True):
                rec.record(
                    "/measurement",
                    t,
                    {"throw_id": throw_id, "p": p, "cov": cov, "residual_px": 0.2},
                )
                rec.record(
                    "/prediction",
                    t,
                    _prediction_payload(
                        throw_id, kind, live.update(float(t), p, cov.reshape(3, 3))
                    ),
                )
                rows.append([t, *p])
            t_catch = float(flight.t[-1] + t0 + 0.01)
            rec.record("/throw", t_catch, {"throw_id": throw_id, "event": "caught", "bounces": 1})
            if k == THROWS - 1:  # an upward flight after the catch, predicted from the hit
                times = t_catch + 0.02 + np.arange(30) / 60.0
                dt = times - times[0]
                up = np.column_stack([0.5 + 0 * dt, 0 * dt, 0.46 + 3.0 * dt - 4.905 * dt**2])
                up += rng.normal(0.0, std, up.shape)
                live.reset(bounce_prior(up[0], np.array([0.0, 0.0, 3.0]), None, settings))
                for t, p in zip(times, up, strict=True):
                    rec.record(
                        "/measurement",
                        t,
                        {"throw_id": throw_id, "p": p, "cov": cov, "residual_px": 0.2},
                    )
                    rec.record(
                        "/prediction",
                        t,
                        _prediction_payload(
                            throw_id, kind, live.update(float(t), p, cov.reshape(3, 3))
                        ),
                    )
                    rows.append([t, *p])
            measured[throw_id] = np.array(rows)
        rec.end_run()
    finally:
        rec.stop()
    (path,) = folder.glob("*.mcap")
    return path, measured


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    return record_simulated_run(tmp_path_factory.mktemp("rec"))


def test_replay_with_the_live_predictor_reproduces_the_live_predictions(recording, tmp_path):
    path, _ = recording
    out = tmp_path / "replay.json"
    assert main(["replay", str(path), "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    assert (result["predictor"], result["live_predictor"]) == ("linear", "linear")
    assert result["throws"] == THROWS and result["flights"] == THROWS + 1
    assert result["compared_flights"] == THROWS + 1 and result["complete"]
    first = [f for f in result["flight_results"] if f["flight"] == 0]
    for f in first:
        assert f["like_for_like"] and f["compared"] == f["live_predictions"] > 10
        # equal up to the recording's 1 ns time resolution (felt most at n = 2)
        assert f["max_dx_m"] < 1e-5 and f["max_dt_s"] < 1e-6
    assert result["max_final_dx_m"] < 1e-7 and result["max_final_dt_s"] < 1e-8
    (after,) = [f for f in result["flight_results"] if f["flight"] == 1]
    assert not after["like_for_like"] and after["replay_predictions"] > 10
    # started from a prior built from the first two measurements, yet it ends near the live one
    assert after["final_dx_m"] < 0.02


def test_replay_with_the_other_predictor_differs_but_agrees_roughly(recording, tmp_path, capsys):
    path, _ = recording
    assert main(["replay", str(path), "--predictor", "ukf", "--json", "-"]) == 0
    captured = capsys.readouterr()
    result = json.loads(captured.out)
    assert "replay:" in captured.err  # the summary goes to stderr when JSON goes to stdout
    assert result["predictor"] == "ukf" and result["live_predictor"] == "linear"
    assert 1e-4 < result["max_final_dx_m"] < 0.1
    assert result["median_final_dt_s"] < 0.02


def test_the_summary_reports_first_flights_and_flights_after_a_hit_apart(recording, capsys):
    path, _ = recording
    assert main(["replay", str(path), "--predictor", "ukf", "--json", "-"]) == 0
    captured = capsys.readouterr()
    result = json.loads(captured.out)
    flights = result["flight_results"]
    after = [f["final_dx_m"] for f in flights if not f["like_for_like"]]
    first = [f["final_dx_m"] for f in flights if f["like_for_like"]]
    assert result["after_hit_compared_flights"] == len(after) == 1
    assert result["after_hit_max_final_dx_m"] == max(after)
    assert result["max_final_dx_m"] == max(first)
    lines = captured.err.splitlines()
    # each figure of a flight line is in the summary line of its group
    (after_line,) = [line for line in lines if line.startswith("  after a hit")]
    assert f"max {1e3 * max(after):.2f} mm" in after_line
    (first_line,) = [line for line in lines if line.startswith("  first flights")]
    assert f"max {1e3 * max(first):.2f} mm" in first_line
    assert sum("(after a hit)" in line for line in lines) == len(after)


def test_a_recording_with_monotonic_log_times_still_replays_exports_and_lists(tmp_path):
    """Recordings made before log times became the wall clock: no t_mono, the log time is
    the run's clock (tests/data/README.md)."""
    import shutil

    from app.recording.reader import load_recording
    from app.recording.store import RecordingStore

    old = Path(__file__).parent / "data" / "recording-monotonic-log-times.mcap"
    loaded = load_recording(old, ["/measurement"])
    times = [t for _, t, _ in loaded.messages]
    assert 0.5 < times[0] < times[-1] < 2.2  # run seconds, not 1970 epoch seconds
    assert all("t_mono" not in p for _, _, p in loaded.messages)

    out = tmp_path / "replay.json"
    assert main(["replay", str(old), "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["throws"] == 1 and result["compared_flights"] == 2
    # the predictor re-run on the old file: the same impact to well under a millimetre (not
    # to 10 µm as for a fresh recording: the UKF's priors have changed since it was made)
    assert result["max_final_dx_m"] < 1e-3
    assert main(["export", str(old), "--csv", str(tmp_path / "csv")]) == 0
    (csv,) = (tmp_path / "csv").glob("*.csv")
    t, _ = read_trajectory_csv(csv)
    np.testing.assert_array_equal(t, times[: len(t)])

    folder = tmp_path / "folder"
    folder.mkdir()
    shutil.copy(old, folder / "20261216T022827Z.mcap")
    (info,) = RecordingStore(folder).list()
    assert (info.throws, info.bounces, info.recovered) == (1, 1, False)


def test_export_writes_each_throw_as_a_csv_predict_can_read(recording, tmp_path):
    path, measured = recording
    out = tmp_path / "csv"
    assert main(["export", str(path), "--csv", str(out)]) == 0
    files = sorted(out.glob("*.csv"))
    assert [f.name for f in files] == [f"{path.stem}_throw{i:04d}.csv" for i in (1, 2, 3)]
    assert files[0].read_text().splitlines()[0] == "t,x,y,z"
    for f, throw_id in zip(files, (1, 2, 3), strict=True):
        t, p = read_trajectory_csv(f)
        rows = measured[throw_id]
        np.testing.assert_array_equal(t, rows[:, 0])  # each message's t_mono, exactly
        np.testing.assert_array_equal(p, rows[:, 1:])
    assert (
        main(
            [
                "predict",
                "--input",
                str(files[0]),
                "--predictor",
                "linear",
                "--json",
                str(tmp_path / "p.json"),
            ]
        )
        == 0
    )


def test_a_cut_off_recording_replays_up_to_the_cut(recording, tmp_path, capsys):
    path, _ = recording
    cut = tmp_path / "cut.mcap"
    data = path.read_bytes()
    cut.write_bytes(data[: len(data) * 2 // 3])
    assert main(["replay", str(cut), "--json", "-"]) == 0
    captured = capsys.readouterr()
    assert "cut off" in captured.err
    result = json.loads(captured.out)
    assert not result["complete"] and 1 <= result["throws"] <= THROWS


def test_bad_inputs_exit_2_with_a_message_naming_the_problem(tmp_path, capsys, recording):
    missing = tmp_path / "missing.mcap"
    assert main(["replay", str(missing)]) == 2
    assert f"{missing}: not found" in capsys.readouterr().err
    text = tmp_path / "notes.mcap"
    text.write_text("not a recording")
    assert main(["export", str(text), "--csv", str(tmp_path / "o")]) == 2
    assert "not an MCAP file" in capsys.readouterr().err

    rec = Recorder(RecordingSettings(dir=tmp_path / "empty", keep_empty=True), Settings())
    rec.start()
    rec.begin_run({})
    rec.record("/mode", 0.1, {"mode": "waiting", "reason": "armed"})
    rec.stop()
    (empty,) = (tmp_path / "empty").glob("*.mcap")
    assert main(["replay", str(empty)]) == 2
    assert "no usable /measurement" in capsys.readouterr().err

    path, _ = recording
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert main(["export", str(path), "--csv", str(blocker)]) == 2
    assert "is not a folder" in capsys.readouterr().err


def test_a_simulated_throw_records_replays_and_exports(tmp_path):
    """The closed loop on the batch simulator, recorded by the real recorder."""
    from app.recording.reader import load_recording
    from app.recording.store import RecordingStore

    rec = record_batch_run(tmp_path / "rec", seed=1, until_s=3.0, label="batch")
    assert rec.stats.dropped == rec.stats.invalid == rec.stats.rejected == 0
    store = RecordingStore(tmp_path / "rec")
    (info,) = store.list()
    assert info.throws == 1 and not info.recovered
    path = store.path(info.id)
    topics = {c for c, _, _ in load_recording(path, [*RECORDED_AND_DERIVED]).messages}
    # the channels the loop records today, and the scene derived from them
    assert {
        "/camera/left/detection",
        "/camera/right/detection",
        "/measurement",
        "/prediction",
        "/controller",
        "/mode",
        "/throw",
        "/scene",
    } <= topics

    out = tmp_path / "replay.json"
    assert main(["replay", str(path), "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    (first,) = [f for f in result["flight_results"] if f["like_for_like"]]
    assert first["compared"] > 10 and first["max_dx_m"] < 1e-5
    assert main(["export", str(path), "--csv", str(tmp_path / "csv")]) == 0
    (csv,) = (tmp_path / "csv").glob("*.csv")
    assert read_trajectory_csv(csv)[0].size == first["measurements"] + sum(
        f["measurements"] for f in result["flight_results"] if not f["like_for_like"]
    )
