"""``juggler tune``: tune the controller and the predictor with Optuna on the batch
simulation, trial by trial on one process or a Dask cluster (``app.evaluation.tuning``)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    from app.arguments import add_settings_arguments
    from app.evaluation.cluster import add_cluster_arguments

    p = sub.add_parser(
        "tune",
        help="Optuna over the controller's and predictor's tunables (batch juggling)",
    )
    p.add_argument("--trials", type=_at_least(1), default=40, help="complete trials wanted")
    p.add_argument("--throws", type=_at_least(1), default=28, help="throws per trial")
    p.add_argument("--bounces", type=_at_least(1), default=20, help="bounce cap per throw")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--storage",
        metavar="URL",
        help="Optuna storage, e.g. postgresql://host/db (default: sqlite OUT/study.db)",
    )
    p.add_argument(
        "--study", default=None, metavar="NAME", help="study name (default juggler-tune)"
    )
    p.add_argument("--out", metavar="DIR", default="evaluation/tune")
    p.add_argument(
        "--faults",
        metavar="SPEC",
        default="drop:0.01,udp-loss:0.01",
        help="faults on during every trial (default drop:0.01,udp-loss:0.01; '' for none)",
    )
    p.add_argument(
        "--validate",
        type=_at_least(1),
        default=100,
        metavar="N",
        help="fresh throws the best trial and the defaults are compared on (default 100)",
    )
    add_cluster_arguments(p)
    add_settings_arguments(p)
    p.set_defaults(handler=run)


def _at_least(low: int):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be a whole number, got {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"must be at least {low}, got {value}")
        return value

    return parse


def run(args: argparse.Namespace) -> int:
    from app.arguments import settings_from_args
    from app.evaluation.cluster import ClusterError, Sweep, cluster_error
    from app.evaluation.tuning import STUDY_NAME, default_storage, tune
    from hardware.sim import FaultSpecError, parse_faults

    settings = settings_from_args(args)
    try:
        faults = parse_faults(args.faults or "")
    except FaultSpecError as exc:
        print(f"juggler tune: --faults: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    storage = args.storage or default_storage(out)
    try:
        with Sweep.from_args(args) as sweep:
            report = tune(
                settings,
                args.trials,
                args.throws,
                args.bounces,
                args.seed,
                storage,
                out,
                faults,
                args.validate,
                sweep,
                args.study or STUDY_NAME,
            )
    except ClusterError as exc:
        return cluster_error("tune", exc)
    except ValueError as exc:  # e.g. a storage URL Optuna cannot open
        print(f"juggler tune: {exc}", file=sys.stderr)
        return 2
    v = report["validation"]
    print(
        f"tune: {report['trials']} trials, best #{report['best']['trial']} "
        f"(objective {report['best']['objective']:.3f}); on {v['throws']} fresh throws "
        f"defaults caught {v['defaults']['caught']}, reached {v['defaults']['reached_bounces']}, "
        f"mean {v['defaults']['mean_bounces']:.1f} bounces; tuned caught {v['tuned']['caught']}, "
        f"reached {v['tuned']['reached_bounces']}, mean {v['tuned']['mean_bounces']:.1f} → "
        f"{out / 'best.toml'}"
    )
    return 0
