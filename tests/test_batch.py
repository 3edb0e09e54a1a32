import numpy as np
import pytest

from app.batch import BatchSim
from app.clock import VirtualClock
from app.state import Mode
from core.settings import Settings
from hardware.sim import FaultPlan


def test_virtual_clock_never_goes_back():
    c = VirtualClock()
    c.advance_to(1.5)
    assert c.now() == 1.5
    with pytest.raises(ValueError, match="cannot go back"):
        c.advance_to(1.0)


def test_short_batch_juggle_catches_and_bounces():
    """One seeded human throw through the whole closed loop on virtual time."""
    sim = BatchSim(Settings(), seed=3)
    sim.loop.arm(0.0)
    sim.run_until(0.5)
    assert sim.loop.mode is Mode.WAITING
    sim.throw()
    sim.run_until(8.0, stop=lambda: sim.world.racket_hits >= 5 or sim.world.floor_hits > 0)
    hits = sim.world.take_hits()
    assert len(hits) >= 5, sim.loop.mode_changes
    assert sim.world.floor_hits == 0
    assert all(h.velocity_out[2] > 1.0 for h in hits)  # every hit sends the ball up
    # after the first catch (a fast ball, no stroke) the apex hold settles near 0.5 m
    rise = np.array([h.velocity_out[2] ** 2 / (2 * 9.81) for h in hits[2:]])  # vacuum bound
    assert np.all((rise > 0.35) & (rise < 0.8)), rise
    assert sim.loop.mode is Mode.JUGGLING and sim.loop.juggler.bounces >= 4
    assert sim.robot.stats.running and sim.robot.stats.delay == 0
    assert sim.responder.stats.cycles >= int(sim.t / 0.012) - 1  # every RSI cycle answered


def test_dropped_frames_are_counted_and_recovered():
    sim = BatchSim(Settings(), seed=4, faults=FaultPlan(drop=0.05))
    sim.loop.arm(0.0)
    sim.run_until(4.0)
    injected = sim.fault_counts.injected.get("drop", 0)
    assert 5 <= injected <= 40  # ~ 1 - 0.95² of 240 frames
    assert sim.fault_counts.recovered.get("drop", 0) == injected  # frames came back in time
    assert sim.loop.armed
