"""``juggler tune``: Optuna over the controller's and the predictor's tunables.

Each trial is a juggling evaluation (``juggling.evaluate_throws``: every throw a task on the
sweep) of the same throws — thrower style ``i mod 14`` for throw ``i``, the same seeds in
every trial, so trials differ by their parameters only — with faults on. The objective is
robust: the worst thrower style's mean bounces (each throw capped at ``--bounces``), plus up
to one for keeping the hits near the target (``1 − mean offset / OFFSET_SCALE_M``): once
every style reaches the cap, a ball kept centred is the one that lasts. The study lives in an SQLite file by default
(or any ``--storage`` URL Optuna takes, for a shared database): running the command again
continues it up to ``--trials``. At the end the best trial's settings are written as TOML
(load them with ``--config``), with figures, and validated against the defaults on fresh
throws whose seeds no trial used.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from core.settings import Settings
from core.throws import THROWER_STYLES
from hardware.sim import FaultPlan

from .cluster import Sweep
from .juggling import evaluate_throws

STUDY_NAME = "juggler-tune"
VALIDATION_SEED_OFFSET = 1_000_003  # validation throws' seeds: a stream no trial draws from
OFFSET_SCALE_M = 0.1  # hits this far from the target on average earn nothing for centring


@dataclass(frozen=True)
class Tunable:
    """One tuned setting: its dotted name, search bounds (inside the setting's own), scale."""

    name: str
    low: float
    high: float
    log: bool = False


CONTROLLER_TUNABLES = (
    Tunable("controller.pid_kp", 0.0, 1.0),
    Tunable("controller.pid_ki", 0.0, 0.3),
    Tunable("controller.pid_kd", 0.0, 0.1),
    Tunable("controller.apex_height_m", 0.3, 0.9),
    Tunable("controller.t0_s", 0.06, 0.11),
    Tunable("controller.delta_t_s", 0.05, 0.2),
    Tunable("controller.delta_z_m", 0.02, 0.1),
    Tunable("controller.converge_pos_std_m", 0.003, 0.03, log=True),
    Tunable("controller.converge_time_std_s", 0.003, 0.03, log=True),
    Tunable("predictor.measurement_std_m", 0.0005, 0.005, log=True),
)
PROCESS_NOISE = {
    "ukf": Tunable("predictor.ukf_process_std", 0.03, 3.0, log=True),
    "linear": Tunable("predictor.linear_process_std", 1.0, 64.0, log=True),
}


def tunables(settings: Settings) -> tuple[Tunable, ...]:
    """What is tuned: the controller's gains, apex hold, stroke and sample-and-hold
    thresholds, and the configured predictor's noise terms."""
    return (*CONTROLLER_TUNABLES, PROCESS_NOISE[settings.predictor.kind])


def current_values(settings: Settings, space: tuple[Tunable, ...]) -> dict[str, float]:
    """The settings' values of the tuned names (the defaults trial)."""
    out = {}
    for t in space:
        section, field = t.name.split(".")
        value = getattr(getattr(settings, section), field)
        # a maximum-impulse setting (no apex hold) starts the search at the hold's default
        out[t.name] = float(value) if value is not None else 0.5
    return out


def with_values(settings: Settings, values: dict[str, float]) -> Settings:
    """A copy of ``settings`` with ``values`` (dotted names), validated by the models."""
    sections: dict[str, dict[str, float]] = {}
    for name, value in values.items():
        section, field = name.split(".")
        sections.setdefault(section, {})[field] = value
    update = {
        section: getattr(settings, section).model_validate(
            getattr(settings, section).model_dump() | fields
        )
        for section, fields in sections.items()
    }
    return settings.model_copy(update=update)


def style_throws(count: int) -> list[int | None]:
    """Thrower style of each throw: every style in turn."""
    return [i % len(THROWER_STYLES) for i in range(count)]


@dataclass(frozen=True)
class Score:
    objective: float
    worst_style_mean: float
    mean_bounces: float
    hit_offset_m: float | None
    caught: int
    reached: int
    throws: int


def score(report: dict) -> Score:
    """The robust objective of a juggling report (see the module's docstring)."""
    by_style = report["mean_bounces_by_style"]
    worst = min(by_style.values()) if by_style else 0.0
    mean = float(np.mean(report["bounces"])) if report["bounces"] else 0.0
    offset = report["mean_hit_offset_m"]
    centring = 0.0 if offset is None else max(0.0, 1.0 - offset / OFFSET_SCALE_M)
    return Score(
        float(worst) + centring,
        float(worst),
        mean,
        offset,
        int(report["caught"]),
        int(report["reached_bounces"]),
        int(report["throws"]),
    )


def evaluate_settings(
    settings: Settings, throws: int, bounces: int, seed: int, faults: FaultPlan, sweep: Sweep
) -> tuple[Score, dict]:
    report = evaluate_throws(
        settings,
        [None] * throws,
        bounces,
        seed,
        faults=faults,
        progress=sweep.progress,
        sweep=sweep,
        styles=style_throws(throws),
    )
    return score(report), report


def write_toml(path: Path, values: dict[str, float], header: str) -> None:
    """The tuned values as a settings file (``--config``): one table per section."""
    sections: dict[str, dict[str, float]] = {}
    for name, value in sorted(values.items()):
        section, field = name.split(".")
        sections.setdefault(section, {})[field] = value
    lines = [f"# {line}" for line in header.splitlines()]
    for section, fields in sections.items():
        lines.append(f"\n[{section}]")
        lines.extend(f"{field} = {value!r}" for field, value in fields.items())
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")


def write_figures(study: object, out: Path) -> list[str]:
    """Optimisation history and parameter importances (Optuna's matplotlib plots)."""
    import warnings

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from optuna.visualization import matplotlib as ovm

    written = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # Optuna marks its matplotlib plots experimental
        ax = ovm.plot_optimization_history(study)
        ax.set_ylabel("objective: worst style's mean bounces + centring")
        ax.figure.set_size_inches(8, 4.5)
        ax.figure.tight_layout()
        ax.figure.savefig(out / "history.png", dpi=110)
        plt.close(ax.figure)
        written.append("history.png")
        complete = [t for t in study.trials if t.state.name == "COMPLETE"]  # type: ignore[attr-defined]
        if len(complete) >= 2 and len({t.value for t in complete}) > 1:
            ax = ovm.plot_param_importances(study)
            ax.figure.set_size_inches(8, 4.5)
            ax.figure.tight_layout()
            ax.figure.savefig(out / "importances.png", dpi=110)
            plt.close(ax.figure)
            written.append("importances.png")
    return written


def tune(
    settings: Settings,
    trials: int,
    throws: int,
    bounces: int,
    seed: int,
    storage: str,
    out: Path,
    faults: FaultPlan,
    validate: int,
    sweep: Sweep,
    study_name: str = STUDY_NAME,
) -> dict:
    """Run (or continue) the study up to ``trials`` complete trials; write ``best.toml``,
    the figures and ``report.json`` in ``out``; return the report."""
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    space = tunables(settings)
    study = optuna.create_study(
        study_name=study_name,
        storage=storage,
        direction="maximize",
        sampler=optuna.samplers.TPESampler(seed=seed),
        load_if_exists=True,
    )
    defaults = current_values(settings, space)
    if not study.trials:
        study.enqueue_trial(defaults)  # the defaults are trial 0: tuned can only beat them
    done = sum(t.state == optuna.trial.TrialState.COMPLETE for t in study.trials)
    bar = tqdm(total=trials, initial=min(done, trials), desc="trials", disable=not sweep.progress)

    def objective(trial: optuna.Trial) -> float:
        values = {t.name: trial.suggest_float(t.name, t.low, t.high, log=t.log) for t in space}
        s, _ = evaluate_settings(
            with_values(settings, values), throws, bounces, seed, faults, sweep
        )
        trial.set_user_attr("mean_bounces", s.mean_bounces)
        trial.set_user_attr("worst_style_mean", s.worst_style_mean)
        trial.set_user_attr("caught", s.caught)
        trial.set_user_attr("hit_offset_m", s.hit_offset_m)
        return s.objective

    def advance(study: optuna.Study, trial: optuna.trial.FrozenTrial) -> None:
        bar.update()
        bar.set_postfix(best=round(study.best_value, 3))

    t0 = time.perf_counter()
    if trials > done:
        study.optimize(objective, n_trials=trials - done, callbacks=[advance])
    bar.close()
    tuning_wall = time.perf_counter() - t0
    best = study.best_trial
    tuned = with_values(settings, best.params)
    out.mkdir(parents=True, exist_ok=True)
    write_toml(
        out / "best.toml",
        best.params,
        f"juggler tune: study {study_name!r}, trial {best.number} of "
        f"{len(study.trials)}, objective {best.value:.3f}\n"
        f"(worst style's mean bounces + centring, {throws} throws, cap {bounces}, faults "
        f"{','.join(faults.names) or 'none'}); load with --config",
    )
    figures = write_figures(study, out)
    validation = {}
    vseed = seed + VALIDATION_SEED_OFFSET
    for label, s in (("defaults", settings), ("tuned", tuned)):
        sc, rep = evaluate_settings(s, validate, bounces, vseed, faults, sweep)
        validation[label] = {
            "throws": sc.throws,
            "caught": sc.caught,
            "reached_bounces": sc.reached,
            "mean_bounces": round(sc.mean_bounces, 3),
            "worst_style_mean_bounces": round(sc.worst_style_mean, 3),
            "mean_hit_offset_m": sc.hit_offset_m,
            "objective": round(sc.objective, 4),
            "drops_by_cause": rep["drops_by_cause"],
        }
    complete = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    report = {
        "study": study_name,
        "storage": storage,
        "trials": len(complete),
        "trials_this_run": max(0, trials - done),
        "tuning_wall_seconds": round(tuning_wall, 1),
        "throws_per_trial": throws,
        "bounces_cap": bounces,
        "faults": list(faults.names),
        "seed": seed,
        "predictor": settings.predictor.kind,
        "best": {"trial": best.number, "objective": best.value, "params": best.params},
        "defaults": {"objective": _defaults_value(study, defaults), "params": defaults},
        "validation": {"seed": vseed, "throws": validate, **validation},
        "files": ["best.toml", *figures],
        "ran_on": sweep.description,
    }
    (out / "report.json").write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    return report


def _defaults_value(study: object, defaults: dict[str, float]) -> float | None:
    """The tuning objective of the defaults trial (the study's first), if it ran."""
    first = study.trials[0] if study.trials else None  # type: ignore[attr-defined]
    if first is None or first.value is None:
        return None
    same = all(math.isclose(first.params.get(k, math.nan), v) for k, v in defaults.items())
    return float(first.value) if same else None


def default_storage(out: Path) -> str:
    return f"sqlite:///{(out / 'study.db').resolve()}"
