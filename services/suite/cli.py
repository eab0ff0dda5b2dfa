"""``natnav bench suite``: the scenario suite, offline, one table.

Examples::

    natnav bench suite                          # every scenario of the suite (minutes)
    natnav bench suite paper_trial dense_lot    # some of them (names or files)
    natnav bench suite --duration 20 --json     # shortened, one JSON object on stdout
    natnav bench suite --markdown               # the table of docs/scenarios.md

Each scenario makes a map from a mapping run with ground truth, then localises a second
run (another noise seed, the scenario's [world.changes]) in it, through the same cores
as the live stack: hw_sim, the CSS extractor with the live node's persistence, the
deployed localizer, the one scorer (docs/scoring.md). Any one of them runs live with
`natnav demo --scenario NAME`.

Columns: peak and RMS position error, peak heading error, share of the time within
2 sigma (worst axis), mean NEES (and its dof), seconds lost, landmarks matched per scan,
and the peak position error while landmarks are in view (3 or more in line of sight
within 30 m for the last 2 s). "misses" names the thresholds of the suite a scenario
does not meet: within 2 sigma >= 90 %, mean NEES <= 2 x dof, peak <= 25 cm in view.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Sequence

from protocol.errors import UsageError
from services.runtime.command import entry_point
from services.runtime.config import ArgumentParser
from services.suite.core import SUITE, THRESHOLDS, SuiteRow, run_scenario

#: (header, metric, format, scale) of the table's columns.
COLUMNS: tuple[tuple[str, str, str, float], ...] = (
    ("peak cm", "max_pos_m", ".1f", 100.0),
    ("RMS cm", "rms_pos_m", ".1f", 100.0),
    ("peak hdg deg", "max_heading_deg", ".2f", 1.0),
    ("2 sigma %", "within_2sigma_worst", ".1f", 100.0),
    ("NEES", "nees_mean", ".2f", 1.0),
    ("dof", "nees_dof", ".0f", 1.0),
    ("lost s", "lost_s", ".1f", 1.0),
    ("matched/scan", "matched_per_scan", ".2f", 1.0),
    ("peak in view cm", "max_pos_in_view_m", ".1f", 100.0),
)


def _cell(v: float, fmt: str, scale: float) -> str:
    return format(v * scale, fmt) if math.isfinite(v) else "n/a"


def rows_table(rows: Sequence[SuiteRow], markdown: bool = False) -> str:
    """The suite table (plain text, or markdown for docs/scenarios.md)."""
    head = ["scenario", "s", *(c[0] for c in COLUMNS), "misses"]
    body = [[r.name, f"{r.duration_s:g}", *(_cell(r.values.get(m, math.nan), f, k)
                                            for _, m, f, k in COLUMNS),
             ", ".join(r.misses) or "-"] for r in rows]
    if markdown:
        lines = ["| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 2) + "---|"]
        lines += ["| `" + b[0] + "` | " + " | ".join(b[1:]) + " |" for b in body]
        return "\n".join(lines)
    widths = [max(len(x[i]) for x in [head, *body]) for i in range(len(head))]
    fmt = lambda cells: "  ".join(  # noqa: E731
        c.ljust(w) if i in (0, len(head) - 1) else c.rjust(w)
        for i, (c, w) in enumerate(zip(cells, widths, strict=True)))
    return "\n".join([fmt(head), fmt(["-" * w for w in widths]), *map(fmt, body)])


def _parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="natnav bench suite", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scenarios", nargs="*", metavar="SCENARIO",
                   help=f"shipped names or files (default: the suite, {len(SUITE)} scenarios)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="cut every run to its first S seconds (CI uses this)")
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")
    p.add_argument("--markdown", action="store_true", help="print the table as markdown")
    return p


def _json(rows: Sequence[SuiteRow]) -> dict[str, object]:
    def clean(v: float) -> float | None:
        return float(v) if math.isfinite(v) else None
    return {
        "thresholds": {k: {"metric": m, "op": op, "bound": b} for k, (m, op, b) in THRESHOLDS.items()},
        "scenarios": [{"name": r.name, "duration_s": r.duration_s, "misses": list(r.misses),
                       **{k: clean(v) for k, v in sorted(r.values.items())}} for r in rows],
    }


@entry_point("bench")
def cli(argv: list[str]) -> int:
    """``natnav bench suite ...``; returns the exit status (2 on a user error: one line)."""
    if not argv or argv[0] in ("-h", "--help"):
        print("usage: natnav bench suite [SCENARIO ...] [--duration S] [--json] [--markdown]\n\n"
              "benchmarks:\n  suite  the scenario suite, offline, one table "
              "(natnav bench suite --help)")
        return 0 if argv else 2
    if argv[0] != "suite":
        raise UsageError(f"unknown benchmark {argv[0]!r} (known: suite)",
                         where="see natnav bench --help")
    args = _parser().parse_args(argv[1:])
    if args.duration is not None and args.duration <= 0:
        raise UsageError("--duration must be > 0", where="see natnav bench suite --help")
    names = args.scenarios or list(SUITE)
    t0 = time.monotonic()

    def progress(msg: str) -> None:
        print(f"suite: [{time.monotonic() - t0:6.1f} s] {msg}", file=sys.stderr, flush=True)

    rows = []
    for i, name in enumerate(names):
        progress(f"scenario {i + 1}/{len(names)}: {name}")
        rows.append(run_scenario(name, args.duration, progress=progress))
    if args.json:
        print(json.dumps(_json(rows)))
    else:
        print(rows_table(rows, markdown=args.markdown))
    return 0
