"""Measure the frames/s a CAN transport sustains with zero loss (prints JSON).

Not a test: ``natnav hil --rates`` runs it where the suite runs (natively or in the
guest), or run it directly::

    .venv/bin/python -m tests.hil.rate_probe --transport slcan

For each rate of a doubling sweep it sends ``rate * duration`` frames on the schedule
of :func:`tests.hil.frames.send_paced` through the same link and the same in-process gateway as
the contract suite. A rate is *sustained* when every frame is decoded, every encoder
frame gives one odometry message in order, none is rejected, the sender kept the schedule (achieved >= 95 % of the rate) and the receiver
drained its backlog within ``max(0.5 s, 10 % of the duration)`` of the last send, so
the receive queue is not quietly absorbing a rate the loop cannot keep up with. The
sweep stops at the first rate that is not sustained. Odometry paired with the previous
sample's steering (the gateway's 10 ms pairing window spans several samples at high
rates) is counted in ``steer_one_sample_old``, not as a loss.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from tests.hil.frames import FrameSource, send_paced
from tests.hil.links import open_link
from tests.hil.receiver import GatewayReceiver

#: Rates tried, frames/s (stops at the first failure).
DEFAULT_RATES_HZ = (
    100,
    200,
    300,
    400,
    600,
    800,
    1200,
    1600,
    2400,
    3200,
    4000,
    4800,
    6400,
    8000,
    12800,
)
#: Share of the target rate the sender must reach for the rate to count.
MIN_SCHEDULE_SHARE = 0.95


def probe_rate(transport: str, rate_hz: float, duration_s: float, folder: Path) -> dict[str, Any]:
    """Send at ``rate_hz`` for ``duration_s`` on a fresh link; return what happened."""
    link = open_link(transport, folder)
    try:
        with GatewayReceiver(*link.gateway_side()) as rx:
            if not rx.wait_connected(30.0) or not rx.wait_for(lambda _c: link.ready(), 30.0):
                raise RuntimeError(f"{transport}: receiver never connected")
            frames = FrameSource().take(round(rate_hz * duration_s))
            result = send_paced(
                link, [(f.arbitration_id, f.data) for f in frames], rate_hz, group=2
            )
            sent_done = time.perf_counter()
            drain_s = max(0.5, 0.1 * duration_s)
            rx.wait_for(lambda c: c.decoded + c.rejected >= result.sent, drain_s + 30.0)
            lag_s = time.perf_counter() - sent_done
            rx.flush()
            counts = rx.counts
            encoders, steering = frames[0::2], frames[1::2]
            in_order = [o.encoder_ticks for o in counts.odometry] == [
                e.values["encoder_ticks"] for e in encoders
            ]
            one_old = sum(
                o.steer_raw_counts != s.values["steer_raw_counts"]
                for o, s in zip(counts.odometry, steering, strict=False)
            )
    finally:
        link.close()
    sustained = (
        result.sent == len(frames)
        and counts.decoded == result.sent
        and counts.rejected == 0
        and in_order
        and result.rate_hz >= MIN_SCHEDULE_SHARE * rate_hz
        and lag_s <= drain_s
    )
    return {
        "rate_hz": rate_hz,
        "achieved_hz": round(result.rate_hz, 1),
        "sent": result.sent,
        "decoded": counts.decoded,
        "lost": result.sent - counts.decoded,
        "drain_s": round(lag_s, 3),
        "steer_one_sample_old": one_old,
        "sustained": sustained,
    }


def sweep(
    transport: str, rates_hz: tuple[float, ...], duration_s: float, folder: Path
) -> dict[str, Any]:
    """Probe the rates in order until one is not sustained; return all results."""
    steps = []
    best = 0.0
    for rate in rates_hz:
        step = probe_rate(transport, rate, duration_s, folder)
        steps.append(step)
        print(json.dumps(step), file=sys.stderr, flush=True)
        if not step["sustained"]:
            break
        best = rate
    return {
        "transport": transport,
        "duration_s": duration_s,
        "max_sustained_hz": best,
        "steps": steps,
    }


def main(argv: list[str] | None = None) -> int:
    """Parse arguments, run the sweep, print one JSON object; exit 0."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--transport", default="socketcan", choices=("socketcan", "slcan"))
    p.add_argument("--duration-s", type=float, default=3.0)
    p.add_argument("--rates", default=",".join(str(r) for r in DEFAULT_RATES_HZ))
    p.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    args = p.parse_args(argv)
    rates = tuple(float(r) for r in args.rates.split(","))
    with tempfile.TemporaryDirectory() as tmp:
        out = sweep(args.transport, rates, args.duration_s, Path(tmp))
    text = json.dumps(out)
    if args.out is not None:
        args.out.write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
