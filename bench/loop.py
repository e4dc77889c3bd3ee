"""Control-loop timing on the served simulated bench.

Phases, each ``--seconds`` long, in one run so that their figures compare on this machine:
  baseline  an empty loop paced at the same rate in a process of its own: the machine's floor
  idle      the bench following a sine, nothing else touching it
  load      the same, while a second process sends 50 REST requests per second and a viser
            client is connected and receiving the 3D view

Prints one JSON line: achieved rate, period jitter p50/p99/max (ms) and overruns per phase.
Usage: python bench/loop.py [--seconds 15] [--config configs/sim.yaml]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import multiprocessing as mp
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def without_devices(config: Path, drop: set[str]) -> Path:
    """A copy of the bench file without some devices, to measure what they cost the loop."""
    import tempfile

    import yaml

    data = yaml.safe_load(config.read_text())
    data["needle"] = str((config.parent / data["needle"]).resolve())
    observer = data["controller"].get("observer", {})
    if "plant_file" in observer:
        observer["plant_file"] = str((config.parent / observer["plant_file"]).resolve())
    data["devices"] = [d for d in data["devices"] if d["name"] not in drop]
    # an estimator goes with its device, and a fused one with the tracker it fuses
    kept = [e for e in data.get("estimators", []) if e.get("device") not in drop]
    names = {e["name"] for e in kept}
    data["estimators"] = [e for e in kept if e.get("tracker", e["name"]) in names]
    if data["controller"].get("feedback") not in {e["name"] for e in data["estimators"]}:
        raise SystemExit(f"dropping {sorted(drop)} removes the controller's feedback")
    for e in data["estimators"]:
        if "needle" in e:
            e["needle"] = str((config.parent / e["needle"]).resolve())
    out = Path(tempfile.mkdtemp(prefix="bench-loop-")) / config.name
    out.write_text(yaml.safe_dump(data, sort_keys=False))
    return out


def empty_loop(rate_hz: float, seconds: float, priority: int, out: mp.Queue) -> None:  # type: ignore[type-arg]
    if priority:
        with contextlib.suppress(PermissionError):
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    period = 1.0 / rate_hz
    n = int(seconds * rate_hz)
    starts = np.empty(n)
    t0 = time.monotonic()
    for k in range(n):
        d = t0 + k * period
        r = d - time.monotonic()
        if r > 0:
            time.sleep(r)
        starts[k] = time.monotonic()
    jitter = np.abs(np.diff(starts) - period) * 1e3
    out.put(
        {
            "rate_hz": round((n - 1) / (starts[-1] - starts[0]), 2),
            "jitter_ms": {
                "p50": round(float(np.median(jitter)), 4),
                "p99": round(float(np.percentile(jitter, 99)), 4),
                "max": round(float(jitter.max()), 4),
            },
        }
    )


def rest_load(url: str, rps: float, stop: mp.Event, counts: mp.Queue) -> None:  # type: ignore[type-arg]
    paths = ["/api/controller", "/api/devices", "/api/health"]
    done = errors = 0
    period = 1.0 / rps
    with httpx.Client(base_url=url, timeout=5.0) as client:
        t0 = time.monotonic()
        k = 0
        while not stop.is_set():
            d = t0 + k * period
            r = d - time.monotonic()
            if r > 0:
                time.sleep(r)
            try:
                if client.get(paths[k % len(paths)]).status_code == 200:
                    done += 1
                else:
                    errors += 1
            except httpx.HTTPError:
                errors += 1
            k += 1
        elapsed = time.monotonic() - t0
    counts.put({"requests": done, "errors": errors, "rps": round(done / elapsed, 1)})


def viser_client(url: str, stop: threading.Event, stats: dict[str, int]) -> None:
    import viser
    import websockets.sync.client as ws_client

    # viser's browser client names its version in the WebSocket subprotocol
    with ws_client.connect(
        url,
        open_timeout=10,
        max_size=None,
        subprotocols=[f"viser-v{viser.__version__}"],  # type: ignore[list-item]
    ) as ws:
        while not stop.is_set():
            try:
                msg = ws.recv(timeout=0.5)
            except TimeoutError:
                continue
            stats["messages"] += 1
            stats["bytes"] += len(msg)


def timing_after(client: httpx.Client, seconds: float) -> dict:  # type: ignore[type-arg]
    client.post("/api/controller/timing/reset").raise_for_status()
    time.sleep(seconds)
    t = client.get("/api/controller").json()["timing"]
    return {
        k: t[k]
        for k in (
            "rate_hz",
            "ticks",
            "overruns",
            "missed_deadlines",
            "jitter_ms",
            "period_ms",
            "cost_ms",
        )
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=15.0)
    ap.add_argument("--config", default=str(ROOT / "configs" / "sim.yaml"))
    ap.add_argument(
        "--drop-device",
        action="append",
        default=[],
        help="run without this device (and its estimators)",
    )
    args = ap.parse_args()
    if args.drop_device:
        args.config = str(without_devices(Path(args.config), set(args.drop_device)))

    import yaml

    ctl = yaml.safe_load(Path(args.config).read_text())["controller"]
    rate, priority = float(ctl.get("rate_hz", 500)), int(ctl.get("realtime_priority", 0))

    ctx = mp.get_context("spawn")
    q: mp.Queue = ctx.Queue()  # type: ignore[type-arg]
    p = ctx.Process(target=empty_loop, args=(rate, args.seconds, priority, q))
    p.start()
    baseline = q.get()
    p.join()

    port, vport = free_port(), free_port()
    log = open(os.devnull, "wb")  # noqa: SIM115
    server = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "backend",
            "serve",
            "--config",
            args.config,
            "--host",
            "127.0.0.1",
            "--port",
            str(port),
            "--viser-port",
            str(vport),
            "--log-level",
            "warning",
        ],
        cwd=ROOT,
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    url = f"http://127.0.0.1:{port}"
    try:
        with httpx.Client(base_url=url, timeout=10.0) as client:
            deadline = time.monotonic() + 90
            while True:
                try:
                    if client.get("/api/health").json()["status"] == "ok":
                        break
                except (httpx.HTTPError, ValueError):
                    pass
                if time.monotonic() > deadline or server.poll() is not None:
                    raise SystemExit("the server did not start")
                time.sleep(0.3)
            client.put(
                "/api/controller/reference",
                json={"waveform": "sine", "amplitude_deg": 10, "period_s": 10},
            ).raise_for_status()
            time.sleep(2.0)
            idle = timing_after(client, args.seconds)

            stop = ctx.Event()
            counts: mp.Queue = ctx.Queue()  # type: ignore[type-arg]
            loader = ctx.Process(target=rest_load, args=(url, 50.0, stop, counts))
            vstop = threading.Event()
            vstats = {"messages": 0, "bytes": 0}
            vthread = threading.Thread(
                target=viser_client, args=(f"ws://127.0.0.1:{vport}", vstop, vstats)
            )
            vthread.start()
            loader.start()
            time.sleep(1.0)
            load = timing_after(client, args.seconds)
            stop.set()
            vstop.set()
            rest = counts.get(timeout=30)
            loader.join()
            vthread.join()
            load.update({"rest": rest, "viser_client": vstats})
    finally:
        server.send_signal(signal.SIGTERM)
        try:
            server.wait(30)
        except subprocess.TimeoutExpired:
            server.kill()
        log.close()

    print(
        json.dumps(
            {
                "benchmark": "loop",
                "nominal_rate_hz": rate,
                "realtime_priority": priority,
                "seconds_per_phase": args.seconds,
                "baseline_empty_loop": baseline,
                "idle": idle,
                "load": load,
                "p99_jitter_ratio_load_to_idle": round(
                    load["jitter_ms"]["p99"] / max(idle["jitter_ms"]["p99"], 1e-9), 3
                ),
            }
        )
    )


if __name__ == "__main__":
    main()
