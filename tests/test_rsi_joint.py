"""Joint (AK) corrections end to end, and the simulated controller as a real one behaves:
HOLDON, the element its configuration reads, the limits, the operator's jog home."""

import numpy as np
import pytest

from core.kinematics import racket_pose
from core.safety import RacketSetpoint, SafetyEnvelope
from core.settings import Settings
from hardware.rsi import (
    InProcessTransport,
    RsiResponder,
    build_sen,
    joints_to_kuka_deg,
    parse_rob,
    parse_sen,
)
from hardware.sim import SimKukaController

HOME = np.array(Settings().work_zone.home_m)


def _settings(correction="joint", mode="absolute", **more) -> Settings:
    s = Settings()
    rsi = s.robot.rsi.model_copy(
        update={"correction": correction, "correction_mode": mode, "timeout_cycles": 1000, **more}
    )
    return s.model_copy(update={"robot": s.robot.model_copy(update={"rsi": rsi})})


def _link(s: Settings, encode=True):
    ctrl = SimKukaController(s, np.random.default_rng(0))
    link = InProcessTransport(encode=encode)
    resp = RsiResponder(s, link)
    resp.start()
    return ctrl, link, resp


def test_joint_replies_carry_ak_from_the_envelopes_joint_solution():
    s = _settings()
    ctrl, link, resp = _link(s)
    env = SafetyEnvelope(s)
    target, why = env.apply(
        RacketSetpoint(HOME + [0.02, 0.01, 0.015], 0.05, 0.0), env.home, True, False
    )
    assert why == () and target.joints is not None
    raw = ctrl.step(0.0)
    first = parse_rob(raw)
    resp.publish(target)
    reply = resp.handle(raw, 0.0, ("robot", 1))
    assert b"<AK " in reply and b"RKorr" not in reply
    sen = parse_sen(reply)
    assert sen.correction is None
    # AK = the target's axes − the axes where RSI started, in KUKA's degrees and senses
    expected = joints_to_kuka_deg(target.joints) - joints_to_kuka_deg(first.joint_setpoints)
    np.testing.assert_allclose(joints_to_kuka_deg(sen.axes), expected, atol=1e-4)


@pytest.mark.parametrize("mode", ["absolute", "relative"])
def test_joint_commands_move_the_simulated_arm_through_its_forward_kinematics(mode):
    s = _settings(mode=mode)
    ctrl, link, resp = _link(s, encode=False)
    env = SafetyEnvelope(s)
    setpoint = env.home
    goal = RacketSetpoint(HOME + [-0.04, 0.05, 0.06], -0.08, 0.1)
    for k in range(150):  # the envelope limits every step; the link follows each set-point
        setpoint, _ = env.apply(goal, setpoint, True, False)
        resp.publish(setpoint)
        link.exchange(ctrl, k * 0.012)
    assert setpoint == goal and ctrl.stats.running
    T = ctrl.racket_pose_at(150 * 0.012)
    np.testing.assert_allclose(T[:3, 3], goal.position, atol=3e-4)
    np.testing.assert_allclose(RacketSetpoint.from_pose(T).as_array()[3:], [-0.08, 0.1], atol=2e-3)
    np.testing.assert_allclose(ctrl.joints, setpoint.joints, atol=2e-3)  # the envelope's branch
    np.testing.assert_allclose(racket_pose(ctrl.joints, s.robot.tool_offset_m), T, atol=1e-3)


def test_axis_correction_limits_clamp_on_the_pc_and_stop_the_controller():
    s = _settings(max_axis_correction_deg=(10.0, 90.0, 130.0, 190.0, 110.0, 200.0))
    ctrl, link, resp = _link(s)
    link.exchange(ctrl, 0.0)
    far = RacketSetpoint(HOME + [0.0, 0.2, 0.0])  # A1 turns ~22°: beyond 10°
    resp.publish(far)
    sen = parse_sen(link.exchange(ctrl, 0.012))
    assert abs(joints_to_kuka_deg(sen.axes)[0]) == pytest.approx(9.99, abs=1e-3)
    assert resp.stats.clamped == 1 and ctrl.stats.running
    # a controller sent more than its AXISCORR limit stops
    f = parse_rob(ctrl.step(0.024))
    ctrl.receive(build_sen(f.ipoc, [10.5, 0, 0, 0, 0, 0], "ImFree", tag="AK"), 0.025)
    assert not ctrl.stats.running
    assert (
        ctrl.stats.stop_reason
        == "correction limit: total A1 correction beyond the configured limit"
    )


def test_a_reply_without_the_configured_element_counts_as_none():
    s = _settings(correction="cartesian")
    ctrl = SimKukaController(s, np.random.default_rng(1))
    f = parse_rob(ctrl.step(0.0))
    ctrl.receive(build_sen(f.ipoc, np.ones(6), "ImFree", tag="AK"), 0.001)  # RECEIVE lists RKorr
    assert ctrl.stats.bad_replies == 1 and ctrl.stats.accepted == 0
    assert parse_rob(ctrl.step(0.012)).delay == 1


def test_holdon_repeats_the_last_increment_in_relative_mode_and_keeps_the_total_in_absolute():
    for mode, after_two_misses in (("relative", 30.0), ("absolute", 10.0)):
        s = _settings(correction="cartesian", mode=mode)
        ctrl = SimKukaController(s, np.random.default_rng(1))
        f0 = parse_rob(ctrl.step(0.0))
        start_z = f0.commanded[2]
        ctrl.receive(build_sen(f0.ipoc, [0, 0, 10.0, 0, 0, 0], "ImFree"), 0.001)
        ctrl.step(0.012)  # its reply never comes ...
        ctrl.step(0.024)  # ... nor this one's: HOLDON at each of the next two cycles
        f2 = parse_rob(ctrl.step(0.036))
        assert f2.delay == 2
        assert (f2.commanded[2] - start_z) * 1e3 == pytest.approx(after_two_misses, abs=1e-6), mode
        assert ctrl.stats.accepted == 1


def test_restart_after_a_limit_stop_jogs_home_and_the_next_session_runs():
    s = _settings(correction="cartesian", timeout_cycles=5)
    ctrl, link, resp = _link(s)
    link.exchange(ctrl, 0.0)
    f = parse_rob(ctrl.step(0.012))
    ctrl.receive(build_sen(f.ipoc, [-330.0, 0, -200.0, 0, 0, 0], "ImFree"), 0.013)  # out of reach
    assert not ctrl.stats.running and ctrl.stats.stop_reason.startswith("axis limit")
    ctrl.restart()
    assert ctrl.stats.running and ctrl.stats.accepted == 0
    np.testing.assert_allclose(ctrl.racket_pose_at(0.1)[:3, 3], HOME, atol=1e-9)
    resp.publish(RacketSetpoint(HOME))
    for k in range(2, 40):  # RSI restarted: a new session (new source) from home, held there
        link.exchange(ctrl, 0.1 + k * 0.012)
    assert ctrl.stats.running and ctrl.stats.accepted == 38
    assert resp.stats.sessions == 2  # the old one fell silent for longer than the Timeout
    np.testing.assert_allclose(ctrl.racket_pose_at(0.6)[:3, 3], HOME, atol=1e-6)


@pytest.mark.parametrize("mode", ["absolute", "relative"])
def test_the_batch_rig_juggles_on_joint_corrections(mode):
    """The closed loop on virtual time, the arm driven by AK: the envelope's joint solutions
    through the in-process link into the simulated controller's forward kinematics."""
    from app.batch import BatchSim

    sim = BatchSim(_settings(mode=mode), seed=3)
    sim.loop.arm(0.0)
    sim.run_until(0.5)
    sim.throw()
    sim.run_until(8.0, stop=lambda: sim.world.racket_hits >= 5 or sim.world.floor_hits > 0)
    assert sim.world.racket_hits >= 5 and sim.world.floor_hits == 0, sim.loop.mode_changes
    assert sim.robot.stats.running and sim.robot.stats.delay == 0
    assert sim.robot.stats.accepted == sim.robot.stats.cycles
    assert sim.loop.setpoint.joints is not None


@pytest.mark.parametrize("correction", ["cartesian", "joint"])
def test_a_controller_sending_only_ipoc_is_answered_and_the_missing_elements_named(correction):
    s = _settings(correction=correction)
    resp = RsiResponder(s, InProcessTransport(encode=True))
    resp.start()
    resp.publish(SafetyEnvelope(s).home)
    reply = parse_sen(resp.handle(b'<Rob TYPE="KUKA"><IPOC>5</IPOC></Rob>', 0.0, ("robot", 1)))
    values = reply.axes if correction == "joint" else reply.correction
    assert reply.ipoc == 5 and np.all(values == 0.0)  # nothing to correct from: hold
    assert resp.stats.missing == ("RIst", "AIPos", "Delay")
    raw = SimKukaController(s, np.random.default_rng(0)).step(0.012)  # now it sends them
    assert resp.handle(raw, 0.012, ("robot", 1)) is not None and resp.stats.missing == ()
