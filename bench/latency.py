"""End-to-end latency of the live stack: scan into the gateway -> pose out of the localizer.

Runs ``natnav demo``'s machinery (hw_sim and every service as separate processes over
Zenoh, slcan on a pty or socketcan on vcan0, LMS telegrams on a serial pty) on the
first seconds of the paper's trial: once at 5 Hz with a mapping run (which builds the
map), then localization-only runs at 37.5 and 75 Hz scan rates in that map. Latency is
``receipt of the pose by a client of the router - Pose.input_rx_stamp_ns`` (the
gateway's receive time of the scan behind it, same host clock), over the poses that
follow a landmark update. CPU % per process (of one core, from /proc/<pid>/stat) is
measured over the 37.5 Hz run.

    python bench/latency.py [--json] [--duration S] [--out DIR] [--layouts]

Target: p99 <= 10 ms at 75 Hz.

Stamp error (issue [3/8]): the gateway's stamp of each odometry message and scan minus
the true time of its sample (the simulator's ``k / rate``, on the host clock through the
ground truth's stamps), p50 / p99 / max of the absolute error. Targets: CAN p99 <= 1 ms
(device time: slcan adapter timestamps, or the sample counter on socketcan), laser p99
<= 2 ms (end-of-sweep stamps on the tracked sweep line). With ``--layouts`` the stamp
error is also measured on every LMS2xx layout scenario (hw_sim/scenarios/lms_*: 180 deg
at 0.5 and 1 deg, 100 deg at 0.25, 0.5 and 1 deg, 18.75-75 Hz; each a mapping and a
localization run of ``--duration``), with the gateway on the profile's nominal rate
(it measures the scanner's from the telegrams).
"""

from __future__ import annotations

import _boot  # noqa: F401  (bench/_boot.py: one BLAS thread, the checkout first on sys.path)

import argparse
import io
import json
import sys
import tempfile
from pathlib import Path
from typing import IO, Any

from services.demo.run import Demo, DemoOptions

#: Scan rates measured, Hz (the LMS200 modes).
RATES_HZ = (5.0, 37.5, 75.0)
#: Rate at which CPU use is reported, Hz.
CPU_RATE_HZ = 37.5
#: The issue's target: p99 latency at 75 Hz, ms.
TARGET_P99_MS_AT_75HZ = 10.0
#: Stamp error targets (p99 of |stamp - true sample time|), ms.
TARGET_STAMP_P99_MS = {"can": 1.0, "laser": 2.0}
#: The LMS2xx layout scenarios of ``--layouts``.
LAYOUT_SCENARIOS = ("lms_180_05deg_37hz", "lms_180_1deg_75hz", "lms_100_025deg_19hz",
                    "lms_100_05deg_37hz", "lms_100_1deg_75hz")


def _run(opts: DemoOptions, log: IO[str] | None) -> dict[str, Any]:
    return Demo(opts, log=log if log is not None else sys.stderr).run()


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; prints a table, or one JSON object with ``--json``."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="one JSON object on stdout")
    ap.add_argument("--duration", type=float, default=15.0,
                    help="seconds of the trial per run (default 15)")
    ap.add_argument("--out", type=Path, default=None, help="output folder (default: a temp dir)")
    ap.add_argument("--quiet", action="store_true", help="no progress on stderr")
    ap.add_argument("--layouts", action="store_true",
                    help="also the stamp error on every LMS2xx layout scenario")
    args = ap.parse_args(argv)
    log: IO[str] | None = io.StringIO() if args.quiet else None
    with tempfile.TemporaryDirectory(prefix="natnav-latency-") as tmp:
        out = args.out or Path(tmp)
        results: dict[str, dict[str, Any]] = {}
        map_path: Path | None = None
        for rate in RATES_HZ:
            # no progress lines: scoring them in the demo process would delay its own
            # Zenoh callbacks (the receive stamps) while it holds the GIL
            opts = DemoOptions(out=out / f"rate_{rate:g}", duration_s=args.duration,
                               figures=False, map_path=map_path, progress_period_s=0.0,
                               laser_rate_hz=None if map_path is None else rate)
            res = _run(opts, log)
            if map_path is None:
                map_path = Path(res["map"]["path"])
            results[f"{rate:g}"] = res
        layouts: dict[str, dict[str, Any]] = {}
        for name in LAYOUT_SCENARIOS if args.layouts else ():
            res = _run(DemoOptions(out=out / name, scenario=name, duration_s=args.duration,
                                   figures=False, progress_period_s=0.0), log)
            layouts[name] = res.get("stamp_error_ms", {})
    latency = {k: {q: r["latency_ms"].get(q) for q in ("p50", "p99", "max", "n")}
               for k, r in results.items()}
    stages = {k: {"scan_p50": r["latency_scan_ms"]["p50"], "scan_p99": r["latency_scan_ms"]["p99"],
                  "landmarks_p50": r["latency_landmarks_ms"]["p50"],
                  "landmarks_p99": r["latency_landmarks_ms"]["p99"]}
              for k, r in results.items()}
    cpu = results[f"{CPU_RATE_HZ:g}"]["phases"]["localization"]["cpu_pct"]
    stamp = {k: r.get("stamp_error_ms", {}) for k, r in results.items()}
    stamp.update(layouts)
    stamp_met = all(v.get(s_, {}).get("p99", float("inf")) <= TARGET_STAMP_P99_MS[s_]
                    for v in stamp.values() for s_ in TARGET_STAMP_P99_MS)
    p99_75 = latency[f"{RATES_HZ[-1]:g}"]["p99"]
    summary = {
        "latency_ms": latency,
        "stages_ms": stages,
        "cpu_pct_at_37_5_hz": cpu,
        "scans_scored": {k: r["scans"] for k, r in results.items()},
        "rms_pos_m": {k: r["rms_pos_m"] for k, r in results.items()},
        "can_transport": results["5"]["can_transport"],
        "duration_s": args.duration,
        "target_p99_ms_at_75_hz": TARGET_P99_MS_AT_75HZ,
        "target_met": p99_75 is not None and p99_75 <= TARGET_P99_MS_AT_75HZ,
        "stamp_error_ms": stamp,
        "target_stamp_p99_ms": TARGET_STAMP_P99_MS,
        "stamp_target_met": stamp_met,
    }
    if args.json:
        print(json.dumps(summary))
        return 0
    print(f"end-to-end latency, scan into the gateway -> pose out (CAN {summary['can_transport']})")
    print(f"{'scan rate':>10} {'p50 ms':>8} {'p99 ms':>8} {'max ms':>8} {'poses':>6}")
    for k, v in latency.items():
        def f(x: Any) -> str:
            return f"{x:8.2f}" if isinstance(x, float) else f"{'n/a':>8}"
        print(f"{k + ' Hz':>10} {f(v['p50'])} {f(v['p99'])} {f(v['max'])} {v['n']:>6}")
    print("stages (p50 / p99 ms): " + "; ".join(
        f"{k} Hz: scan {v['scan_p50']:.2f} / {v['scan_p99']:.2f}, landmarks "
        f"{v['landmarks_p50']:.2f} / {v['landmarks_p99']:.2f}" for k, v in stages.items()))
    print(f"CPU % of one core at {CPU_RATE_HZ:g} Hz: "
          + ", ".join(f"{n} {c:.1f}" for n, c in sorted(cpu.items())))
    print(f"target p99 <= {TARGET_P99_MS_AT_75HZ:g} ms at 75 Hz: "
          f"{'met' if summary['target_met'] else 'NOT met'}")
    print("stamp error |stamp - true sample time| (p50 / p99 / max ms; median signed):")
    for k, v in stamp.items():
        label = k + " Hz" if k in results else k
        print(f"{label:>10} " + "; ".join(
            f"{s_} {e['p50']:.3f} / {e['p99']:.3f} / {e['max']:.3f} ({e['median']:+.3f})"
            for s_, e in v.items()))
    print("stamp targets (p99): " + ", ".join(f"{s_} <= {t:g} ms" for s_, t in
                                                 TARGET_STAMP_P99_MS.items())
          + f": {'met' if stamp_met else 'NOT met'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
