"""``juggler evaluate predictors|juggling|catch``: the batch evaluations (SPEC Sec. 6, 8),
each on one process or a Dask cluster (``--workers N`` | ``--scheduler ADDRESS``)."""

from __future__ import annotations

import argparse
import sys


def register(sub: argparse._SubParsersAction) -> None:
    from app.arguments import add_settings_arguments
    from app.evaluation.cluster import add_cluster_arguments

    p = sub.add_parser("evaluate", help="batch evaluations: predictors, juggling, catch")
    which = p.add_subparsers(dest="evaluation", required=True)

    pr = which.add_parser("predictors", help="linear KF vs UKF vs batch fit (paper Sec. V-A)")
    pr.add_argument(
        "--throws",
        type=_positive_int,
        default=None,
        help="simulated throws (default 746; 150 with --quick); with --data, "
        "use at most this many flights",
    )
    pr.add_argument("--seed", type=int, default=0)
    pr.add_argument(
        "--data",
        metavar="DIR",
        help="real recorded flights (CSV t,x,y,z), e.g. data/mpi-ball-launcher",
    )
    pr.add_argument("--quick", action="store_true", help="150 throws")
    pr.add_argument("--out", metavar="DIR", default="evaluation/predictors")
    pr.add_argument("--rate", type=float, default=60.0, help="measurement rate, Hz")
    pr.add_argument(
        "--impact-height",
        type=float,
        default=None,
        metavar="Z",
        help="impact plane z_i, m (default: settings; 0.85 with --data)",
    )
    pr.add_argument(
        "--truth",
        choices=["simulator", "lm_fit"],
        default="simulator",
        help="simulated throws: exact truth or the paper's LM-fit ground truth",
    )
    pr.add_argument(
        "--n-max",
        type=_positive_int,
        default=40,
        help="largest number of measurements N evaluated (default 40)",
    )
    pr.add_argument("--no-progress", action="store_true", help="no progress bars")
    add_cluster_arguments(pr)
    add_settings_arguments(pr)
    pr.set_defaults(handler=_run_predictors)

    ju = which.add_parser("juggling", help="closed-loop juggling on the simulated rig")
    ju.add_argument("--throws", type=int, default=100)
    ju.add_argument("--bounces", type=int, default=100)
    ju.add_argument("--predictor", choices=["ukf", "linear"], default="ukf")
    ju.add_argument("--throws-file", metavar="FILE")
    ju.add_argument("--faults", metavar="SPEC")
    ju.add_argument("--seed", type=int, default=0)
    ju.add_argument("--out", metavar="DIR", default="evaluation/juggling")
    ju.add_argument("--rendered", action="store_true")
    ju.add_argument("--minutes", type=float, metavar="M")
    add_cluster_arguments(ju)
    add_settings_arguments(ju)
    ju.set_defaults(handler=_run_juggling)

    ca = which.add_parser(
        "catch", help="recorded flights (CSV t,x,y,z) placed in the work zone, through the loop"
    )
    ca.add_argument(
        "--trajectories",
        metavar="DIR",
        required=True,
        help="folder of recorded flights, e.g. data/mpi-ball-launcher",
    )
    ca.add_argument("--predictor", choices=["ukf", "linear", "both"], default="both")
    ca.add_argument("--seed", type=int, default=0)
    ca.add_argument("--out", metavar="DIR", default="evaluation/catch")
    ca.add_argument(
        "--rendered", action="store_true", help="render camera images and run the detection"
    )
    ca.add_argument(
        "--impact-height",
        type=float,
        default=None,
        metavar="Z",
        help="the flights' plane (their own frame, m, any height) put at the work zone's "
        "impact plane; default per flight: the lowest leaving 6 cm of path below it",
    )
    ca.add_argument("--json", metavar="PATH", help="also write the report here ('-' = stdout)")
    add_cluster_arguments(ca)
    add_settings_arguments(ca)
    ca.set_defaults(handler=_run_catch)


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def _run_predictors(args: argparse.Namespace) -> int:
    from app.evaluation.predictors import TrajectoryFileError, run

    if args.rate <= 0.0:
        print("juggler evaluate predictors: --rate must be positive", file=sys.stderr)
        return 2
    try:
        return run(args)
    except TrajectoryFileError as exc:
        print(f"juggler evaluate predictors: {exc}", file=sys.stderr)
        return 2


def _run_catch(args: argparse.Namespace) -> int:
    from app.evaluation.catch import run

    return run(args)


def _run_juggling(args: argparse.Namespace) -> int:
    from app.evaluation.juggling import run

    return int(run(args))
