"""The dead-time experiment (SPEC Sec. 4.3): step commands over the link, ``RIst`` watched.

Each step: command the racket ``delta_z_m`` up from where it stands, hold, command it back,
hold. Times are the controller's own: the IPOC (ms) of each ``RIst`` sample, and for the
command the IPOC of the datagram whose reply first carried the new set-point — free of
network and PC scheduling jitter. The analysis (``core.kinematics.analyse_step``) finds the
motion onset and the time of maximum speed in the samples of each stroke.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np

from core.kinematics import StepResponse, StepStatistics, analyse_strokes, summarise_steps
from core.safety import RacketSetpoint, SafetyEnvelope
from core.settings import Settings

from ..sim import SimKukaController
from ._responder import RsiResponder
from ._responder_process import RsiResponderProcess
from ._transport import InProcessTransport

HOLD_S = 0.35  # long enough for a 5 cm stroke plus the dead time to settle
SETTLE_S = 0.2


@dataclass(frozen=True)
class DeadTimeResult:
    """Per-stroke responses and their statistics; ``up`` are the δz up-strokes (T_0)."""

    cycle_ms: int
    delta_z_m: float
    up: tuple[StepResponse, ...]
    down: tuple[StepResponse, ...]
    up_stats: StepStatistics
    down_stats: StepStatistics

    def to_dict(self) -> dict:
        s = self.up_stats
        return {
            "cycle_ms": self.cycle_ms,
            "delta_z_m": self.delta_z_m,
            "steps": s.count,
            "dead_time_s": s.dead_time_mean_s,
            "dead_time_median_s": s.dead_time_median_s,
            "dead_time_std_s": s.dead_time_std_s,
            "dead_time_min_s": s.dead_time_min_s,
            "dead_time_max_s": s.dead_time_max_s,
            "t0_s": s.t0_mean_s,
            "t0_median_s": s.t0_median_s,
            "t0_std_s": s.t0_std_s,
            "t0_min_s": s.t0_min_s,
            "t0_max_s": s.t0_max_s,
            "peak_speed_m_s": s.peak_speed_mean_m_s,
            "down": asdict(self.down_stats),
            "up_steps": [asdict(r) for r in self.up],
            "down_steps": [asdict(r) for r in self.down],
        }


def _drain(frames, into: list[tuple[int, float]]) -> None:
    """Move every waiting ``RsiCycle`` with an ``RIst`` into ``into`` as ``(IPOC, z)``."""
    while True:
        try:
            frame = frames.popleft().frame
        except IndexError:
            return
        if frame.actual is not None:
            into.append((frame.ipoc, float(frame.actual[2])))


def check_stroke(settings: Settings, start: RacketSetpoint, delta_z_m: float) -> RacketSetpoint:
    """The up pose; ValueError when it leaves the work zone or the arm's reach."""
    up = RacketSetpoint(start.position + np.array([0.0, 0.0, delta_z_m]), start.b, start.c)
    envelope = SafetyEnvelope(settings)
    if np.any(up.position > envelope.upper) or np.any(up.position < envelope.lower):
        raise ValueError(f"dead-time stroke to {np.round(up.position, 3)} m leaves the work zone")
    if envelope.solve(start) is None or envelope.solve(up) is None:
        raise ValueError("dead-time stroke: start or up pose out of reach or near an axis limit")
    return up


def deadtime_result(settings: Settings, delta_z_m: float, up: list, down: list) -> DeadTimeResult:
    return DeadTimeResult(
        settings.robot.rsi.cycle_ms,
        delta_z_m,
        tuple(up),
        tuple(down),
        summarise_steps(up),
        summarise_steps(down),
    )


def run_deadtime_batch(
    settings: Settings,
    steps: int,
    delta_z_m: float,
    rng: np.random.Generator,
    progress: Callable[[int], None] | None = None,
) -> tuple[DeadTimeResult, SimKukaController]:
    """The experiment against a simulated controller on virtual time (in-process link).
    Returns the result and the controller (whose ``command_log`` holds the truth)."""
    controller = SimKukaController(settings, rng)
    transport = InProcessTransport()
    responder = RsiResponder(settings, transport)
    responder.start()
    frames = responder.subscribe(maxlen=1 << 20)
    cycle = controller.cycle_s
    start = RacketSetpoint(np.array(settings.work_zone.home_m))
    up = check_stroke(settings, start, delta_z_m)
    k = 0

    def run_for(duration: float) -> None:
        nonlocal k
        end = k + int(round(duration / cycle))
        while k < end:
            transport.exchange(controller, k * cycle)
            k += 1

    commands: list[tuple[int, bool]] = []
    run_for(SETTLE_S)
    for i in range(steps):
        for target, is_up in ((up, True), (start, False)):
            responder.publish(target)
            run_for(cycle)
            commands.append((int(responder.stats.command_ipoc), is_up))
            run_for(HOLD_S - cycle)
        if progress is not None:
            progress(i + 1)
    responder.stop()
    samples: list[tuple[int, float]] = []
    _drain(frames, samples)
    ups, downs = analyse_strokes(samples, commands, cycle)
    return deadtime_result(settings, delta_z_m, ups, downs), controller


def run_deadtime_live(
    settings: Settings,
    responder: RsiResponder | RsiResponderProcess,
    steps: int,
    delta_z_m: float,
    wait_for_robot_s: float = 10.0,
    progress: Callable[[int], None] | None = None,
) -> DeadTimeResult:
    """The experiment over a running live responder (simulated or real controller): it
    starts from the pose the robot reports and leaves it there."""
    frames = responder.subscribe(maxlen=1 << 20)
    samples: list[tuple[int, float]] = []
    try:
        deadline = time.monotonic() + wait_for_robot_s
        while responder.stats.last_rx_t is None and time.monotonic() < deadline:
            time.sleep(0.01)
        first = responder.stats.last_actual
        if responder.stats.last_rx_t is None:
            raise TimeoutError(
                f"no RSI datagram from the robot within {wait_for_robot_s:.0f} s on "
                f"{responder.address[0]}:{responder.address[1]}"
            )
        if first is None:
            raise ValueError("the controller sends no <RIst>: the experiment needs it")
        start = RacketSetpoint(first[:3], first[4], first[5])
        up = check_stroke(settings, start, delta_z_m)
        cycle = settings.robot.rsi.cycle_ms * 1e-3
        commands: list[tuple[int, bool]] = []
        responder.publish(start)
        time.sleep(SETTLE_S)
        for i in range(steps):
            for target, is_up in ((up, True), (start, False)):
                before = responder.stats.command_t
                responder.publish(target)
                deadline = time.monotonic() + 1.0
                while responder.stats.command_t == before and time.monotonic() < deadline:
                    time.sleep(cycle / 4)
                st = responder.stats
                if st.command_t == before or st.command_ipoc is None:
                    raise TimeoutError("the robot stopped answering during the experiment")
                commands.append((st.command_ipoc, is_up))
                time.sleep(HOLD_S)
                _drain(frames, samples)
            if progress is not None:
                progress(i + 1)
        _drain(frames, samples)
    finally:
        responder.unsubscribe(frames)
    ups, downs = analyse_strokes(samples, commands, cycle)
    return deadtime_result(settings, delta_z_m, ups, downs)
