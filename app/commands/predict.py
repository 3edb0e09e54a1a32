"""``juggler predict``: one predictor over one recorded trajectory (issue 3, item 5)."""

from __future__ import annotations

import argparse
import json
import math
import sys

from app.arguments import write_json


def register(sub: argparse._SubParsersAction) -> None:
    from app.arguments import add_settings_arguments

    p = sub.add_parser("predict", help="run a predictor over a recorded trajectory CSV")
    p.add_argument(
        "--input",
        metavar="FILE.csv",
        required=True,
        help="trajectory, columns t,x,y,z (s, m), header optional",
    )
    p.add_argument("--predictor", choices=["ukf", "linear"], default="ukf")
    p.add_argument(
        "--impact-height",
        type=float,
        default=None,
        metavar="Z",
        help="impact plane z_i, m, any height (default: controller.impact_height_m)",
    )
    p.add_argument(
        "--rate",
        type=float,
        default=None,
        metavar="HZ",
        help="resample to this rate first (linear interpolation)",
    )
    p.add_argument("--prior", metavar="FILE.json", help="learned prior (Prior.to_json format)")
    p.add_argument("--json", metavar="PATH", default="-", help="output ('-' = stdout)")
    add_settings_arguments(p)
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from app.arguments import settings_from_args
    from app.evaluation.predictors import (
        MAX_PLANE_M,
        TrajectoryFileError,
        read_trajectory_csv,
        resample,
    )
    from core.prediction import ImpactPrediction, Prior, make_predictor

    settings = settings_from_args(args)
    # the recording's own plane: the robot's range bounds only the live setting
    if args.impact_height is not None and not (
        math.isfinite(args.impact_height) and abs(args.impact_height) <= MAX_PLANE_M
    ):
        print(
            f"juggler predict: --impact-height must be a number within ±{MAX_PLANE_M:g} m, "
            f"got {args.impact_height}",
            file=sys.stderr,
        )
        return 2
    if args.rate is not None and not args.rate > 0.0:
        print("juggler predict: --rate must be positive", file=sys.stderr)
        return 2
    try:
        t, p = read_trajectory_csv(args.input)
    except TrajectoryFileError as exc:
        print(f"juggler predict: {exc}", file=sys.stderr)
        return 2
    prior = None
    if args.prior:
        try:
            with open(args.prior, encoding="utf-8") as fh:
                prior = Prior.from_json(json.load(fh))
        except (OSError, json.JSONDecodeError, ValueError) as exc:
            print(f"juggler predict: {args.prior}: {exc}", file=sys.stderr)
            return 2
    if args.rate is not None:
        t, p = resample(t, p, args.rate)
    predictor = make_predictor(args.predictor, settings, prior, args.impact_height)
    rows = []
    for i in range(t.size):
        out = predictor.update(float(t[i]), p[i])
        if isinstance(out, ImpactPrediction):
            rows.append(
                {
                    "n": out.n,
                    "t": float(t[i]),
                    "impact_position": [float(x) for x in out.position],
                    "impact_velocity": [float(x) for x in out.velocity],
                    "impact_time": float(out.time),
                    "position_std": [float(x) for x in out.position_std],
                }
            )
        else:
            rows.append({"n": out.n, "t": float(t[i]), "reason": out.reason})
    doc = {
        "predictor": args.predictor,
        "impact_height_m": predictor.impact_height,
        "predictions": [r for r in rows if "impact_time" in r],
        "no_prediction": [r for r in rows if "reason" in r],
    }
    write_json(args.json, doc)
    if args.json != "-":
        last = doc["predictions"][-1] if doc["predictions"] else None
        where = (
            "no prediction"
            if last is None
            else (
                f"last impact prediction {[round(x, 3) for x in last['impact_position']]} m "
                f"at t = {last['impact_time']:.3f} s"
            )
        )
        print(f"predict: {t.size} measurements, {len(doc['predictions'])} predictions, {where}")
    return 0
