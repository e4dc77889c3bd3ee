"""The client in a few lines: follow a sine, watch the measured bend for a few seconds, read
the needle's shape, stop.

    needlebench serve &
    python examples/quick_reference.py --watch-s 5
"""

from __future__ import annotations

import argparse
import sys
import time

from needlebench import Bench, BenchError, BenchHTTPError


def watch(bench: Bench, seconds: float, every_s: float = 0.25) -> None:
    """Print reference and measured bend every ``every_s``, on deadlines (no drift)."""
    start = next_s = time.monotonic()
    while next_s - start <= seconds:
        s = bench.status()
        print(
            f"t {s.t_s:8.2f} s  reference {s.reference_deg or 0:6.2f}  "
            f"measured {s.measured_deg or 0:6.2f} deg"
        )
        next_s += every_s
        time.sleep(max(0.0, next_s - time.monotonic()))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--url", default="http://127.0.0.1:8000")
    ap.add_argument("--token", default=None)
    ap.add_argument("--watch-s", type=float, default=5.0)
    args = ap.parse_args(argv)
    try:
        with Bench(args.url, token=args.token) as bench:
            print(bench.set_reference("sine", amplitude_deg=10.0, period_s=4.0))
            watch(bench, args.watch_s)
            try:
                shape = bench.shape()
                tip = ", ".join(f"{v:.1f}" for v in shape.tip_mm or ())
                print(
                    f"shape {shape.name}: {len(shape.points_mm)} points, tip at ({tip}) mm, "
                    f"bent {shape.tip_bend_deg or 0:.1f} deg"
                )
            except BenchHTTPError as exc:  # 404: no FBG needle; 503: no shape solved yet
                print(f"no shape: {exc.explain()}")
            print(bench.stop())
    except BenchError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
