"""``juggler evaluate catch``: recorded flights through the whole closed loop.

Every CSV (``t,x,y,z``) is one measured flight. It is cut before its first bounce, smoothed
(``core.prediction.RecordedFlight``) and placed so that its downward crossing of a plane is
at the work zone's target, arriving along −x; the simulated ball then follows the measured
path until it first meets the racket. The cameras see it (projected pixel centres with
noise, or rendered images with ``--rendered``), and the whole loop — vision, predictor,
juggling controller, safety envelope, RSI, simulated arm — tries to hit it. The first
contact happens on the real path; the contact model and the flight after it decide whether
the ball goes back up into the work zone (*caught*). The spin, which no camera measures, is
that of a drag + Magnus fit of the flight's samples. Each flight is a task with its own
seed, the same for every predictor (common random numbers).

Reported per predictor: caught, the causes of the rest, and the racket-to-ball miss at the
planned impact time (the distance from the ball's centre on the real path to where it would
touch the racket's face centre).
"""

from __future__ import annotations

import argparse
import csv
import math
import re
import sys
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from core.physics import FlightModel
from core.prediction import RecordedFlight, RecordedFlightError, fit_flight
from core.settings import Settings
from hardware.sim import FaultPlan, racket_face_at

from .cluster import ClusterError, Sweep, cluster_error, task_seed
from .juggling import MIN_BOUNCE_SPEED_M_S, JugglingBench
from .predictors import TrajectoryFileError, load_recorded, recorded_files, skip_message

PREDICTORS = ("ukf", "linear")
COLOURS = {"ukf": "tab:green", "linear": "tab:red"}


@dataclass(frozen=True)
class Skipped:
    file: str
    reason: str


def load_flights(data_dir: str | Path) -> tuple[list[RecordedFlight], list[Skipped], int]:
    """Every flight file in ``data_dir`` cut before its first bounce; returns the flights,
    the files left out with why, and the number of files."""
    files = recorded_files(data_dir)
    flights: list[RecordedFlight] = []
    skipped: list[Skipped] = []
    for f in files:
        try:
            flights.append(load_recorded(f))
        except (TrajectoryFileError, RecordedFlightError) as exc:
            rest = skip_message(exc, f)[len(f.name) :]  # ":3: why" or ": why"
            line = re.match(r":(\d+): ", rest)
            reason = f"line {line[1]}: {rest[line.end() :]}" if line else rest.removeprefix(": ")
            skipped.append(Skipped(f.name, reason))
    return flights, skipped, len(files)


def with_fitted_spin(flight: RecordedFlight, settings: Settings) -> RecordedFlight:
    """The flight with the spin of a drag + Magnus fit of its samples (drag free, ``C_M`` as
    set): the ball's spin is not measured, and the contact's outcome depends on it. The
    component along the flight is left at zero: it bends the path too little to be measured
    (a fit puts several rev/s there on launcher flights shot without spin)."""
    model = FlightModel.from_settings(settings.ball, settings.air)
    fit = fit_flight(flight.t_data, flight.p_data, model, fit_drag=True)
    if not fit.success:
        return flight
    chord = flight.p_data[-1] - flight.p_data[0]
    d = chord / np.linalg.norm(chord)
    w = fit.state[6:9]
    return flight.with_spin(w - (w @ d) * d)


def place_flights(
    flights: list[RecordedFlight], settings: Settings, plane_z: float | None
) -> tuple[list[RecordedFlight], list[Skipped]]:
    """Each flight placed with its crossing at the target (``plane_z``: the data frame's
    plane, per flight if None); the ones that cannot be placed, with why."""
    c = settings.controller
    target = np.array([c.target_m[0], c.target_m[1], c.impact_height_m])
    placed, skipped = [], []
    for fl in flights:
        try:
            fl = fl.placed(target, 0.0, plane_z, floor_z=settings.ball.radius_m)
            placed.append(with_fitted_spin(fl, settings))
        except RecordedFlightError as exc:
            skipped.append(Skipped(fl.name, str(exc).removeprefix(f"{fl.name}: ")))
    return placed, skipped


@dataclass(frozen=True)
class CatchTask:
    settings: Settings  # its predictor.kind is the predictor tried
    flight: RecordedFlight  # placed
    seed: int
    rendered: bool = False


@dataclass(frozen=True)
class CatchOutcome:
    flight: str
    predictor: str
    caught: bool
    cause: str | None
    contact: str  # "measured path" | "model flight" (after the measured path ended) | "none"
    bounce_speed_m_s: float | None  # the ball's upward speed after the first contact
    landing_offset_m: float | None  # where it comes down through the plane, from the target
    miss_m: float | None  # racket-to-ball at the planned impact time (None: no stroke)
    miss_normal_m: float | None  # along the face normal (+: ball above the face)
    miss_lateral_m: float | None  # across the face, from its centre
    plan_time_error_s: float | None  # planned impact time − the path's crossing time
    plan_position_error_m: float | None  # predicted impact point − the path at that time


def catch_task(task: CatchTask) -> CatchOutcome:
    """One recorded flight against the loop (a Dask task)."""
    settings, flight = task.settings, task.flight
    bench = JugglingBench(settings, task.seed, task.rendered, FaultPlan())
    try:
        outcome = bench.juggle(flight, 1, max_s=flight.t_end - flight.t_first + 2.0)
        # the world re-timed the path to appear at the release
        path = flight.transformed(
            flight.rotation, flight.offset, flight.time_shift + outcome.released_at - flight.t_first
        )
        miss = (None, None, None)
        plan_dt = plan_err = None
        stroke = outcome.planned
        if stroke is not None:
            t_p = stroke.t_impact
            ball = _path_position(path, t_p, settings.air.gravity_m_s2)
            (centre,), (normal,) = racket_face_at(bench.sim.robot.track(t_p, t_p), np.array([t_p]))
            d = ball - centre
            along = float(d @ normal)
            lateral = float(np.linalg.norm(d - along * normal))
            r = settings.ball.radius_m
            miss = (float(np.linalg.norm(d - r * normal)), along - r, lateral)
            plan_dt = t_p - path.t_crossing
            plan_err = float(np.linalg.norm(stroke.impact - ball))
        hit = outcome.first_hit
        landing = None if hit is None else bench.landing(hit)
    finally:
        bench.sim.close()
    on_path = hit is not None and hit.on_recorded_path
    caught = outcome.caught and on_path
    if caught:
        cause = None
    elif hit is not None and not on_path:
        cause = "contact after the measured path ended (racket too low or late)"
    elif hit is not None and hit.velocity_out[2] < MIN_BOUNCE_SPEED_M_S:
        cause = "too little impulse: ball lying on the racket"
    elif hit is not None:
        cause = "sent out of the work zone" if landing is not None else "sent away, never back down"
    else:
        cause = outcome.cause or "not hit"
    return CatchOutcome(
        flight.name,
        settings.predictor.kind,
        caught,
        cause,
        "none" if hit is None else ("measured path" if on_path else "model flight"),
        None if hit is None else float(hit.velocity_out[2]),
        None if landing is None else float(np.linalg.norm(landing - settings.controller.target_m)),
        *miss,
        plan_dt,
        plan_err,
    )


def _path_position(path: RecordedFlight, t: float, g: float) -> np.ndarray:
    """The ball on the measured path at ``t``, carried on ballistically past its end."""
    if t <= path.t_end:
        return path.state(max(t, path.t_first))[0:3]
    s = path.state(path.t_end)
    dt = t - path.t_end
    return s[0:3] + s[3:6] * dt - np.array([0.0, 0.0, 0.5 * g * dt * dt])


def _summary(values: list[float | None]) -> dict[str, float | int | None]:
    v = np.array([x for x in values if x is not None], dtype=float)
    if v.size == 0:
        return {"count": 0, "median": None, "mean": None, "p90": None, "max": None}
    return {
        "count": int(v.size),
        "median": float(np.median(v)),
        "mean": float(np.mean(v)),
        "p90": float(np.percentile(v, 90)),
        "max": float(np.max(v)),
    }


def _group(name: str) -> str:
    """A flight's group from its file name: ``backspin_004.csv`` → ``backspin``."""
    stem = Path(name).stem
    head, _, tail = stem.rpartition("_")
    return head if head and tail.isdigit() else "all"


def evaluate_catch(
    settings: Settings,
    data_dir: str | Path,
    predictors: tuple[str, ...] = PREDICTORS,
    seed: int = 0,
    rendered: bool = False,
    plane_z: float | None = None,
    sweep: Sweep | None = None,
    progress: bool = True,
) -> tuple[dict, list[CatchOutcome], list[RecordedFlight]]:
    """The report, every outcome, and the placed flights."""
    flights, skipped, n_files = load_flights(data_dir)
    placed, unplaced = place_flights(flights, settings, plane_z)
    skipped += unplaced
    tasks = [
        CatchTask(
            settings.model_copy(
                update={"predictor": settings.predictor.model_copy(update={"kind": kind})}
            ),
            fl,
            task_seed(seed, i),
            rendered,
        )
        for i, fl in enumerate(placed)
        for kind in predictors
    ]
    tally: Counter[str] = Counter()

    def show(o: CatchOutcome) -> dict[str, object]:
        tally[o.predictor] += o.caught
        return {f"caught_{k}": tally[k] for k in predictors}

    sweep = sweep if sweep is not None else Sweep(progress=progress)
    wall0 = time.perf_counter()
    outcomes = sweep.map(catch_task, tasks, "flights", show)
    wall = time.perf_counter() - wall0
    used = len(placed)
    per: dict[str, dict] = {}
    for kind in predictors:
        mine = [o for o in outcomes if o.predictor == kind]
        groups: dict[str, list[bool]] = {}
        for o in mine:
            groups.setdefault(_group(o.flight), []).append(o.caught)
        per[kind] = {
            "caught": sum(o.caught for o in mine),
            "caught_fraction": sum(o.caught for o in mine) / used if used else None,
            "not_caught_by_cause": dict(Counter(o.cause for o in mine if o.cause is not None)),
            "miss_m": _summary([o.miss_m for o in mine]),
            "miss_normal_m": _summary([o.miss_normal_m for o in mine]),
            "miss_lateral_m": _summary([o.miss_lateral_m for o in mine]),
            "plan_time_error_abs_s": _summary(
                [None if o.plan_time_error_s is None else abs(o.plan_time_error_s) for o in mine]
            ),
            "plan_position_error_m": _summary([o.plan_position_error_m for o in mine]),
            "no_stroke": sum(o.miss_m is None for o in mine),
            "landing_offset_m": _summary([o.landing_offset_m for o in mine]),
            "caught_by_group": {g: f"{sum(v)}/{len(v)}" for g, v in sorted(groups.items())},
        }
    report = {
        "data": str(data_dir),
        "flights": n_files,
        "used": used,
        "skipped": [{"file": s.file, "reason": s.reason} for s in skipped],
        "caught": {k: per[k]["caught"] for k in predictors},
        "caught_fraction": {k: per[k]["caught_fraction"] for k in predictors},
        "miss_distance_m": {k: per[k]["miss_m"] for k in predictors},
        "predictors": per,
        "impact_plane_m": settings.controller.impact_height_m,
        "target_m": list(settings.controller.target_m),
        "data_plane_m": "per flight" if plane_z is None else plane_z,
        "data_plane_per_flight_m": {fl.name: round(fl.plane_z_data, 4) for fl in placed},
        "rendered": rendered,
        "seed": seed,
        "wall_seconds": round(wall, 3),
        "ran_on": sweep.description,
    }
    return report, outcomes, placed


def write_outputs(
    report: dict, outcomes: list[CatchOutcome], placed: list[RecordedFlight], out: Path
) -> None:
    import json

    out.mkdir(parents=True, exist_ok=True)
    (out / "report.json").write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    with open(out / "flights.csv", "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        fields = list(CatchOutcome.__dataclass_fields__)
        w.writerow(fields)
        for o in outcomes:
            w.writerow([getattr(o, k) for k in fields])
    plot_figure(report, outcomes, placed, out / "figure.png")


def plot_figure(
    report: dict, outcomes: list[CatchOutcome], placed: list[RecordedFlight], path: Path
) -> None:
    """Left: the miss distance's distribution per predictor; middle: caught per group of
    flights; right: the placed measured paths seen from the side, by the UKF's outcome."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    kinds = list(report["caught"])
    fig, axes = plt.subplots(1, 3, figsize=(16, 4.8))
    ax = axes[0]
    for k in kinds:
        v = np.sort([o.miss_m for o in outcomes if o.predictor == k and o.miss_m is not None])
        if v.size:
            ax.step(
                v * 1e3,
                np.arange(1, v.size + 1) / report["used"],
                where="post",
                color=COLOURS.get(k),
                label=f"{k}: {report['caught'][k]}/{report['used']} caught",
            )
    ax.set_xscale("log")
    ax.set_xlabel("racket-to-ball miss at the planned impact time [mm]")
    ax.set_ylabel("fraction of the flights used")
    ax.grid(True, alpha=0.3, which="both")
    ax.legend(fontsize=8)
    ax = axes[1]
    groups = sorted({_group(o.flight) for o in outcomes})
    width = 0.8 / max(len(kinds), 1)
    for j, k in enumerate(kinds):
        frac = []
        for g in groups:
            mine = [o.caught for o in outcomes if o.predictor == k and _group(o.flight) == g]
            frac.append(np.mean(mine) if mine else 0.0)
        ax.bar(np.arange(len(groups)) + j * width, frac, width, color=COLOURS.get(k), label=k)
    ax.set_xticks(np.arange(len(groups)) + 0.4 - width / 2, groups, rotation=20, fontsize=8)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("caught fraction")
    ax.legend(fontsize=8)
    ax.grid(True, axis="y", alpha=0.3)
    ax = axes[2]
    judge = kinds[0]
    caught = {o.flight for o in outcomes if o.predictor == judge and o.caught}
    for fl in sorted(placed, key=lambda f: f.name not in caught):  # the misses drawn on top
        t = np.linspace(fl.t_first, fl.t_end, 80)
        s = fl.states(t)
        ok = fl.name in caught
        ax.plot(
            s[:, 0],
            s[:, 2],
            "-",
            lw=0.7,
            color="tab:green" if ok else "tab:red",
            alpha=0.6 if ok else 0.9,
        )
    ax.axhline(report["impact_plane_m"], color="k", lw=0.8, ls="--")
    ax.plot(report["target_m"][0], report["impact_plane_m"], "k+", ms=12)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("z [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title(f"placed measured paths ({judge}: green caught, red not)", fontsize=9)
    fig.suptitle(
        f"catching recorded flights: {report['used']} of {report['flights']} used, "
        f"{len(report['skipped'])} skipped"
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run(args: argparse.Namespace) -> int:
    """The ``juggler evaluate catch`` handler."""
    from app.arguments import settings_from_args, write_json

    settings = settings_from_args(args)
    if args.impact_height is not None and not math.isfinite(args.impact_height):
        print("juggler evaluate catch: --impact-height must be a finite number", file=sys.stderr)
        return 2
    kinds = PREDICTORS if args.predictor == "both" else (args.predictor,)
    try:
        with Sweep.from_args(args, progress=True) as sweep:
            report, outcomes, placed = evaluate_catch(
                settings,
                args.trajectories,
                kinds,
                args.seed,
                args.rendered,
                args.impact_height,
                sweep,
            )
    except TrajectoryFileError as exc:
        print(f"juggler evaluate catch: {exc}", file=sys.stderr)
        return 2
    except ClusterError as exc:
        return cluster_error("evaluate catch", exc)
    out = Path(args.out)
    write_outputs(report, outcomes, placed, out)
    if args.json:
        write_json(args.json, report)
    caught = ", ".join(
        f"{k} {report['caught'][k]}/{report['used']}"
        + (
            f" (median miss {m * 1e3:.0f} mm)"
            if (m := report["miss_distance_m"][k]["median"]) is not None
            else ""
        )
        for k in kinds
    )
    print(
        f"evaluate catch: {report['flights']} flights, {report['used']} used, "
        f"{len(report['skipped'])} skipped; caught {caught}; {report['wall_seconds']:.0f} s → {out}"
    )
    return 0
