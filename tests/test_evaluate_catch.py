"""``juggler evaluate catch`` end to end, and sweeps on a Dask cluster giving the same
results as one process (the suite's one LocalCluster)."""

import csv
import json

import numpy as np
import pytest

from app.cli import build_parser, main
from app.evaluation.catch import CatchTask, catch_task, load_flights, place_flights
from app.evaluation.cluster import ClusterError, Sweep, task_seed
from app.evaluation.juggling import juggle_task, juggle_tasks
from core.physics import FlightModel
from core.prediction import states_at
from core.settings import Settings

MODEL = FlightModel.from_coefficients(0.49, 0.14)


def _write_flights(d, n, seed=0):
    """``n`` launcher-like flights (180 Hz, 1 mm noise, some spin), one CSV each."""
    rng = np.random.default_rng(seed)
    d.mkdir(exist_ok=True)
    for k in range(n):
        s0 = np.array(
            [0.0, 0.0, 1.07, 4.0 + 0.3 * rng.random(), rng.normal(0, 0.05), 1.9,
             0.0, rng.normal(-60.0, 30.0), 0.0]
        )  # fmt: skip
        t = np.cumsum(np.full(115, 1 / 180) + rng.normal(0, 2e-4, 115))
        t -= t[0]
        p = states_at(s0, t, MODEL, h=0.001)[:, 0:3] + rng.normal(0, 0.001, (t.size, 3))
        with open(d / f"launch_{k:03d}.csv", "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["t_s", "x_m", "y_m", "z_m"])
            w.writerows(np.column_stack([t, p]).tolist())
    return d


def test_catch_end_to_end(tmp_path):
    d = _write_flights(tmp_path / "data", 3)
    (d / "broken.csv").write_text("t,x,y,z\n0,1,2,3\nzero,1,2,3\n")
    (d / "index.csv").write_text("file,setting\nlaunch_000.csv,x\n")  # not a flight
    (d / "rising.csv").write_text(
        "t,x,y,z\n" + "".join(f"{k / 100},0,0,{k / 100}\n" for k in range(20))
    )
    out = tmp_path / "out"
    rc = main(
        ["evaluate", "catch", "--trajectories", str(d), "--predictor", "ukf", "--out", str(out),
         "--json", str(tmp_path / "r.json")]
    )  # fmt: skip
    assert rc == 0
    rep = json.loads((tmp_path / "r.json").read_text())
    assert rep == json.loads((out / "report.json").read_text())
    assert rep["flights"] == 5 and rep["used"] == 3
    skipped = {s["file"]: s["reason"] for s in rep["skipped"]}
    assert skipped["broken.csv"].startswith("line 3: not a number")
    assert "falls only" in skipped["rising.csv"]
    assert set(rep["caught"]) == {"ukf"} and rep["caught"]["ukf"] >= 2
    miss = rep["miss_distance_m"]["ukf"]
    assert miss["count"] == 3 and miss["median"] < 0.03
    assert rep["predictors"]["ukf"]["plan_time_error_abs_s"]["median"] < 0.01
    assert set(rep["data_plane_per_flight_m"]) == {f"launch_{k:03d}.csv" for k in range(3)}
    assert (out / "figure.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with open(out / "flights.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 3 and {r["contact"] for r in rows} <= {
        "measured path",
        "model flight",
        "none",
    }


def test_catch_refuses_what_it_cannot_use(tmp_path, capsys):
    assert main(["evaluate", "catch", "--trajectories", str(tmp_path / "none")]) == 2
    assert "not a directory" in capsys.readouterr().err
    d = _write_flights(tmp_path / "d", 1)
    assert main(["evaluate", "catch", "--trajectories", str(d), "--impact-height", "nan"]) == 2
    assert "finite" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        build_parser().parse_args(
            [
                "evaluate",
                "catch",
                "--trajectories",
                "x",
                "--workers",
                "2",
                "--scheduler",
                "tcp://a:1",
            ]
        )
    with pytest.raises(SystemExit):
        build_parser().parse_args(["evaluate", "juggling", "--workers", "0"])


def test_an_unreachable_scheduler_is_a_clear_error():
    with pytest.raises(ClusterError, match="cannot use tcp://127.0.0.1:9"):
        with Sweep(scheduler="tcp://127.0.0.1:9", connect_timeout_s=1.0):
            pass


def test_task_seeds_are_fixed_per_task_and_independent():
    assert task_seed(0, 3) == task_seed(0, 3)
    seeds = {task_seed(s, i) for s in range(3) for i in range(100)}
    assert len(seeds) == 300


def test_two_workers_give_the_results_of_one_process(tmp_path):
    """Per-task seeds: juggling throws and recorded-flight catches come out the same on a
    2-worker LocalCluster as in this process, whatever worker ran which task."""
    settings = Settings()
    throws = juggle_tasks(settings, [None] * 4, 2, seed=11)
    flights, _, _ = load_flights(_write_flights(tmp_path / "d", 2, seed=3))
    placed, _ = place_flights(flights, settings, None)
    catches = [CatchTask(settings, fl, task_seed(5, i)) for i, fl in enumerate(placed)]
    local = Sweep(progress=False)
    one = (local.map(juggle_task, throws, "throws"), local.map(catch_task, catches, "flights"))
    with Sweep(workers=2, progress=False) as sweep:
        assert sweep.worker_count == 2
        two = (sweep.map(juggle_task, throws, "throws"), sweep.map(catch_task, catches, "flights"))
    assert [r.outcome.bounces for r in one[0]] == [r.outcome.bounces for r in two[0]]
    for a, b in zip(one[0], two[0], strict=True):
        assert a.outcome.first_hit.t == b.outcome.first_hit.t
        np.testing.assert_array_equal(
            a.outcome.first_hit.velocity_out, b.outcome.first_hit.velocity_out
        )
        assert (a.sim_s, a.style, a.injected) == (b.sim_s, b.style, b.injected)
    assert one[1] == two[1]
