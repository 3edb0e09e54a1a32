"""``juggler evaluate juggling``: the paper's Sec. V-B experiment in the batch simulation.

Every throw goes through the whole closed loop (cameras → predictor → controller → safety
envelope → RSI → simulated robot → ball–racket contact) on virtual time. A throw counts as
*caught* when its first hit sends the ball up into the work zone, and as having *reached*
the goal when it is hit ``--bounces`` times. Each throw runs on its own simulated rig with
its own seed (a task: ``--workers``/``--scheduler`` spread them over a Dask cluster with the
same results). ``--minutes M`` juggles one ball (re-thrown after each drop) for M simulated
minutes instead.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from app.api.models import ThrowsFileError, parse_throws
from app.batch import BatchSim
from core.control import Stroke
from core.physics import FlightModel, find_impacts
from core.prediction import RecordedFlight
from core.settings import Settings
from core.throws import Throw, sample_throw
from hardware.sim import FaultPlan, FaultSpecError, RacketHit, parse_faults

from .cluster import ClusterError, Sweep, cluster_error, task_seed

MIN_BOUNCE_SPEED_M_S = 1.0  # a hit that does not lift the ball ~5 cm is the ball lying on it
SETTLE_S = 5.0  # longest wait for the loop to be ready for the next throw
RESTING_HITS = 3  # this many weak contacts in a row: the ball lies on the racket (lost)


def load_throws(path: Path) -> list[Throw]:
    """A ``--throws-file``: the API's throws format and bounds (``app.api.models.ThrowIn``)."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise ThrowsFileError(str(path), f"cannot read: {exc.strerror}") from None
    except UnicodeDecodeError as exc:
        raise ThrowsFileError(str(path), f"not UTF-8 text (byte {exc.start})") from None
    return parse_throws(text, str(path))


@dataclass(frozen=True)
class ThrowOutcome:
    bounces: int
    caught: bool
    reached: bool
    cause: str | None  # why the ball was lost (None when it reached the goal)
    sim_s: float
    released_at: float = 0.0
    hit_offset_m: float | None = None
    """Mean horizontal distance of the counted hits from the target (None: no hit)."""
    first_hit: RacketHit | None = None
    planned: Stroke | None = None
    """The stroke the loop had committed to (up command given) when the first hit came,
    or its last committed stroke if the ball was never hit."""


def _counted(hits: list[RacketHit]) -> list[RacketHit]:
    """Hits that are bounces: the ball sent up at least ``MIN_BOUNCE_SPEED_M_S``."""
    return [h for h in hits if h.velocity_out[2] >= MIN_BOUNCE_SPEED_M_S]


class JugglingBench:
    """A batch simulation plus the bookkeeping of the evaluation."""

    def __init__(self, settings: Settings, seed: int, rendered: bool, faults: FaultPlan) -> None:
        self.settings = settings
        self.seed, self.rendered, self.faults = seed, rendered, faults
        self.sim = BatchSim(settings, seed=seed, rendered=rendered, faults=faults)
        # totals of the rigs replaced after a robot stop
        self._carried_s = 0.0
        self._carried_late = 0
        self._carried_injected: Counter[str] = Counter()
        self._carried_recovered: Counter[str] = Counter()
        self.model = FlightModel.from_settings(settings.ball, settings.air)
        z = settings.work_zone
        home = np.array(z.home_m)
        margin = settings.robot.racket_radius_m
        self.zone_lo = home[:2] - [z.half_extent_x_m + margin, z.half_extent_y_m + margin]
        self.zone_hi = home[:2] + [z.half_extent_x_m + margin, z.half_extent_y_m + margin]
        self.rearms = 0
        self.robot_restarts = 0
        self._ready()

    @property
    def elapsed(self) -> float:
        """Simulated seconds over every rig used."""
        return self._carried_s + self.sim.t

    def _fresh_rig(self) -> None:
        """After a robot stop: what an operator does — jog the arm home, restart RSI, re-arm
        — here a new rig (a stopped simulated controller restarts where it stopped)."""
        old = self.sim
        injected, recovered = self._session_faults(old)
        self._carried_injected.update(injected)
        self._carried_recovered.update(recovered)
        self._carried_s += old.t
        self._carried_late += old.robot.stats.delay + old.responder.stats.late_replies
        old.close()
        self.robot_restarts += 1
        self.sim = BatchSim(
            self.settings,
            seed=self.seed + 7919 * self.robot_restarts,
            rendered=self.rendered,
            faults=self.faults,
        )

    def _ready(self) -> None:
        """Arm (again after a watchdog or robot stop) and wait for the loop to wait."""
        if not self.sim.robot.stats.running:
            self._fresh_rig()
        sim = self.sim
        loop = sim.loop
        if not loop.armed:
            loop.arm(sim.t)
            self.rearms += 1
        sim.run_until(sim.t + SETTLE_S, stop=lambda: loop.mode.value == "waiting")

    def _in_zone(self, xy: np.ndarray) -> bool:
        return bool(np.all(xy >= self.zone_lo) and np.all(xy <= self.zone_hi))

    def landing(self, hit: RacketHit) -> np.ndarray | None:
        """Where (x, y) the ball sent off by ``hit`` comes down through the impact plane."""
        s = np.concatenate([hit.position, hit.velocity_out, hit.spin_out])
        z_i = self.settings.controller.impact_height_m
        imp = find_impacts(s[None, :], z_i, self.model, h=0.005, t_max=5.0)
        return imp.states[0, :2].copy() if imp.found[0] else None

    def _lands_in_zone(self, hit: RacketHit) -> bool:
        xy = self.landing(hit)
        return xy is not None and self._in_zone(xy)

    def _cause(self, hits: list[RacketHit]) -> str:
        sim = self.sim
        if not sim.robot.stats.running:
            return f"robot stopped: {sim.robot.stats.stop_reason}"
        loop = sim.loop
        if not loop.armed:
            return loop.mode_reason
        if hits and hits[-1].velocity_out[2] < MIN_BOUNCE_SPEED_M_S:
            return "too little impulse: ball lying on the racket"
        if hits and not self._lands_in_zone(hits[-1]):
            return "hit out of the work zone"
        loss = loop.lost_reason
        return "ball fell past the racket" if loss is None else loss.value

    def juggle(
        self,
        throw: Throw | RecordedFlight | None,
        bounces: int,
        max_s: float,
        on_second: Callable[[], None] | None = None,
    ) -> ThrowOutcome:
        """One throw (a random human throw if None; a recorded flight follows its measured
        path) until it is lost, hit ``bounces`` times, or ``max_s`` pass; ``on_second()`` is
        called about once per simulated second."""
        self._ready()
        sim = self.sim
        sim.world.take_hits()
        sim.loop.lost_reason = None
        t0 = sim.t
        sim.throw(throw)
        hits: list[RacketHit] = []
        n_counted = [0]  # bounces so far, kept as hits come (an endurance juggle has thousands)
        next_report = [sim.t + 1.0]
        planned: list[Stroke | None] = [None]
        juggler = sim.loop.juggler

        def resting() -> bool:
            return len(hits) >= RESTING_HITS and all(
                h.velocity_out[2] < MIN_BOUNCE_SPEED_M_S for h in hits[-RESTING_HITS:]
            )

        def done() -> bool:
            stroke = juggler.stroke
            if not hits and stroke is not None and stroke.t_up <= sim.t:
                planned[0] = stroke
            if sim.world.hits:
                new = sim.world.take_hits()
                hits.extend(new)
                n_counted[0] += len(_counted(new))
            if on_second is not None and sim.t >= next_report[0]:
                next_report[0] = sim.t + 1.0
                on_second()
            return (
                sim.world.state is None
                or sim.world.floor_hits > 0
                or resting()
                or n_counted[0] >= bounces
                or not sim.loop.armed
            )

        sim.run_until(t0 + max_s, stop=done)
        done()
        counted = _counted(hits)
        caught = (
            bool(hits)
            and hits[0].velocity_out[2] >= MIN_BOUNCE_SPEED_M_S
            and (len(counted) >= 2 or self._lands_in_zone(hits[0]))
        )
        reached = len(counted) >= bounces
        in_play = (
            sim.world.state is not None
            and sim.world.floor_hits == 0
            and sim.loop.armed
            and not resting()
        )
        cause = None if reached or in_play else self._cause(hits)  # in play: cut by the clock
        sim.world.remove_ball()
        target = np.asarray(self.settings.controller.target_m)
        offsets = [float(np.linalg.norm(h.position[:2] - target)) for h in counted]
        return ThrowOutcome(
            min(len(counted), bounces),
            caught,
            reached,
            cause,
            sim.t - t0,
            t0,
            float(np.mean(offsets)) if offsets else None,
            hits[0] if hits else None,
            planned[0],
        )

    @staticmethod
    def _session_faults(sim: BatchSim) -> tuple[Counter[str], Counter[str]]:
        injected = Counter(sim.fault_counts.injected)
        recovered = Counter(sim.fault_counts.recovered)
        stats = sim.robot.stats
        if stats.lost_replies:
            injected["udp-loss"] += stats.lost_replies
            # lost replies are recovered unless the controller gave up on the link
            timed_out = (stats.stop_reason or "").startswith("RSITimeout")
            recovered["udp-loss"] += 0 if timed_out else stats.lost_replies
        return injected, recovered

    def fault_report(self) -> tuple[dict[str, int], dict[str, int]]:
        """Faults injected and recovered, by kind, over every rig used."""
        injected, recovered = self._session_faults(self.sim)
        return (dict(injected + self._carried_injected), dict(recovered + self._carried_recovered))

    @property
    def late_replies(self) -> int:
        sim = self.sim
        return self._carried_late + sim.robot.stats.delay + sim.responder.stats.late_replies


def _report_common(bench: JugglingBench, wall_s: float) -> dict:
    injected, recovered = bench.fault_report()
    return {
        "predictor": bench.settings.predictor.kind,
        "sim_seconds": round(bench.elapsed, 3),
        "wall_seconds": round(wall_s, 3),
        "realtime_factor": round(bench.elapsed / wall_s, 2) if wall_s > 0 else None,
        "rsi_late_replies": int(bench.late_replies),
        "faults_injected": injected,
        "faults_recovered": recovered,
        "rearms": bench.rearms,
        "robot_restarts": bench.robot_restarts,
    }


@dataclass(frozen=True)
class JuggleTask:
    """One throw on its own simulated rig, seeded ``seed``: ``throw`` as given, else a
    random human throw of thrower ``style`` (any style if None)."""

    settings: Settings
    seed: int
    bounces: int
    throw: Throw | None = None
    style: int | None = None
    rendered: bool = False
    faults: FaultPlan = FaultPlan()


@dataclass(frozen=True)
class JuggleResult:
    outcome: ThrowOutcome
    style: int
    sim_s: float
    late_replies: int
    rearms: int  # arms after the first (watchdog or robot stops)
    robot_restarts: int
    injected: dict[str, int]
    recovered: dict[str, int]


def juggle_task(task: JuggleTask) -> JuggleResult:
    """Juggle one throw (a Dask task: everything it needs is in ``task``)."""
    bench = JugglingBench(task.settings, task.seed, task.rendered, task.faults)
    throw = task.throw
    if throw is None:
        c = task.settings.controller
        rng = np.random.default_rng(task_seed(task.seed, 1))
        throw = sample_throw(
            rng, bench.model, np.array(c.target_m), c.impact_height_m, style=task.style
        )
    try:
        outcome = bench.juggle(throw, task.bounces, max_s=3.0 + 2.5 * task.bounces)
        injected, recovered = bench.fault_report()
        return JuggleResult(
            outcome,
            throw.style,
            bench.elapsed,
            int(bench.late_replies),
            bench.rearms - 1,
            bench.robot_restarts,
            injected,
            recovered,
        )
    finally:
        bench.sim.close()


def juggle_tasks(
    settings: Settings,
    throws: list[Throw | None],
    bounces: int,
    seed: int = 0,
    rendered: bool = False,
    faults: FaultPlan | None = None,
    styles: list[int | None] | None = None,
) -> list[JuggleTask]:
    """One task per throw, throw ``i`` seeded ``task_seed(seed, i)``."""
    styles = styles if styles is not None else [None] * len(throws)
    return [
        JuggleTask(
            settings, task_seed(seed, i), bounces, throw, style, rendered, faults or FaultPlan()
        )
        for i, (throw, style) in enumerate(zip(throws, styles, strict=True))
    ]


def evaluate_throws(
    settings: Settings,
    throws: list[Throw | None],
    bounces: int,
    seed: int = 0,
    rendered: bool = False,
    faults: FaultPlan | None = None,
    progress: bool = True,
    sweep: Sweep | None = None,
    styles: list[int | None] | None = None,
) -> dict:
    """The report of juggling each throw (None = a random human throw, of ``styles[i]`` if
    given) up to ``bounces``, each on its own rig, on ``sweep`` (in-process if None)."""
    tasks = juggle_tasks(settings, throws, bounces, seed, rendered, faults, styles)
    sweep = sweep if sweep is not None else Sweep(progress=progress)
    wall0 = time.perf_counter()
    tally = Counter()

    def show(r: JuggleResult) -> dict[str, object]:
        tally["caught"] += r.outcome.caught
        tally["reached"] += r.outcome.reached
        return dict(tally)

    results = sweep.map(juggle_task, tasks, "throws", show)
    wall = time.perf_counter() - wall0
    return juggling_report(settings, results, bounces, wall)


def juggling_report(
    settings: Settings, results: list[JuggleResult], bounces: int, wall_s: float
) -> dict:
    outcomes = [r.outcome for r in results]
    causes = Counter(o.cause for o in outcomes if o.cause is not None)
    injected: Counter[str] = Counter()
    recovered: Counter[str] = Counter()
    for r in results:
        injected.update(r.injected)
        recovered.update(r.recovered)
    sim_s = sum(r.sim_s for r in results)
    by_style: dict[int, list[int]] = {}
    for r in results:
        by_style.setdefault(r.style, []).append(r.outcome.bounces)
    return {
        "throws": len(outcomes),
        "caught": sum(o.caught for o in outcomes),
        "reached_bounces": sum(o.reached for o in outcomes),
        "bounces_goal": bounces,
        "bounces": [o.bounces for o in outcomes],
        "styles": [r.style for r in results],
        "mean_bounces_by_style": {
            str(k): round(float(np.mean(v)), 3) for k, v in sorted(by_style.items())
        },
        "drops_by_cause": dict(causes),
        "mean_hit_offset_m": _mean([o.hit_offset_m for o in outcomes]),
        "predictor": settings.predictor.kind,
        "sim_seconds": round(sim_s, 3),
        "wall_seconds": round(wall_s, 3),
        "realtime_factor": round(sim_s / wall_s, 2) if wall_s > 0 else None,
        "rsi_late_replies": sum(r.late_replies for r in results),
        "faults_injected": dict(injected),
        "faults_recovered": dict(recovered),
        "rearms": sum(r.rearms for r in results),
        "robot_restarts": sum(r.robot_restarts for r in results),
    }


def _mean(values: list[float | None]) -> float | None:
    v = [x for x in values if x is not None]
    return round(float(np.mean(v)), 5) if v else None


def evaluate_endurance(
    settings: Settings,
    minutes: float,
    seed: int = 0,
    rendered: bool = False,
    faults: FaultPlan | None = None,
    progress: bool = True,
) -> dict:
    """One ball juggled for ``minutes`` simulated minutes, re-thrown after every drop."""
    bench = JugglingBench(settings, seed, rendered, faults or FaultPlan())
    wall0 = time.perf_counter()
    end = bench.elapsed + 60.0 * minutes
    juggles: list[ThrowOutcome] = []
    bar = tqdm(
        total=round(60.0 * minutes), desc="sim s", unit="s", disable=not progress, leave=False
    )
    shown = [bench.elapsed]

    def show() -> None:
        bar.update(round(bench.elapsed - shown[0]))
        shown[0] = bench.elapsed

    while bench.elapsed < end - 1e-6:
        outcome = bench.juggle(None, bounces=sys.maxsize, max_s=end - bench.elapsed, on_second=show)
        juggles.append(outcome)
        show()
        bar.set_postfix(drops=sum(o.cause is not None for o in juggles))
    bar.close()
    wall = time.perf_counter() - wall0
    bench.sim.close()
    drops = [o for o in juggles if o.cause is not None]
    longest = max((o.sim_s for o in juggles), default=0.0)
    return {
        "minutes": minutes,
        "throws": len(juggles),
        "drops": len(drops),
        "longest_juggle_minutes": round(longest / 60.0, 3),
        "bounces": [o.bounces for o in juggles],
        "caught": sum(o.caught for o in juggles),
        "reached_bounces": 0,
        "drops_by_cause": dict(Counter(o.cause for o in drops)),
        **_report_common(bench, wall),
    }


def run(args: argparse.Namespace) -> int:
    """The ``juggler evaluate juggling`` handler; writes ``OUT/report.json``."""
    from app.arguments import settings_from_args

    settings = settings_from_args(args, {"predictor.kind": args.predictor})
    try:
        faults = parse_faults(args.faults or "")
    except FaultSpecError as exc:
        print(f"juggler evaluate juggling: --faults: {exc}", file=sys.stderr)
        return 2
    if args.throws < 1 or args.bounces < 1:
        print(
            "juggler evaluate juggling: --throws and --bounces must be at least 1", file=sys.stderr
        )
        return 2
    if args.minutes is not None and not 0.0 < args.minutes <= 10000.0:
        print("juggler evaluate juggling: --minutes must be within (0, 10000]", file=sys.stderr)
        return 2
    progress = True  # tqdm on stderr (a log file gets its carriage-return updates)
    if args.minutes is not None:
        # one ball juggled on for M minutes is one sequence: it runs in this process
        report = evaluate_endurance(
            settings, args.minutes, args.seed, args.rendered, faults, progress
        )
        summary = (
            f"endurance {args.minutes:g} min: {report['drops']} drops, longest juggle "
            f"{report['longest_juggle_minutes']:.1f} min"
        )
    else:
        if args.throws_file:
            try:
                throws: list[Throw | None] = list(load_throws(Path(args.throws_file)))
            except ThrowsFileError as exc:
                print(f"juggler evaluate juggling: {exc}", file=sys.stderr)
                return 2
        else:
            throws = [None] * args.throws
        try:
            with Sweep.from_args(args, progress) as sweep:
                report = evaluate_throws(
                    settings,
                    throws,
                    args.bounces,
                    args.seed,
                    args.rendered,
                    faults,
                    progress,
                    sweep,
                )
                report["ran_on"] = sweep.description
        except ClusterError as exc:
            return cluster_error("evaluate juggling", exc)
        summary = (
            f"{report['predictor']}: {report['caught']}/{report['throws']} caught, "
            f"{report['reached_bounces']} reached {args.bounces} bounces"
        )
    report["faults"] = list(faults.names)
    report["rendered"] = bool(args.rendered)
    report["seed"] = args.seed
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "report.json").write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    factor = report["realtime_factor"]
    print(
        f"{summary}; {report['sim_seconds']:.0f} s simulated in {report['wall_seconds']:.0f} s "
        f"({factor}× realtime) → {out / 'report.json'}"
    )
    return 0
