"""Who holds the RSI session, and the peer's cycle as the responder learns it (pure logic)."""

import pytest

from hardware.rsi._session import CURRENT, FOREIGN, NEW, CycleMeter, SessionGate, cycle_mismatch

ROBOT = ("192.168.1.20", 50001)


def _gate(peer=("192.168.1.20", None), timeout_s=0.4, cycle_s=0.004) -> SessionGate:
    return SessionGate(peer, timeout_s, cycle_s)


def test_only_the_pinned_address_starts_a_session_and_holds_it():
    g = _gate()
    assert g.classify(("10.0.0.9", 50001), 0.0) == FOREIGN  # another host, even with no session
    assert g.classify(ROBOT, 0.0) == NEW
    g.begin(ROBOT, 0.0)
    assert g.classify(ROBOT, 0.004) == CURRENT
    g.seen(0.004)
    # the same address from another port (an RSI restart, or a spoofer on the controller's
    # machine) is foreign while the session lives
    assert g.classify(("192.168.1.20", 50002), 0.1) == FOREIGN
    assert g.classify(("192.168.1.20", 50002), 0.004 + 0.399) == FOREIGN
    assert g.classify(("192.168.1.20", 50002), 0.004 + 0.4) == NEW  # silent for the Timeout


def test_a_pinned_port_is_the_only_port():
    g = _gate(peer=("127.0.0.1", 6000))
    assert g.classify(("127.0.0.1", 6001), 0.0) == FOREIGN
    assert g.classify(("127.0.0.1", 6000), 0.0) == NEW
    assert not g.allowed("in-process") and not g.allowed(("127.0.0.1",))


def test_no_new_session_while_armed():
    g = _gate(peer=None)
    g.begin(ROBOT, 0.0)
    g.armed = True
    later = ("192.168.1.20", 50002)
    assert g.classify(later, 10.0) == FOREIGN  # the session is long silent, but we are armed
    assert g.classify(ROBOT, 10.0) == CURRENT  # the session itself still is
    g.armed = False
    assert g.classify(later, 10.0) == NEW


def test_without_a_pin_any_source_may_start_but_none_takes_over_a_live_session():
    g = _gate(peer=None)
    assert g.classify(("10.0.0.9", 1), 0.0) == NEW
    g.begin(("10.0.0.9", 1), 0.0)
    assert g.classify(("10.0.0.8", 1), 0.2) == FOREIGN


def test_a_session_we_stopped_ends_after_a_few_silent_cycles():
    g = _gate(peer=None)
    g.begin(ROBOT, 0.0)
    g.stopped = True  # the responder sent it an Error: EStr
    assert g.classify(("192.168.1.20", 50002), 0.011) == FOREIGN
    assert g.classify(("192.168.1.20", 50002), 0.012) == NEW
    g.begin(("192.168.1.20", 50002), 0.012)
    assert not g.stopped  # the new session is a normal one


def test_meter_learns_a_clocked_controllers_cycle_and_counts_gaps_in_its_step():
    m = CycleMeter(12)  # the setting says 12 ms; the controller runs at 4 ms
    ipoc = 1000
    for k in range(100):
        if k == 50:
            ipoc += 4  # one datagram lost on the way
        m.arrival(k * 0.004 + (0.0002 if k % 2 else 0.0))  # a little jitter
        m.ipoc(ipoc)
        ipoc += 4
    assert m.ipoc_step == 4 and m.gaps_total == 1
    assert m.period_s == pytest.approx(0.004, abs=3e-4)
    assert m.deadline_s == pytest.approx(0.004)  # late is judged against the peer's 4 ms
    assert "IPOC rises by 4 ms" in m.mismatch and "cycle_ms is 12" in m.mismatch


def test_a_burst_of_lost_datagrams_is_gaps_never_a_longer_cycle():
    """Every other datagram lost for a while (rises of 24 twice in a row, and more) leaves the
    12 ms step as it was: no "set robot.rsi.cycle_ms = 24" refusal for the operator."""
    m = CycleMeter(12)
    ipoc = 5000
    during = []
    for k in range(200):
        m.arrival(k * 0.012)
        m.ipoc(ipoc)
        ipoc += 24 if 60 <= k < 90 else 12
        if 60 < k < 90:
            during.append((m.ipoc_step, m.mismatch))
    assert set(during) == {(12, None)}  # the arm check may come at any moment
    assert m.ipoc_step == 12 and m.mismatch is None
    assert m.gaps_total == 30
    # a controller whose first datagrams came with losses learns its step when it shows
    m = CycleMeter(12)
    for k, ipoc in enumerate([100, 124, 148, 172, 184, 196, 208]):
        m.arrival(k * 0.012)
        m.ipoc(ipoc)
    assert m.ipoc_step == 12


def test_meter_takes_a_lock_step_peers_ipoc_plus_one_as_its_step():
    m = CycleMeter(4)
    for k in range(100):
        m.arrival(k * 0.004)
        m.ipoc(k)  # IPOC + 1 per exchange (the ROS-I simulator)
    assert m.ipoc_step == 1 and m.gaps_total == 0
    assert m.deadline_s == pytest.approx(0.004) and m.mismatch is None
    m.reset()  # a new session learns again
    assert m.ipoc_step is None and m.period_s is None and m.gaps_total == 0


def test_mismatch_from_the_arrival_period_alone():
    assert cycle_mismatch(0.004, None, 12) == (
        "the controller sends every 4.0 ms but robot.rsi.cycle_ms is 12"
    )
    assert cycle_mismatch(0.0119, 12, 12) is None
    assert cycle_mismatch(None, None, 4) is None


def test_ending_a_session_the_caller_knows_stopped():
    g = _gate()
    g.begin(ROBOT, 0.0)
    g.armed = True
    assert not g.end()  # never while armed
    g.armed = False
    assert g.end()
    assert g.classify(("192.168.1.20", 50002), 0.01) == NEW  # no Timeout to wait for


def test_the_peer_setting_is_an_ip_with_an_optional_port():
    from pydantic import ValidationError

    from core.settings import RsiSettings

    assert RsiSettings().peer_address is None
    assert RsiSettings(peer="192.168.1.20").peer_address == ("192.168.1.20", None)
    assert RsiSettings(peer="192.168.1.20:49153").peer_address == ("192.168.1.20", 49153)
    for bad, why in (
        ("kuka.local", "expected the controller's IPv4 address"),
        ("192.168.1.20:0", "port must be an integer in 1..65535"),
        ("192.168.1.300", "expected the controller's IPv4 address"),
    ):
        with pytest.raises(ValidationError, match=why):
            RsiSettings(peer=bad)
    with pytest.raises(ValidationError, match=r"every axis limit must be in \(0, 360\]"):
        RsiSettings(max_axis_correction_deg=(90, 90, 0, 90, 90, 90))
