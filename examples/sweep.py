"""The bend sweep of issue 9 through the Python client: bend to 0, 5, ... 30 deg, hold each,
all recorded in one session, the whole repeated; then the table of what each hold measured.

    needlebench serve &                      # the simulated bench, on http://127.0.0.1:8000
    python examples/sweep.py --hold-s 10 --repeats 3 --out sweep.csv

Angles beyond the bench's bend limit (``controller.limits.bend_deg``, read from the bench) are
clamped to it, and the script says so: the simulated bench's limit is 25 deg, so its sweep
ends 25, 25. The plan is checked by the bench before anything moves.
"""

from __future__ import annotations

import argparse
import sys
import time

from needlebench import Bench, BenchError, Plan, RunFailedError, RunResult, RunStatus

ANGLES_DEG = (0.0, 5.0, 10.0, 15.0, 20.0, 25.0, 30.0)


def sweep_plan(angles_deg: list[float], hold_s: float, repeats: int) -> Plan:
    """Record; ``repeats`` times: each angle, reached (within 1 deg for 0.5 s), marked, held;
    then back to 0."""
    return Plan.model_validate(
        {
            "name": "bend sweep",
            "description": f"{len(angles_deg)} angles x {repeats}, {hold_s:g} s holds",
            "metadata": {"issue": 9, "script": "examples/sweep.py"},
            "steps": [
                {"step": "record_start", "name": f"sweep-{time.strftime('%Y%m%d-%H%M%S')}"},
                {
                    "step": "repeat",
                    "times": repeats,
                    "steps": [
                        {
                            "step": "sweep",
                            "over": {"angle": angles_deg},
                            "steps": [
                                {
                                    "step": "set_reference",
                                    "reference": {"waveform": "constant", "offset_deg": "$angle"},
                                },
                                {
                                    "step": "wait_angle",
                                    "tolerance_deg": 1.0,
                                    "settle_s": 0.5,
                                    "timeout_s": 10.0,
                                },
                                {"step": "event", "label": "holding"},
                                {"step": "hold", "duration_s": hold_s},
                            ],
                        }
                    ],
                },
                {"step": "ramp", "to_deg": 0.0, "duration_s": 1.0},
                {"step": "record_stop", "notes": "sweep done"},
            ],
        }
    )


def clamped(angles_deg: tuple[float, ...], limit_deg: float) -> list[float]:
    out = [max(-limit_deg, min(limit_deg, a)) for a in angles_deg]
    for a, c in zip(angles_deg, out, strict=True):
        if a != c:
            print(f"note: {a:g} deg is beyond this bench's bend limit, clamped to {c:g} deg")
    return out


def show_progress(run: RunStatus) -> None:
    p, step = run.progress, run.current_step
    where = f"{step.kind} {step.params}" if step else run.outcome or run.state
    print(f"[{p.step_index}/{p.step_count}] {run.state:<9} {where}", flush=True)


def print_table(result: RunResult) -> None:
    print(f"\n{'repeat':>6} {'angle':>6} {'reference':>10} {'measured':>9} {'rms err':>8}  (deg)")
    for r in result.rows("hold"):
        print(
            f"{r.params.get('repeat', 0):>6.0f} {r.params.get('angle', 0):>6.1f} "
            f"{r.reference_deg or 0:>10.2f} {r.measured_mean_deg or 0:>9.2f} "
            f"{r.error_rms_deg or 0:>8.3f}"
        )
    print(f"\nrun {result.run_id}: {result.outcome}; session {result.session}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--url", default="http://127.0.0.1:8000")
    ap.add_argument("--token", default=None, help="an operator token, when the bench needs one")
    ap.add_argument("--hold-s", type=float, default=10.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default=None, help="write the hold rows here as CSV")
    args = ap.parse_args(argv)
    try:
        with Bench(args.url, token=args.token) as bench:
            angles = clamped(ANGLES_DEG, bench.status().limits.bend_deg)
            plan = sweep_plan(angles, args.hold_s, args.repeats)
            report = bench.validate(plan)
            print(f"plan: {report.step_count} steps, at most {report.estimated_duration_s:.0f} s")
            result = bench.run_plan(plan, progress=show_progress)
    except RunFailedError as exc:
        print(f"the sweep failed: {exc}", file=sys.stderr)
        return 1
    except BenchError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print_table(result)
    if args.out:
        print(f"hold rows written to {result.write_csv(args.out, kind='hold')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
