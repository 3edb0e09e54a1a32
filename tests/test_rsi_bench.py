from app.benchmarks import rsi as rsi_bench
from core.settings import Settings


def test_bench_measurement_runs_under_load_and_reports_every_figure():
    s = Settings()
    rsi = s.robot.rsi.model_copy(update={"cycle_ms": 4, "correction": "joint"})
    s = s.model_copy(update={"robot": s.robot.model_copy(update={"rsi": rsi})})
    r = rsi_bench._measure(s, "process", 1.5)
    assert r["link_up_at_end"] and r["stop_reason"] is None and r["correction"] == "joint"
    assert r["cycles"] > 150 and r["responder_cycles"] > 150  # ~375 at 4 ms on an idle machine
    # every malformed datagram in the robot's stream was refused, or superseded unread by a
    # newer datagram of the robot's
    assert r["malformed_sent"] > 20
    assert r["malformed_survived"] + r["superseded"] >= r["malformed_sent"]
    assert r["malformed_survived"] > 0
    assert 0.0 < r["reply_us_p50"] <= r["reply_us_p99"] <= r["reply_us_p999"] <= r["reply_us_max"]
    # the spoofer on the pinned address: ignored, never answered, never the session
    assert r["spoofed"] > 40 and r["foreign_ignored"] >= r["spoofed"] - 1
    assert r["spoof_answered"] == 0 and r["peer_kept"]
    assert r["load"]["vision_frames"] > 0 and r["load"]["ukf_updates"] > 0
    assert not any(k.endswith("_error") for k in r["load"]), r["load"]
    startup = rsi_bench._startup(s, None, 1)
    assert len(startup) == 1 and startup[0] > 0.0
    su = {"idle_median": startup[0], "loaded_median": startup[0]}
    result = {
        "cycle_ms": 4,
        "responder": "process",
        **r,
        "joint": r,
        "thread_responder": r,
        "flood": {**r, "flood_sent": 10},
        "startup_s": {"realtime": su},
    }
    line = rsi_bench.summary(result)
    assert "late" in line and "peer kept: True" in line and "start-up" in line
