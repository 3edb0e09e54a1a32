"""``juggler export FILE.mcap --csv DIR``: each throw's measurements as ``t,x,y,z`` CSV (s, m;
run time), the input format of ``juggler predict`` and ``juggler evaluate predictors --data``."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "export", help="export a recording's measurements as CSV, one file per throw"
    )
    p.add_argument(
        "file", metavar="FILE.mcap", help="a recording (a cut-off one is read up to the cut)"
    )
    p.add_argument(
        "--csv",
        metavar="DIR",
        required=True,
        help="folder for <recording>_throw<id>.csv (created if missing)",
    )
    p.set_defaults(handler=run)


def export_csv(path: str | Path, out_dir: str | Path) -> tuple[list[Path], int, int]:
    """Write one CSV per throw; returns (files, malformed messages, repeated times dropped)."""
    from app.recording.errors import RecordingFileError
    from app.recording.reader import load_recording, measurements_by_throw

    loaded = load_recording(path, ["/measurement"])
    by_throw, malformed = measurements_by_throw(loaded)
    if not by_throw:
        raise RecordingFileError(path, "no usable /measurement messages (not a juggler recording?)")
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise RecordingFileError(f"--csv {out}", "exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    files, repeated = [], 0
    for throw_id, rows in sorted(by_throw.items()):
        target = out / f"{Path(path).stem}_throw{throw_id:04d}.csv"
        lines = ["t,x,y,z"]
        last_t = None
        for m in rows:
            if last_t is not None and m.t <= last_t:
                repeated += 1  # readers need strictly increasing time
                continue
            last_t = m.t
            x, y, z = (float(v) for v in m.p)
            lines.append(f"{m.t!r},{x!r},{y!r},{z!r}")
        target.write_text("\n".join(lines) + "\n", encoding="utf-8")
        files.append(target)
    return files, malformed, repeated


def run(args: argparse.Namespace) -> int:
    from app.recording.errors import RecordingFileError

    try:
        files, malformed, repeated = export_csv(args.file, args.csv)
    except RecordingFileError as exc:
        print(f"juggler export: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"juggler export: --csv {args.csv}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    notes = []
    if malformed:
        notes.append(f"{malformed} malformed measurements skipped")
    if repeated:
        notes.append(f"{repeated} repeated times dropped")
    extra = f" ({'; '.join(notes)})" if notes else ""
    print(f"export: {len(files)} throws written to {args.csv}{extra}")
    return 0
