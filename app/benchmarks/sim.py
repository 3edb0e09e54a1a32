"""``juggler bench --section sim``: batch simulation speed over real time, fast and rendered.

The whole closed loop juggles random human throws on virtual time (re-thrown after every
drop); the figure is simulated seconds per wall second, with where the wall time went.
"""

from __future__ import annotations

import time

from app.batch import BatchSim
from core.settings import Settings


def _juggle_for(settings: Settings, sim_s: float, rendered: bool, seed: int) -> dict:
    sim = BatchSim(settings, seed=seed, rendered=rendered)
    sim.loop.arm(0.0)
    sim.run_until(0.5)  # link up, waiting
    for k in sim.cost_s:
        sim.cost_s[k] = 0.0
    t_start = sim.t
    hits = 0
    wall0, cpu0 = time.perf_counter(), time.process_time()
    while sim.t < t_start + sim_s:
        if sim.world.state is None and sim.loop.mode.value == "waiting":
            sim.throw()
        sim.run_until(min(sim.t + 1.0, t_start + sim_s))
        hits += len(sim.world.take_hits())
        if sim.world.state is not None and sim.world.floor_hits > 0:
            sim.world.remove_ball()
        if not sim.loop.armed:
            sim.loop.arm(sim.t)
    wall = time.perf_counter() - wall0
    cpu = time.process_time() - cpu0
    sim.close()
    simulated = sim.t - t_start
    return {
        "sim_s": round(simulated, 3),
        "wall_s": round(wall, 3),
        "realtime_factor": simulated / wall,
        # the same over this process's CPU time: what the machine could do unloaded
        "realtime_factor_cpu": simulated / cpu if cpu > 0 else None,
        "racket_hits": hits,
        "wall_share": {k: round(v / wall, 3) for k, v in sim.cost_s.items()},
    }


def run(settings: Settings, quick: bool = False) -> dict:
    fast = _juggle_for(settings, 20.0 if quick else 120.0, rendered=False, seed=1)
    rendered = _juggle_for(settings, 5.0 if quick else 30.0, rendered=True, seed=1)
    return {
        "realtime_factor_fast": fast["realtime_factor"],
        "realtime_factor_rendered": rendered["realtime_factor"],
        "realtime_factor_fast_cpu": fast["realtime_factor_cpu"],
        "realtime_factor_rendered_cpu": rendered["realtime_factor_cpu"],
        "fast": fast,
        "rendered": rendered,
    }


def summary(result: dict) -> str:
    f, r = result["fast"], result["rendered"]
    share = ", ".join(f"{k} {v:.0%}" for k, v in f["wall_share"].items())
    return (
        f"sim: {result['realtime_factor_fast']:.1f}× realtime fast ({f['sim_s']:.0f} s in "
        f"{f['wall_s']:.1f} s, {f['realtime_factor_cpu']:.1f}× per CPU second; {share}), "
        f"{result['realtime_factor_rendered']:.1f}× rendered ({r['sim_s']:.0f} s in "
        f"{r['wall_s']:.1f} s, {r['realtime_factor_cpu']:.1f}× per CPU second)"
    )
