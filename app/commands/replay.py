"""``juggler replay FILE.mcap``: re-run a predictor on a recording's measurements and compare
it with the predictions made live (per flight: impact position and time differences).

A throw's flights are split at its ``/throw`` "caught" and "bounce" events. The first flight
starts from the default (or learned) prior as live; a flight after a hit starts from
``bounce_prior`` built from its first two measurements — the live loop used the contact
model's state of the hit, which is not recorded, so only first flights compare like for like.
The parameters recorded on ``/params`` (impact height, C_D, C_M) are applied unless given
with ``--set``.
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter
from typing import Any

import numpy as np

from app.arguments import write_json
from core.events import EventKind

TOPICS = ("/measurement", "/prediction", "/throw", "/params")
# /params keys → (settings section, field)
_PARAM_FIELDS = {
    "impact_height_m": ("controller", "impact_height_m"),
    "drag_coefficient": ("air", "drag_coefficient"),
    "magnus_coefficient": ("air", "magnus_coefficient"),
}


def register(sub: argparse._SubParsersAction) -> None:
    from app.arguments import add_settings_arguments

    p = sub.add_parser("replay", help="re-run a predictor on a recording and compare with live")
    p.add_argument(
        "file", metavar="FILE.mcap", help="a recording (a cut-off one is read up to the cut)"
    )
    p.add_argument(
        "--predictor",
        choices=["linear", "ukf"],
        default=None,
        help="predictor to re-run (default: the one used live)",
    )
    p.add_argument("--json", metavar="PATH", help="write the comparison as JSON ('-' = stdout)")
    add_settings_arguments(p)
    p.set_defaults(handler=run)


def _params_timeline(messages: list[tuple[str, float, dict]]) -> list[tuple[float, dict]]:
    return [
        (t, m["params"])
        for c, t, m in messages
        if c == "/params" and isinstance(m.get("params"), dict)
    ]


def _settings_at(base, timeline: list[tuple[float, dict]], t: float, pinned: set[str]):
    """``base`` with the recorded parameters in force at ``t`` (except ``pinned`` names)."""
    in_force: dict[str, Any] = {}
    for t_p, params in timeline:
        if t_p <= t:
            in_force.update(params)
    sections: dict[str, dict[str, Any]] = {}
    for key, (section, name) in _PARAM_FIELDS.items():
        if key in in_force and f"{section}.{name}" not in pinned:
            sections.setdefault(section, {})[name] = in_force[key]
    update = {}
    for section, values in sections.items():
        current = getattr(base, section)
        update[section] = type(current).model_validate({**current.model_dump(), **values})
    return base.model_copy(update=update) if update else base


def _live_predictions(messages, throw_id: int) -> list[tuple[float, dict]]:
    out = []
    for c, t, m in messages:
        if c != "/prediction" or m.get("throw_id") != throw_id or not m.get("ok"):
            continue
        try:
            pos = np.asarray(m["position"], dtype=np.float64)
            ok = pos.shape == (3,) and np.all(np.isfinite(pos)) and np.isfinite(float(m["time"]))
            n = int(m["n"])
        except (KeyError, TypeError, ValueError):
            continue
        if ok:
            out.append((t, {"n": n, "position": pos, "time": float(m["time"])}))
    return out


def _boundaries(messages, throw_id: int) -> list[float]:
    return sorted(
        t
        for c, t, m in messages
        if c == "/throw"
        and m.get("throw_id") == throw_id
        and m.get("event") in (EventKind.CAUGHT, EventKind.BOUNCE)
    )


def _final(pred: dict | None) -> dict | None:
    if pred is None:
        return None
    return {"n": pred["n"], "position": [float(x) for x in pred["position"]], "time": pred["time"]}


def replay(
    loaded, settings, kind: str | None, pinned: set[str] = frozenset(), source: str = "recording"
) -> dict:
    """Compare re-run predictions with the live ones; see the module docstring (``source``
    names the recording in errors)."""
    from app.recording.errors import RecordingFileError
    from app.recording.reader import measurements_by_throw
    from core.prediction import ImpactPrediction, bounce_prior, make_predictor

    by_throw, malformed = measurements_by_throw(loaded)
    if not by_throw:
        raise RecordingFileError(
            source, "no usable /measurement messages (not a juggler recording?)"
        )
    live_kinds = Counter(m.get("predictor") for c, _, m in loaded.messages if c == "/prediction")
    live_kind = live_kinds.most_common(1)[0][0] if live_kinds else None
    if kind is None:
        kind = live_kind if live_kind in ("linear", "ukf") else settings.predictor.kind
    timeline = _params_timeline(loaded.messages)

    flights = []
    for throw_id, rows in sorted(by_throw.items()):
        s = _settings_at(settings, timeline, rows[0].t, pinned)
        predictor = make_predictor(kind, s)
        live = _live_predictions(loaded.messages, throw_id)
        edges = [-np.inf, *_boundaries(loaded.messages, throw_id), np.inf]
        flight = 0  # numbers the flights with measurements (a hit may log "caught" and "bounce")
        for k in range(len(edges) - 1):
            lo, hi = edges[k], edges[k + 1]
            # a hit logged at t starts the next flight: the loop restarts before that frame
            seg = [m for m in rows if lo <= m.t < hi]
            if len(seg) < 2:
                continue
            prior = None
            if k > 0:
                v = (seg[1].p - seg[0].p) / max(seg[1].t - seg[0].t, 1e-6)
                prior = bounce_prior(seg[0].p, v, None, s)
            predictor.reset(prior)
            replayed: dict[int, dict] = {}
            for m in seg:
                out = predictor.update(m.t, m.p, m.cov)
                if isinstance(out, ImpactPrediction):
                    replayed[out.n] = {"n": out.n, "position": out.position, "time": out.time}
            live_seg = {p["n"]: p for t, p in live if lo <= t < hi}
            common = sorted(set(live_seg) & set(replayed))
            dx = [
                float(np.linalg.norm(live_seg[n]["position"] - replayed[n]["position"]))
                for n in common
            ]
            dt = [abs(live_seg[n]["time"] - replayed[n]["time"]) for n in common]
            last_live = live_seg[max(live_seg)] if live_seg else None
            last_replay = replayed[max(replayed)] if replayed else None
            flights.append(
                {
                    "throw_id": throw_id,
                    "flight": flight,
                    "measurements": len(seg),
                    "live_predictions": len(live_seg),
                    "replay_predictions": len(replayed),
                    "compared": len(common),
                    "final_dx_m": dx[-1] if dx else None,
                    "final_dt_s": dt[-1] if dt else None,
                    "max_dx_m": max(dx) if dx else None,
                    "max_dt_s": max(dt) if dt else None,
                    "median_dx_m": float(np.median(dx)) if dx else None,
                    "live_final": _final(last_live),
                    "replay_final": _final(last_replay),
                    "like_for_like": k == 0,
                }
            )
            flight += 1
    compared = [f for f in flights if f["compared"]]

    def stats(like_for_like: bool, prefix: str = "") -> dict[str, float | int | None]:
        group = [f for f in compared if f["like_for_like"] is like_for_like]

        def stat(key: str, fn) -> float | None:
            return float(fn([f[key] for f in group])) if group else None

        return {
            f"{prefix}compared_flights": len(group),
            f"{prefix}median_final_dx_m": stat("final_dx_m", np.median),
            f"{prefix}max_final_dx_m": stat("final_dx_m", max),
            f"{prefix}median_final_dt_s": stat("final_dt_s", np.median),
            f"{prefix}max_final_dt_s": stat("final_dt_s", max),
        }

    first = stats(True)
    first.pop("compared_flights")
    return {
        "predictor": kind,
        "live_predictor": live_kind,
        "complete": loaded.complete,
        "throws": len(by_throw),
        "flights": len(flights),
        "compared_flights": len(compared),
        "measurements": sum(len(r) for r in by_throw.values()),
        "malformed": malformed,
        # the headline figures: first flights, which compare like for like
        **first,
        # flights after a hit, which start from different priors live and in the replay
        **stats(False, "after_hit_"),
        "flight_results": flights,
    }


def _mm(x: float | None) -> str:
    return "n/a" if x is None else f"{1e3 * x:.2f} mm"


def _ms(x: float | None) -> str:
    return "n/a" if x is None else f"{1e3 * x:.2f} ms"


def _summary(result: dict, prefix: str = "") -> str:
    def get(key: str) -> float | None:
        return result[f"{prefix}{key}"]

    return (
        f"|dx_i| median {_mm(get('median_final_dx_m'))} max {_mm(get('max_final_dx_m'))}, "
        f"|dt_i| median {_ms(get('median_final_dt_s'))} max {_ms(get('max_final_dt_s'))}"
    )


def run(args: argparse.Namespace) -> int:
    from pydantic import ValidationError

    from app.arguments import settings_from_args
    from app.config import parse_assignments
    from app.recording.errors import RecordingFileError
    from app.recording.reader import load_recording

    settings = settings_from_args(args)
    out = sys.stderr if args.json == "-" else sys.stdout
    try:
        loaded = load_recording(args.file, TOPICS)
        if not loaded.complete:
            print(
                f"juggler replay: {args.file} is cut off; reading its complete records",
                file=sys.stderr,
            )
        pinned = set(parse_assignments(args.set))
        result = replay(loaded, settings, args.predictor, pinned, source=str(args.file))
    except RecordingFileError as exc:  # it names the file
        print(f"juggler replay: {exc}", file=sys.stderr)
        return 2
    except ValidationError as exc:
        print(
            f"juggler replay: {args.file}: recorded /params cannot be used: {exc}", file=sys.stderr
        )
        return 2
    result = {"file": str(args.file), **result}
    for f in result["flight_results"]:
        kind = "first flight" if f["like_for_like"] else "after a hit"
        print(
            f"throw {f['throw_id']} flight {f['flight']} ({kind}): {f['measurements']} "
            f"measurements, {f['live_predictions']} live / {f['replay_predictions']} replayed "
            f"predictions, final |dx_i| {_mm(f['final_dx_m'])}, |dt_i| {_ms(f['final_dt_s'])}",
            file=out,
        )
    r = result
    first = r["compared_flights"] - r["after_hit_compared_flights"]
    print(
        f"replay: {r['flights']} flights of {r['throws']} throws ({r['compared_flights']} "
        f"compared), {r['predictor']} vs live {r['live_predictor']}, final |dx_i| and |dt_i|:\n"
        f"  first flights ({first}, like for like): {_summary(r)}\n"
        f"  after a hit ({r['after_hit_compared_flights']}; the replay starts from a prior of "
        f"two measurements, live from the contact model): {_summary(r, 'after_hit_')}",
        file=out,
    )
    if args.json:
        write_json(args.json, result)
    return 0
