import argparse
import json

import numpy as np
import pytest

from app.commands import calibrate_deadtime
from core.kinematics import analyse_step, summarise_steps
from core.settings import Settings
from hardware.rsi.experiment import run_deadtime_batch


def _settings(cycle_ms: int) -> Settings:
    s = Settings()
    rsi = s.robot.rsi.model_copy(update={"cycle_ms": cycle_ms})
    return s.model_copy(update={"robot": s.robot.model_copy(update={"rsi": rsi})})


def test_analysis_of_an_ideal_step_is_exact_between_samples():
    # constant acceleration from onset 41.3 ms to the mid-point, then braking: triangle profile
    a, stroke, onset = 30.0, 0.05, 0.0413
    t_half = np.sqrt(stroke / a)
    t = np.arange(-0.05, 0.3, 0.012) + 0.0047
    tau = np.clip(t - onset, 0.0, None)
    z = np.where(
        tau < t_half,
        0.5 * a * tau**2,
        stroke - 0.5 * a * np.clip(2 * t_half - tau, 0.0, None) ** 2,
    )
    r = analyse_step(t, 0.45 + z, 0.0)
    assert r.dead_time_s == pytest.approx(onset, abs=1e-4)
    assert r.t0_s == pytest.approx(onset + t_half, abs=0.006)  # half a 12 ms cycle
    assert r.stroke_m == pytest.approx(stroke)


def test_analysis_without_motion_or_bad_input():
    t = np.arange(0, 0.3, 0.012)
    r = analyse_step(t, np.full(t.size, 0.45), 0.05)
    assert np.isnan(r.dead_time_s) and np.isnan(r.t0_s)
    assert summarise_steps([r]).count == 0
    with pytest.raises(ValueError, match="need equal 1-D arrays"):
        analyse_step(t[:3], t[:3], 0.0)


@pytest.mark.parametrize("cycle_ms", [12, 4])
def test_experiment_recovers_the_simulated_dead_time_and_t0_within_one_cycle(cycle_ms):
    s = _settings(cycle_ms)
    result, controller = run_deadtime_batch(s, 12, 0.05, np.random.default_rng(7))
    cycle = cycle_ms * 1e-3
    truth = controller.command_log()
    ups = [c for c in truth if c.target[2] > s.work_zone.home_m[2] + 0.01]
    downs = [c for c in truth if c.target[2] <= s.work_zone.home_m[2] + 0.01]
    assert len(result.up) == len(ups) == 12 and len(result.down) == len(downs) == 12
    for r, c in zip(result.up, ups, strict=True):
        assert abs(r.dead_time_s - (c.t_onset - c.t_received)) < cycle
        assert abs(r.t0_s - (c.t_peak - c.t_received)) < cycle
    for r, c in zip(result.down, downs, strict=True):
        assert abs(r.dead_time_s - (c.t_onset - c.t_received)) < cycle
    st = result.up_stats
    assert abs(st.dead_time_mean_s - s.robot.dead_time_s) < cycle
    # the dead time varies per command (uniform ± jitter: std ≈ jitter / √3)
    assert 0.3 * s.robot.dead_time_jitter_s < st.dead_time_std_s < s.robot.dead_time_jitter_s
    assert st.dead_time_max_s - st.dead_time_min_s <= 2 * s.robot.dead_time_jitter_s + cycle
    true_t0 = np.mean([c.t_peak - c.t_received for c in ups])
    assert abs(st.t0_mean_s - true_t0) < cycle


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser()
    sub = p.add_subparsers(dest="command", required=True)
    cal = sub.add_parser("calibrate").add_subparsers(dest="what", required=True)
    calibrate_deadtime.register(cal)
    return p


def test_cli_live_over_udp_writes_json(tmp_path, capsys):
    out = tmp_path / "dt.json"
    args = _parser().parse_args(
        [
            "calibrate",
            "deadtime",
            "--cycle-ms",
            "4",
            "--steps",
            "2",
            "--json",
            str(out),
            "--set",
            "robot.rsi.timeout_cycles=1000",
        ]  # a stalled test machine is not the point
    )
    assert args.handler(args) == 0
    d = json.loads(out.read_text())
    assert d["cycle_ms"] == 4 and d["steps"] == 2
    # live on a shared machine: the simulated 40 ± 5 ms, plus a cycle or two when a reply
    # goes stale (exact recovery is tested on virtual time above)
    assert 0.035 - 0.004 < d["dead_time_median_s"] < 0.045 + 0.012
    assert d["dead_time_median_s"] < d["t0_median_s"] < 0.15
    assert "dead time" in capsys.readouterr().out


def test_cli_refuses_a_real_robot_without_consent(capsys):
    args = _parser().parse_args(
        [
            "calibrate",
            "deadtime",
            "--set",
            "robot.controller=kuka",
            "--set",
            "camera_rig.source=none",
        ]
    )
    assert args.handler(args) == 2
    assert "--yes-move-the-robot" in capsys.readouterr().err
