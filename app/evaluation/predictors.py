"""``juggler evaluate predictors``: the paper's Sec. V-A protocol (SPEC Sec. 6, steps 1–8).

1. throws (simulated from the 14 thrower styles at 60 Hz, or real recorded flights),
2. per-throw drag (and, in simulation, Magnus) fits and the Student-t mode of each,
3. 5 folds: the prior learned on four, the fifth tested,
4. linear KF, UKF and the batch MAP fit of the first N measurements, for N = 1 … 40,
5. mean, median, std per N; the figure; 6. the one-sided t-test at N = 15; 7. timing.

The fits, the process-noise tuning and the test throws are tasks on a ``cluster.Sweep``.
Recorded flights take any impact plane (the robot's range bounds only the live setting).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import numpy.typing as npt
from scipy import stats
from tqdm import tqdm

from core.errors import LocatedError
from core.physics import FlightModel
from core.prediction import (
    FlightFit,
    ImpactPrediction,
    ImpactTruth,
    MeasuredThrow,
    Prior,
    RecordedFlight,
    RecordedFlightError,
    default_prior,
    drag_coefficient_of,
    first_bounce,
    fit_flight,
    fitted_impact,
    learn_prior,
    magnus_coefficient_given_spin,
    make_predictor,
    measure_throw,
    student_t_mode,
)
from core.settings import Settings
from core.throws import sample_throw

from .cluster import Sweep

FloatArray = npt.NDArray[np.float64]
N_MAX = 40
FOLDS = 5
OUTLIER_LIMIT = 5.0  # errors above this (m, m/s, s) are outliers (SPEC 6 step 4)
T_TEST_N = 15
KINDS = ("linear", "ukf", "batch_fit")
FIGURE_MIN_SHARE = 0.25
DATA_SKIP_SAMPLES = 3  # samples near a launcher's mouth left out (the MPI data's README)
MIN_PRIOR_FLIGHTS = 10  # fewer training flights than this: the learned priors are guesses
MIN_FLIGHTS = 3  # every fold must train on at least two (a covariance needs two states)
MAX_PLANE_M = 100.0  # offline planes: any height a recording can have
MEASUREMENT_NOISE_M = 0.0015


class TrajectoryFileError(LocatedError, ValueError):
    """A trajectory CSV (or its folder) that cannot be used: ``path[:line]: problem``."""

    AT = "{where}:{at}"

    def __init__(self, path: str | Path, problem: str, line: int | None = None) -> None:
        super().__init__(path, problem, line)
        self.path, self.line = self.where, line


def read_trajectory_csv(path: str | Path) -> tuple[FloatArray, FloatArray]:
    """Read ``t,x,y,z`` rows (header optional, columns in that order unless the header names
    them, e.g. ``t_s,x_m,y_m,z_m``) → times (K,) s and positions (K, 3) m.

    Raises ``TrajectoryFileError`` naming the line of a missing column, a value that is not
    a finite number, or a time that does not increase.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise TrajectoryFileError(p, f"cannot be read: {exc}") from None
    order = [0, 1, 2, 3]
    rows: list[list[float]] = []
    last_t = -math.inf
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        cells = [c.strip() for c in line.split(",")]
        if not rows and lineno == _first_content_line(text) and not _is_number(cells[0]):
            order = _header_order(cells, p, lineno)
            continue
        if len(cells) < 4:
            raise TrajectoryFileError(p, f"expected 4 columns t,x,y,z, got {len(cells)}", lineno)
        try:
            vals = [float(cells[i]) for i in order]
        except ValueError:
            raise TrajectoryFileError(p, f"not a number in {line!r}", lineno) from None
        if not all(math.isfinite(v) for v in vals):
            raise TrajectoryFileError(p, f"value is NaN or infinite in {line!r}", lineno)
        if vals[0] <= last_t:
            raise TrajectoryFileError(
                p, f"time {vals[0]} does not increase (previous {last_t})", lineno
            )
        last_t = vals[0]
        rows.append(vals)
    if len(rows) < 2:
        raise TrajectoryFileError(p, f"need at least 2 samples, got {len(rows)}")
    arr = np.array(rows)
    return arr[:, 0], arr[:, 1:4]


def _first_content_line(text: str) -> int:
    for lineno, raw in enumerate(text.splitlines(), start=1):
        if raw.strip() and not raw.strip().startswith("#"):
            return lineno
    return 0


def _is_number(cell: str) -> bool:
    try:
        float(cell)
    except ValueError:
        return False
    return True


def _header_order(cells: list[str], path: Path, lineno: int) -> list[int]:
    names = [c.lower().split("_")[0] for c in cells]
    missing = [c for c in ("t", "x", "y", "z") if c not in names]
    if missing:
        raise TrajectoryFileError(
            path, f"header {','.join(cells)!r} lacks column(s) {','.join(missing)}", lineno
        )
    return [names.index(c) for c in ("t", "x", "y", "z")]


def resample(t: FloatArray, p: FloatArray, rate_hz: float) -> tuple[FloatArray, FloatArray]:
    """Positions linearly interpolated at ``rate_hz`` from ``t[0]`` to ``t[-1]``."""
    tt = np.arange(t[0], t[-1] + 1e-12, 1.0 / rate_hz)
    return tt, np.stack([np.interp(tt, t, p[:, k]) for k in range(3)], axis=1)


def subsample(t: FloatArray, rate_hz: float) -> FloatArray:
    """Indices of recorded samples spaced about ``1 / rate_hz`` apart (real jitter kept)."""
    period = 1.0 / rate_hz
    native = float(np.median(np.diff(t))) if t.size > 1 else period
    keep = [0]
    for i in range(1, t.size):
        if t[i] - t[keep[-1]] >= period - 0.5 * native:
            keep.append(i)
    return np.array(keep)


# --- throws ------------------------------------------------------------------------------


@dataclass(frozen=True)
class Flight:
    """One evaluated flight: its measurements (``measured``) and what is known about it."""

    measured: MeasuredThrow
    true_spin: FloatArray | None = None  # simulation only


def simulated_flights(
    settings: Settings, count: int, seed: int, rate_hz: float, progress: bool = True
) -> list[Flight]:
    """``count`` throws of the human thrower, each flying with its own C_D, C_M scattered by
    ``settings.sim.coefficient_scatter`` (so the predictors' model is not exact)."""
    rng = np.random.default_rng(seed)
    z_i = settings.controller.impact_height_m
    target = np.asarray(settings.controller.target_m)
    scatter = settings.sim.coefficient_scatter
    out: list[Flight] = []
    bar = tqdm(total=count, desc="throws", disable=not progress, leave=False)
    while len(out) < count:
        cd = settings.air.drag_coefficient * (1.0 + rng.normal(0.0, scatter))
        cm = settings.air.magnus_coefficient * (1.0 + rng.normal(0.0, scatter))
        model = FlightModel.from_coefficients(
            cd,
            cm,
            settings.ball.radius_m,
            settings.ball.mass_kg,
            settings.air.density_kg_m3,
            settings.air.gravity_m_s2,
        )
        throw = sample_throw(rng, model, target, z_i)
        m = measure_throw(throw, model, z_i, rng, rate_hz, MEASUREMENT_NOISE_M)
        if m is None or m.t.size < 3:
            continue
        out.append(Flight(m, throw.spin.copy()))
        bar.update()
    bar.close()
    return out


def load_recorded(path: Path, skip_samples: int = DATA_SKIP_SAMPLES) -> RecordedFlight:
    """One recorded flight file cut before its first bounce (the lowest sample kept), the
    first ``skip_samples`` left out; raises ``TrajectoryFileError`` or
    ``RecordedFlightError`` saying why it cannot be used."""
    t, p = read_trajectory_csv(path)
    t, p = t[skip_samples:], p[skip_samples:]
    if t.size < 3:
        raise RecordedFlightError(path.name, f"{t.size} samples after the first {skip_samples}")
    end = first_bounce(p[:, 2])
    return RecordedFlight(t[: end + 1], p[: end + 1], path.name)


def recorded_files(data_dir: str | Path) -> list[Path]:
    """The flight files of a data folder: every ``*.csv`` but ``index.csv``, sorted."""
    d = Path(data_dir)
    if not d.is_dir():
        raise TrajectoryFileError(d, "not a directory")
    files = sorted(f for f in d.glob("*.csv") if f.name != "index.csv")
    if not files:
        raise TrajectoryFileError(d, "no trajectory CSV files")
    return files


def skip_message(exc: Exception, path: Path) -> str:
    """Why a file is left out, starting with its name (``a.csv:3: time ...``)."""
    text = str(exc).replace(str(path), path.name)
    return text if text.startswith(path.name) else f"{path.name}: {text}"


def measured_crossing(flight: RecordedFlight, z_i: float) -> ImpactTruth | None:
    """The recorded flight's downward crossing of ``z_i`` on its smoothed path, if a sample
    lies below the plane (the crossing is interpolated, never extrapolated)."""
    t, p = flight.samples
    if not np.any(p[int(np.argmax(p[:, 2])) :, 2] < z_i):
        return None
    c = flight.crossing(z_i)
    return None if c is None else ImpactTruth(c.position, c.velocity, c.t)


PLANE_ABOVE_LOWEST_M = 0.02  # the default plane: this far above the flights' lowest points
TABLE_SPREAD_M = 0.15  # lowest points this far above the median are not on the table


def _lowest(flight: RecordedFlight) -> float:
    """The lowest sample after the flight's highest one (its bounce, if it has one)."""
    z = flight.p_data[:, 2]
    return float(np.min(z[int(np.argmax(z)) :]))


def default_plane(lows: list[float]) -> float:
    """The impact plane for a data set whose flights come down to ``lows`` (m): just above
    the highest of them that is still near the table (within ``TABLE_SPREAD_M`` of the
    median), so every flight that reaches the table crosses it with samples to spare."""
    if not lows:
        return math.nan
    near = [z for z in lows if z <= float(np.median(lows)) + TABLE_SPREAD_M]
    return round(max(near) + PLANE_ABOVE_LOWEST_M, 3)


@dataclass(frozen=True)
class RecordedSet:
    """The usable flights of a data folder and what is known about the rest."""

    flights: list[Flight]
    skipped: list[str]  # "file: why"
    impact_height_m: float
    noise_std_m: float | None  # the recordings' noise about their smoothed paths (median)
    files: int


def recorded_flights(data_dir: str | Path, z_i: float | None, rate_hz: float) -> RecordedSet:
    """Every flight in ``data_dir`` cut before its first bounce, measured at about
    ``rate_hz``, with its crossing of ``z_i`` as the truth (``z_i`` None:
    :func:`default_plane`, found from the data: any data set's table). A file that cannot
    be used is skipped with the reason, never fatal."""
    files = recorded_files(data_dir)
    loaded: list[RecordedFlight] = []
    skipped: list[str] = []
    for f in files:
        try:
            loaded.append(load_recorded(f))
        except (TrajectoryFileError, RecordedFlightError) as exc:
            skipped.append(skip_message(exc, f))
    if z_i is None:
        z_i = default_plane([_lowest(fl) for fl in loaded])
    flights: list[Flight] = []
    for fl in loaded:
        truth = measured_crossing(fl, z_i)
        if truth is None:
            skipped.append(
                f"{fl.name}: no downward crossing of z = {z_i} m before the bounce "
                f"(lowest point {_lowest(fl):.3f} m)"
            )
            continue
        t, p = fl.samples
        keep = subsample(t, rate_hz)
        keep = keep[t[keep] < truth.time]
        if keep.size < 3:
            skipped.append(f"{fl.name}: {keep.size} measurements before the crossing, need 3")
            continue
        flights.append(Flight(MeasuredThrow(t[keep], p[keep], truth, None, -1, fl.name)))
    noise = float(np.median([fl.noise_std_m for fl in loaded])) if loaded else None
    return RecordedSet(flights, skipped, float(z_i), noise, len(files))


# --- the protocol ------------------------------------------------------------------------


@dataclass
class Coefficients:
    drag: float
    magnus: float
    drag_samples: list[float] = field(default_factory=list)
    magnus_samples: list[float] = field(default_factory=list)
    magnus_fitted: bool = True


def _settings_with(settings: Settings, cd: float, cm: float, z_i: float) -> Settings:
    air = settings.air.model_copy(update={"drag_coefficient": cd, "magnus_coefficient": cm})
    ctl = settings.controller.model_copy(update={"impact_height_m": z_i})
    return settings.model_copy(update={"air": air, "controller": ctl})


def throw_coefficients(item: tuple[Flight, Settings]) -> tuple[float, float]:
    """One throw's ``C_D`` (drag free, spin free) and, where the true spin is known, ``C_M``
    (NaN otherwise: only ``C_M ω`` is observable from positions); NaNs if the fit fails."""
    fl, settings = item
    m = fl.measured
    fit = fit_flight(
        m.t, m.p, FlightModel.from_settings(settings.ball, settings.air), fit_drag=True
    )
    if not fit.success:
        return math.nan, math.nan
    cd = drag_coefficient_of(fit.model.k_drag, settings.ball, settings.air)
    cm = math.nan
    if fl.true_spin is not None:
        cm = magnus_coefficient_given_spin(
            fit.state[6:9], fl.true_spin, m.p[-1] - m.p[0], settings.air.magnus_coefficient
        )
    return cd, cm


def fit_task(item: tuple[MeasuredThrow, FlightModel]) -> FlightFit:
    """The LM fit of one throw with a fixed model (a task)."""
    m, model = item
    return fit_flight(m.t, m.p, model)


def coefficients_from(cd: FloatArray, cm: FloatArray, settings: Settings) -> Coefficients:
    cd_mode = student_t_mode(cd)[0]
    finite_cm = cm[np.isfinite(cm)]
    if finite_cm.size >= 3:
        return Coefficients(cd_mode, student_t_mode(finite_cm)[0], list(cd), list(cm), True)
    return Coefficients(cd_mode, settings.air.magnus_coefficient, list(cd), [], False)


@dataclass
class FlightErrors:
    """Errors (n_max,) per predictor for one flight; NaN where there is no prediction."""

    position: dict[str, FloatArray]
    speed: dict[str, FloatArray]
    time: dict[str, FloatArray]


def _empty_errors(n_max: int) -> FlightErrors:
    def blank() -> dict[str, FloatArray]:
        return {k: np.full(n_max, np.nan) for k in KINDS}

    return FlightErrors(blank(), blank(), blank())


def evaluate_flight(
    m: MeasuredThrow,
    truth: ImpactTruth,
    settings: Settings,
    priors: dict[str, Prior],
    timings: dict[str, list[float]] | None = None,
    batch_fit: bool = True,
    kinds: Sequence[str] = ("linear", "ukf"),
    n_max: int = N_MAX,
) -> FlightErrors:
    """Feed the flight to the predictors and the batch fit, N = 1 … min(n_max, K).

    ``priors`` per predictor kind, each learned with its own model ("ukf" also serves the
    batch fit). After a gated measurement a predictor's answer is its last prediction, as
    a consumer in the loop would hold it.
    """
    errs = _empty_errors(n_max)
    n_avail = min(n_max, m.t.size)
    for kind in kinds:
        pred = make_predictor(kind, settings, priors[kind])  # type: ignore[arg-type]
        last: ImpactPrediction | None = None
        for i in range(n_avail):
            t0 = time.perf_counter()
            out = pred.update(float(m.t[i]), m.p[i])
            if timings is not None:
                timings[kind].append(time.perf_counter() - t0)
            if isinstance(out, ImpactPrediction):
                last = out
            elif not out.reason.startswith("measurement rejected"):
                last = None
            if last is not None:
                _record(errs, kind, i, last.position, last.velocity, last.time, truth)
    if batch_fit:
        model = FlightModel.from_settings(settings.ball, settings.air)
        z_i = settings.controller.impact_height_m
        start = None
        for i in range(n_avail):
            fit = fit_flight(m.t[: i + 1], m.p[: i + 1], model, prior=priors["ukf"], start=start)
            start = fit.state
            imp = fitted_impact(fit, z_i, step_s=settings.predictor.step_s)
            if imp is not None:
                _record(errs, "batch_fit", i, imp[0], imp[1], imp[2], truth)
    return errs


# process-noise candidates (accel std, m/s²), tuned on each fold's training throws
PROCESS_NOISE_GRID = {
    "linear": (0.5, 1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0),
    "ukf": (0.01, 0.03, 0.1, 0.3, 1.0, 3.0),
}
TUNING_THROWS = 60
TUNING_N = (5, 25)  # the objective: mean over these N of the median impact position error


def process_noise_score(
    item: tuple[str, float, Sequence[Flight], Settings, Prior],
) -> float:
    """The tuning objective of process noise ``q`` for predictor ``kind`` on ``flights``
    (training throws only): the mean over N in ``TUNING_N`` of the median position error."""
    kind, q, flights, settings, prior = item
    field_name = "linear_process_std" if kind == "linear" else "ukf_process_std"
    pred = settings.predictor.model_copy(update={field_name: q})
    s = settings.model_copy(update={"predictor": pred})
    rows = [
        evaluate_flight(
            f.measured, f.measured.truth, s, {kind: prior}, None, False, (kind,), max(TUNING_N)
        ).position[kind]
        for f in flights
    ]
    a = np.array(rows)[:, TUNING_N[0] - 1 : TUNING_N[1]]
    a[a > OUTLIER_LIMIT] = np.nan
    with np.errstate(all="ignore"):
        med = np.nanmedian(a, axis=0) if np.isfinite(a).any() else np.array([np.inf])
    return float(np.nanmean(med)) if np.isfinite(med).any() else math.inf


def evaluate_task(
    item: tuple[MeasuredThrow, ImpactTruth, Settings, dict[str, Prior], int],
) -> tuple[FlightErrors, dict[str, list[float]]]:
    """One test throw through both predictors and the batch fit, with its timings."""
    m, truth, settings, priors, n_max = item
    timings: dict[str, list[float]] = {"linear": [], "ukf": []}
    return evaluate_flight(m, truth, settings, priors, timings, n_max=n_max), timings


def _record(
    errs: FlightErrors,
    kind: str,
    i: int,
    pos: FloatArray,
    vel: FloatArray,
    t_i: float,
    truth: ImpactTruth,
) -> None:
    errs.position[kind][i] = float(np.linalg.norm(pos - truth.position))
    errs.speed[kind][i] = float(np.linalg.norm(vel - truth.velocity))
    errs.time[kind][i] = abs(t_i - truth.time)


def _stats(a: FloatArray) -> tuple[list, list, list]:
    """Column mean, median, std of (throws, N) ignoring NaN; None where a column is empty."""
    mean: list = []
    med: list = []
    std: list = []
    for col in a.T:
        v = col[np.isfinite(col)]
        empty = v.size == 0
        mean.append(None if empty else float(v.mean()))
        med.append(None if empty else float(np.median(v)))
        std.append(None if empty else float(v.std()))
    return mean, med, std


def one_sided_p(linear: FloatArray, ukf: FloatArray) -> float | None:
    """p-value of the paired one-sided t-test of H0 "linear error ≤ UKF error"."""
    ok = np.isfinite(linear) & np.isfinite(ukf)
    if ok.sum() < 3:
        return None
    res = stats.ttest_rel(linear[ok], ukf[ok], alternative="greater")
    return float(res.pvalue)


@dataclass(frozen=True)
class EvaluationResult:
    report: dict
    errors_rows: list[list]
    priors: dict[str, Prior]
    """Priors learned on all flights (for ``juggler predict --prior`` and the live system)."""


def learn_priors(
    indices: npt.NDArray[np.int_], fits: dict[int, FlightFit], ballistic: dict[int, FlightFit]
) -> dict[str, Prior]:
    """Each predictor's prior, learned with its own model from the flights ``indices``:
    the UKF's from the full-model ``fits``, the linear KF's from the ballistic fits (its
    velocity is the one a drag-free parabola needs); both shrunk towards the default
    prior's spread (only its spread: a data set has its own frame)."""
    broad = default_prior(Settings()).cov
    linear_states = [
        np.concatenate([ballistic[int(i)].state[0:6], np.zeros(3)])
        for i in indices
        if ballistic[int(i)].success
    ]
    return {
        "ukf": learn_prior(
            np.array([fits[int(i)].state for i in indices if fits[int(i)].success]), broad
        ),
        "linear": learn_prior(np.array(linear_states), broad),
    }


def run_protocol(
    flights: Sequence[Flight],
    settings: Settings,
    z_i: float,
    rate_hz: float,
    truth_kind: str,
    coefficient_scope: str,
    seed: int,
    progress: bool = True,
    n_max: int = N_MAX,
    sweep: Sweep | None = None,
) -> EvaluationResult:
    """Steps 2–7 on ``flights``. ``coefficient_scope`` "all": C_D, C_M fitted once on all
    throws (simulation, as the paper); "folds": on each fold's training throws (real data).
    ``truth_kind``: "simulator" | "lm_fit" | "measured". ``z_i``: any plane (offline).
    Folds: ``FOLDS``, or one per flight when there are fewer. The fits, the tuning and the
    test throws are tasks on ``sweep`` (in-process if None); the results do not depend on
    where they ran."""
    sweep = sweep if sweep is not None else Sweep(progress=progress)
    base = _settings_with(
        settings, settings.air.drag_coefficient, settings.air.magnus_coefficient, z_i
    )
    n = len(flights)
    coefs = sweep.map(throw_coefficients, [(fl, base) for fl in flights], "C_D/C_M fits")
    cd_all = np.array([c[0] for c in coefs])
    cm_all = np.array([c[1] for c in coefs])
    overall = coefficients_from(cd_all, cm_all, base)
    rng = np.random.default_rng(seed)
    order = rng.permutation(n)
    folds = np.array_split(order, min(FOLDS, n))
    fold_settings = []
    for test_idx in folds:
        train_idx = np.setdiff1d(order, test_idx)
        if coefficient_scope == "folds":
            coef = coefficients_from(cd_all[train_idx], cm_all[train_idx], base)
        else:
            coef = overall
        fold_settings.append((coef, _settings_with(settings, coef.drag, coef.magnus, z_i)))
    final = _settings_with(settings, overall.drag, overall.magnus, z_i)

    # every LM fit the folds and the final priors need, each (flight, model) once
    def model_of(s: Settings) -> FlightModel:
        return FlightModel.from_settings(s.ball, s.air)

    ballistic = FlightModel.ballistic(settings.air.gravity_m_s2)
    wanted: dict[tuple[int, FlightModel], None] = {}
    for test_idx, (_, fs) in zip(folds, fold_settings, strict=True):
        need = order if truth_kind == "lm_fit" else np.setdiff1d(order, test_idx)
        for i in need:
            wanted[(int(i), model_of(fs))] = None
    for i in order:
        wanted[(int(i), model_of(final))] = None
        wanted[(int(i), ballistic)] = None
    keys = list(wanted)
    fitted = sweep.map(fit_task, [(flights[i].measured, mdl) for i, mdl in keys], "LM fits")
    fit_of = dict(zip(keys, fitted, strict=True))
    ballistic_fits = {i: fit_of[(i, ballistic)] for i in range(n)}

    fold_priors = []
    tuning_items = []
    for test_idx, (_, fs) in zip(folds, fold_settings, strict=True):
        train_idx = np.setdiff1d(order, test_idx)
        fits = {int(i): fit_of[(int(i), model_of(fs))] for i in train_idx}
        priors = learn_priors(train_idx, fits, ballistic_fits)
        fold_priors.append(priors)
        tuning = [flights[i] for i in train_idx[:TUNING_THROWS]]
        for kind in ("linear", "ukf"):
            for q in PROCESS_NOISE_GRID[kind]:
                tuning_items.append((kind, q, tuning, fs, priors[kind]))
    scores = sweep.map(process_noise_score, tuning_items, "process-noise tuning")
    best: list[dict[str, float]] = [{} for _ in folds]
    best_score: list[dict[str, float]] = [{} for _ in folds]
    per_fold = len(tuning_items) // len(folds)
    for j, (item, score) in enumerate(zip(tuning_items, scores, strict=True)):
        f, kind, q = j // per_fold, item[0], item[1]
        if kind not in best[f] or score < best_score[f][kind]:
            best[f][kind], best_score[f][kind] = q, score

    pos = {k: np.full((n, n_max), np.nan) for k in KINDS}
    spd = {k: np.full((n, n_max), np.nan) for k in KINDS}
    tim = {k: np.full((n, n_max), np.nan) for k in KINDS}
    timings: dict[str, list[float]] = {"linear": [], "ukf": []}
    fold_of = np.full(n, -1, dtype=int)
    fold_info = []
    lm_truth_error: list[float] = []
    eval_items, eval_index = [], []
    for f, test_idx in enumerate(folds):
        coef, fs = fold_settings[f]
        q_lin, q_ukf = best[f]["linear"], best[f]["ukf"]
        fs = fs.model_copy(
            update={
                "predictor": fs.predictor.model_copy(
                    update={"linear_process_std": q_lin, "ukf_process_std": q_ukf}
                )
            }
        )
        fold_info.append(
            {
                "fold": f,
                "train": int(n - test_idx.size),
                "test": int(test_idx.size),
                "C_D": coef.drag,
                "C_M": coef.magnus,
                "linear_process_std": q_lin,
                "ukf_process_std": q_ukf,
            }
        )
        for i in test_idx:
            m = flights[i].measured
            truth = m.truth
            if truth_kind == "lm_fit":
                imp = fitted_impact(fit_of[(int(i), model_of(fs))], z_i)
                if imp is None:
                    continue
                truth = ImpactTruth(imp[0], imp[1], imp[2])
                lm_truth_error.append(float(np.linalg.norm(imp[0] - m.truth.position)))
            eval_items.append((m, truth, fs, fold_priors[f], n_max))
            eval_index.append((int(i), f))
    evaluated = sweep.map(evaluate_task, eval_items, "evaluate")
    for (i, f), (e, tm) in zip(eval_index, evaluated, strict=True):
        for k in KINDS:
            pos[k][i], spd[k][i], tim[k][i] = e.position[k], e.speed[k], e.time[k]
        for k in timings:
            timings[k].extend(tm[k])
        fold_of[i] = f

    outliers = {}
    rows: list[list] = []
    for k in KINDS:
        bad = (pos[k] > OUTLIER_LIMIT) | (spd[k] > OUTLIER_LIMIT) | (tim[k] > OUTLIER_LIMIT)
        outliers[k] = int(bad.sum())
        for i in range(n):
            for j in range(n_max):
                if np.isfinite(pos[k][i, j]):
                    rows.append(
                        [
                            i,
                            int(fold_of[i]),
                            flights[i].measured.name or str(flights[i].measured.style),
                            j + 1,
                            k,
                            pos[k][i, j],
                            spd[k][i, j],
                            tim[k][i, j],
                            bool(bad[i, j]),
                        ]
                    )
        pos[k][bad] = np.nan
        spd[k][bad] = np.nan
        tim[k][bad] = np.nan

    per_n: dict = {"N": list(range(1, n_max + 1))}
    for k in KINDS:
        pm, pmed, pstd = _stats(pos[k])
        sm, smed, sstd = _stats(spd[k])
        tm, tmed, _ = _stats(tim[k])
        per_n[k] = {
            "pos_rse_mean": pm,
            "pos_rse_median": pmed,
            "pos_rse_std": pstd,
            "speed_rse_mean": sm,
            "speed_rse_median": smed,
            "speed_rse_std": sstd,
            "time_abs_mean": tm,
            "time_abs_median": tmed,
            "count": [int(np.isfinite(c).sum()) for c in pos[k].T],
        }
    j = min(T_TEST_N, n_max) - 1
    report = {
        "throws": n,
        "rate_hz": rate_hz,
        "impact_height_m": z_i,
        "outliers": outliers,
        "outlier_limit": OUTLIER_LIMIT,
        "cd_cm_fit": {
            "C_D": overall.drag,
            "C_M": overall.magnus,
            "C_M_fitted": overall.magnus_fitted,
            "C_D_samples_median": float(np.nanmedian(cd_all)),
            "C_M_samples_median": (
                float(np.nanmedian(cm_all)) if np.isfinite(cm_all).any() else None
            ),
            "scope": "all throws" if coefficient_scope == "all" else "each fold's training throws",
            "note": (
                "C_M is only observable together with the unmeasured spin (as C_M·ω); it is "
                "fitted where the true spin is known (simulation) and otherwise kept at the "
                "settings value"
            ),
        },
        "folds": fold_info,
        "per_n": per_n,
        "ttest_n15": {
            "position_p": one_sided_p(pos["linear"][:, j], pos["ukf"][:, j]),
            "speed_p": one_sided_p(spd["linear"][:, j], spd["ukf"][:, j]),
            "time_p": one_sided_p(tim["linear"][:, j], tim["ukf"][:, j]),
            "test": "paired one-sided t-test, H0: linear error <= UKF error",
            "n": j + 1,
        },
        # the median: on a shared machine the mean measures the neighbours' load
        "ms_per_measurement": {
            k: float(np.median(v) * 1e3) if v else None for k, v in timings.items()
        },
        "ms_per_measurement_mean": {
            k: float(np.mean(v) * 1e3) if v else None for k, v in timings.items()
        },
        "truth": truth_kind,
    }
    if lm_truth_error:
        report["lm_fit_truth_vs_simulator_median_m"] = float(np.median(lm_truth_error))
    all_fits = {int(i): fit_of[(int(i), model_of(final))] for i in order}
    priors = learn_priors(order, all_fits, ballistic_fits)
    report["priors"] = {k: f"prior_{k}.json" for k in priors}
    return EvaluationResult(report, rows, priors)


# --- outputs -------------------------------------------------------------------------------


def write_outputs(result: EvaluationResult, out_dir: Path, title: str) -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "report.json").write_text(
        json.dumps(result.report, indent=2) + "\n", encoding="utf-8"
    )
    with open(out_dir / "errors.csv", "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(
            [
                "throw",
                "fold",
                "source",
                "n",
                "predictor",
                "position_error_m",
                "speed_error_m_s",
                "time_error_s",
                "outlier",
            ]
        )
        w.writerows(result.errors_rows)
    for kind, prior in result.priors.items():
        (out_dir / f"prior_{kind}.json").write_text(
            json.dumps(prior.to_json()) + "\n", encoding="utf-8"
        )
    plot_figure(result.report, out_dir / "figure.png", title)


def plot_figure(report: dict, path: Path, title: str) -> None:
    """The paper's Fig. 6: impact position (left) and speed (right) error against N;
    linear KF red, UKF green, batch fit blue; mean solid, median dashed, ±1 std dotted."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    per_n = report["per_n"]
    ns = np.array(per_n["N"])
    # a tail of N that only a few long flights reach is noise, not a trend
    min_count = max(3, int(math.ceil(FIGURE_MIN_SHARE * report["throws"])))
    colours = {"linear": "tab:red", "ukf": "tab:green", "batch_fit": "tab:blue"}
    labels = {"linear": "linear KF", "ukf": "UKF", "batch_fit": "batch fit (first N)"}
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.8))
    for ax, key, unit, name in (
        (axes[0], "pos", "m", "impact position"),
        (axes[1], "speed", "m/s", "impact speed"),
    ):
        top = 0.0
        for k in KINDS:
            d = per_n[k]
            few = np.array(d["count"]) < min_count
            mean, med, std = (
                np.where(few, np.nan, _arr(d[f"{key}_rse_{s}"])) for s in ("mean", "median", "std")
            )
            c = colours[k]
            lw = {"linear": 1.6, "ukf": 2.4, "batch_fit": 1.0}[k]  # the fit drawn over the UKF
            ax.plot(ns, mean, "-", color=c, lw=lw, label=f"{labels[k]} mean")
            ax.plot(ns, med, "--", color=c, lw=lw, label=f"{labels[k]} median")
            ax.plot(ns, mean + std, ":", color=c, lw=1.0)
            ax.plot(ns, np.maximum(mean - std, 0.0), ":", color=c, lw=1.0)
            tail = (mean + std)[ns >= 3]
            if np.isfinite(tail).any():
                top = max(top, float(np.nanmax(tail)))
        ax.set_xlabel("number of measurements N")
        ax.set_ylabel(f"{name} error [{unit}]")
        ax.set_xlim(1, ns[-1])
        ax.set_ylim(0.0, top * 1.05 if top > 0 else 1.0)
        ax.grid(True, alpha=0.3)
        ax.set_title(f"{name} (±1 std dotted)")
    axes[0].legend(fontsize=8, ncol=1)
    fig.suptitle(f"{title}; N shown where at least {min_count} flights last that long")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _arr(values: list) -> FloatArray:
    return np.array([np.nan if v is None else v for v in values], dtype=float)


def run(args: argparse.Namespace) -> int:
    """Entry point of ``juggler evaluate predictors`` (``args`` from its parser)."""
    from app.arguments import settings_from_args

    from .cluster import ClusterError, cluster_error

    settings = settings_from_args(args)
    show = not args.no_progress
    count = 150 if args.quick and args.throws is None else (args.throws or 746)
    rate = float(args.rate)
    z_arg = args.impact_height
    if z_arg is not None and not (math.isfinite(z_arg) and abs(z_arg) <= MAX_PLANE_M):
        print(
            f"juggler evaluate predictors: --impact-height must be a number within "
            f"±{MAX_PLANE_M:g} m, got {z_arg}",
            file=sys.stderr,
        )
        return 2
    t_start = time.perf_counter()
    try:
        with Sweep.from_args(args, show) as sweep:
            if args.data:
                data = recorded_flights(args.data, z_arg, rate)
                flights, z_i = data.flights, data.impact_height_m
                for why in data.skipped:
                    print(f"juggler evaluate predictors: skipped {why}", file=sys.stderr)
                if args.throws is not None:
                    flights = flights[: args.throws]
                if len(flights) < MIN_FLIGHTS:
                    print(
                        f"juggler evaluate predictors: {len(flights)} usable flights of "
                        f"{data.files} in {args.data} (z_i = {z_i} m); need at least "
                        f"{MIN_FLIGHTS}",
                        file=sys.stderr,
                    )
                    return 2
                warnings = []
                train = len(flights) - math.ceil(len(flights) / min(FOLDS, len(flights)))
                if train < MIN_PRIOR_FLIGHTS:
                    warnings.append(
                        f"priors learned from only {train} flights per fold (fewer than "
                        f"{MIN_PRIOR_FLIGHTS}): they lean on the broad default prior"
                    )
                # the filters' measurement noise is the recordings' own
                noise = data.noise_std_m or settings.predictor.measurement_std_m
                settings = settings.model_copy(
                    update={
                        "predictor": settings.predictor.model_copy(
                            update={"measurement_std_m": noise}
                        )
                    }
                )
                for w in warnings:
                    print(f"juggler evaluate predictors: warning: {w}", file=sys.stderr)
                result = run_protocol(
                    flights,
                    settings,
                    z_i,
                    rate,
                    "measured",
                    "folds",
                    args.seed,
                    show,
                    args.n_max,
                    sweep,
                )
                result.report.update(
                    data=str(args.data),
                    files=data.files,
                    skipped=data.skipped,
                    warnings=warnings,
                    measurement_std_m=noise,
                )
                title = f"recorded flights ({len(flights)} of {data.files}), z_i = {z_i} m"
            else:
                z_i = z_arg if z_arg is not None else settings.controller.impact_height_m
                if z_i != settings.controller.impact_height_m:
                    settings = _settings_with(
                        settings,
                        settings.air.drag_coefficient,
                        settings.air.magnus_coefficient,
                        z_i,
                    )
                flights = simulated_flights(settings, count, args.seed, rate, show)
                result = run_protocol(
                    flights,
                    settings,
                    z_i,
                    rate,
                    args.truth,
                    "all",
                    args.seed,
                    show,
                    args.n_max,
                    sweep,
                )
                title = f"simulated human throws ({count}), z_i = {z_i} m, truth: {args.truth}"
            result.report["ran_on"] = sweep.description
    except ClusterError as exc:
        return cluster_error("evaluate predictors", exc)
    out = Path(args.out)
    write_outputs(result, out, title)
    rep = result.report
    j = min(T_TEST_N, args.n_max) - 1
    med = {k: rep["per_n"][k]["pos_rse_median"][j] for k in KINDS}
    sp = {k: rep["per_n"][k]["speed_rse_median"][j] for k in KINDS}
    print(
        f"evaluate predictors: {rep['throws']} throws, N={j + 1} median position error "
        f"linear {_fmt(med['linear'])} / UKF {_fmt(med['ukf'])} / fit {_fmt(med['batch_fit'])} m, "
        f"speed {_fmt(sp['linear'])} / {_fmt(sp['ukf'])} / {_fmt(sp['batch_fit'])} m/s, "
        f"p = {_fmt(rep['ttest_n15']['position_p'])}, {_fmt(rep['ttest_n15']['speed_p'])}, "
        f"{_fmt(rep['ttest_n15']['time_p'])}; {time.perf_counter() - t_start:.0f} s → {out}"
    )
    return 0


def _fmt(v: float | None) -> str:
    return "n/a" if v is None else f"{v:.3g}"
