import json

import pytest

from app.api.models import ThrowIn, ThrowsFileError
from app.cli import build_parser
from app.evaluation.juggling import load_throws, run

REPORT_KEYS = {
    "throws",
    "caught",
    "reached_bounces",
    "bounces",
    "predictor",
    "sim_seconds",
    "wall_seconds",
    "rsi_late_replies",
    "faults_injected",
    "faults_recovered",
    "drops_by_cause",
}


def _args(*argv):
    return build_parser().parse_args(["evaluate", "juggling", *argv])


def test_small_evaluation_writes_the_report(tmp_path):
    throws = [
        {"position": [3.0, 0.1, 1.3], "velocity": [-3.3, -0.1, 3.1], "spin": [0, -20, 0]},
        {"position": [2.6, -0.2, 1.2], "velocity": [-2.9, 0.25, 3.0]},
    ]
    path = tmp_path / "throws.json"
    path.write_text(json.dumps(throws))
    out = tmp_path / "out"
    assert (
        run(
            _args(
                "--throws-file",
                str(path),
                "--bounces",
                "3",
                "--faults",
                "drop:0.02",
                "--out",
                str(out),
                "--seed",
                "1",
            )
        )
        == 0
    )
    report = json.loads((out / "report.json").read_text())
    assert REPORT_KEYS <= set(report)
    assert report["throws"] == 2 and len(report["bounces"]) == 2
    assert report["caught"] >= 1 and report["reached_bounces"] >= 1
    assert all(0 <= b <= 3 for b in report["bounces"])
    assert report["predictor"] == "ukf" and report["faults"] == ["drop:0.02"]
    assert report["faults_injected"].get("drop", 0) >= 1
    assert report["faults_recovered"]["drop"] == report["faults_injected"]["drop"]
    assert report["sim_seconds"] > 0 and report["wall_seconds"] > 0
    assert sum(report["drops_by_cause"].values()) == report["throws"] - report["reached_bounces"]


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ("not json", "not valid JSON"),
        ("[]", "no throws in it"),
        ('[{"position": [1, 2], "velocity": [0, 0, 0]}]', "throw 0: position z: Field required"),
        ('[{"position": [1, 2, 1], "velocity": [0, "x", 0]}]', "throw 0: velocity y: "),
        ('[{"position": [1, 2, 1], "velocity": [0, 0, 1]}, 5]', "throw 1: expected an object"),
        # the API's bounds: release height, speed and spin per axis
        ('[{"position": [1, 2, 4], "velocity": [0, 0, 1]}]', "throw 0: position z: .* 3"),
        ('[{"position": [1, 2, 1], "velocity": [0, 0, 16]}]', "throw 0: velocity z: .* 15"),
        ('[{"position": [1, 2, 1], "velocity": [0, 0, 1], "spin": [0, 601, 0]}]', "spin y: .*600"),
        (
            '[{"position": [1, 2, 1], "velocity": [0, 0, 1], "spin": [NaN, 0, 0]}]',
            "spin x: .*finite",
        ),
        ('[{"position": [1, 2, 1], "velocity": [0, 0, 1], "sping": [0, 0, 0]}]', "throw 0: sping"),
    ],
)
def test_bad_throws_files_are_refused_naming_the_problem(tmp_path, content, message):
    path = tmp_path / "t.json"
    path.write_text(content)
    with pytest.raises(ThrowsFileError, match=message) as err:
        load_throws(path)
    assert str(err.value).startswith(f"{path}: ")


def test_a_throws_file_reads_as_the_api_reads_a_throw(tmp_path):
    path = tmp_path / "t.json"
    throws = [{"position": [3.0, 0.0, 1.5], "velocity": [-4.0, 0.2, 2.5]}]
    path.write_text(json.dumps(throws))
    (throw,) = load_throws(path)
    assert throw.to_json() == ThrowIn.model_validate(throws[0]).to_throw().to_json()
    assert throw.to_json()["spin"] == [0.0, 0.0, 0.0]
    with pytest.raises(ThrowsFileError, match="cannot read"):
        load_throws(tmp_path / "missing.json")
    path.write_bytes(b"\xff\xfe[")
    with pytest.raises(ThrowsFileError, match="not UTF-8"):
        load_throws(path)


def test_cli_rejects_bad_input_with_exit_code_2(tmp_path, capsys):
    bad = tmp_path / "t.json"
    bad.write_text("[1]")
    assert run(_args("--throws-file", str(bad), "--out", str(tmp_path))) == 2
    assert "throw 0: expected an object" in capsys.readouterr().err
    assert run(_args("--faults", "udp-loss", "--out", str(tmp_path))) == 2
    assert "needs a probability" in capsys.readouterr().err
    assert run(_args("--throws", "0", "--out", str(tmp_path))) == 2
    assert not (tmp_path / "report.json").exists()


def test_endurance_with_faults_recovers_every_fault(tmp_path):
    out = tmp_path / "end"
    assert (
        run(
            _args(
                "--minutes",
                "0.12",
                "--faults",
                "desync:2,udp-loss:0.02,drop:0.01",
                "--out",
                str(out),
                "--seed",
                "2",
            )
        )
        == 0
    )
    report = json.loads((out / "report.json").read_text())
    assert report["minutes"] == 0.12 and report["sim_seconds"] >= 7.0
    assert report["faults_injected"]["desync"] >= 2
    assert report["faults_injected"]["udp-loss"] >= 1
    assert report["faults_recovered"] == report["faults_injected"]
    assert report["drops"] == 0 and report["robot_restarts"] == 0


def test_a_stopped_robot_gets_a_fresh_rig_and_the_totals_carry_over():
    from app.evaluation.juggling import JugglingBench
    from core.settings import Settings
    from hardware.sim import FaultPlan

    bench = JugglingBench(Settings(), 0, False, FaultPlan())
    bench.sim.responder.estop("test stop")
    bench.sim.run_until(bench.sim.t + 0.1)
    assert not bench.sim.robot.stats.running
    before = bench.elapsed
    outcome = bench.juggle(None, bounces=2, max_s=10.0)
    assert bench.robot_restarts == 1 and bench.sim.robot.stats.running
    assert bench.elapsed > before and outcome.caught and outcome.reached


def test_a_ball_coming_to_rest_on_the_racket_ends_the_throw():
    import numpy as np

    from app.evaluation.juggling import JugglingBench
    from core.settings import Settings
    from core.throws import Throw
    from hardware.sim import FaultPlan

    bench = JugglingBench(Settings(), 0, False, FaultPlan())
    dropped = Throw(np.array([0.5, 0.0, 0.47]), np.zeros(3), np.zeros(3))  # 4.5 cm above
    outcome = bench.juggle(dropped, bounces=5, max_s=30.0)
    assert outcome.cause == "too little impulse: ball lying on the racket"
    assert outcome.bounces == 0 and not outcome.caught and outcome.sim_s < 5.0
