"""50 concurrent telemetry WebSocket clients against the control loop's jitter (issue 9).

Acceptance: "50 concurrent telemetry WebSocket clients on loopback do not move the control
loop's p99 jitter by more than 10 %". The served simulated bench (``needlebench serve`` on
configs/sim.yaml, 127.0.0.1 only) follows a 10 deg sine through three phases of ``--window-s``
each, in one run so that their figures compare on this machine:

  baseline    nothing connected
  clients     ``--clients`` WebSocket clients on ``/ws/telemetry``, each reading and parsing
              every message (in a process of their own, as browsers would be)
  baseline2   nothing connected again: A/B/A, so drift of a shared machine shows

The loop keeps its timing over its last 5000 ticks (``backend.control.loop``), 10 s at 500 Hz,
so each phase is measured in equal chunks shorter than that (reset, wait, read
``/api/controller``'s ``timing``); a phase's p50 / p99 are the tick-weighted means of its
chunks', its max the largest. The ratio is p99(clients) / mean(p99(baseline), p99(baseline2)).
A tick that overruns makes the next period two long, a jitter of one period: once more than
1 % of ticks overrun (a loaded machine), every p99 reads about one period, and the overrun
fraction per phase is the figure that still moves.

Clients offer permessage-deflate, as browsers do (``--no-compression`` to compare). Each counts
what it receives inside the window: messages and rate against the expected rate (the web side
sends at most ``SEND_HZ``, the core publishes at ``telemetry_hz``), snapshots skipped (seq gaps,
by design when the client is slower than the core), and the age of each message (the core
stamps ``t`` with CLOCK_MONOTONIC, the clients read the same clock). CPU shares are CPU time /
wall time of the phase (1.0 = one core), per process: the web process (uvicorn + FastAPI +
viser; its asyncio thread apart), the bench core, its helper processes, the client process;
with the load average and the real-time threads of other people's processes, to judge how
shared the machine was. ``cpu_us_per_message`` is what one message cost the web process's
asyncio thread (above the baselines) and the client, in CPU time.

To look into a bad ratio: ``--profile-web FILE`` profiles the web process's asyncio thread
during the clients phase (CPU time); ``--promote-core-threads`` tries the core's normal
threads at real-time priority just below the loop (see ``promote_threads``).

Prints one JSON line. Usage: python bench/ws_clients.py [--window-s 30] [--clients 50]
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import multiprocessing as mp
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
# the project's modules are imported in main(): the client process (spawned, so it imports
# this file again) needs none of them

HOST = "127.0.0.1"
START_TIMEOUT_S = 180.0  # a shared 2-core machine under load starts slowly
CONNECT_TIMEOUT_S = 60.0  # 50 handshakes on a loaded 2-core machine
SETTLE_S = 2.0  # after a change of load, before measuring
CHUNK_FILL = 0.8  # a chunk covers at most this share of the loop's timing window
TERM_TIMEOUT_S = 30.0
HTTP_TIMEOUT_S = 30.0
CLK_TCK = os.sysconf("SC_CLK_TCK")


# -- processes ------------------------------------------------------------------------------
def load_average() -> float:
    """The machine's 1-minute load average: how shared it was while measuring."""
    return float(Path("/proc/loadavg").read_text().split()[0])


def free_port() -> int:
    with socket.socket() as s:
        s.bind((HOST, 0))
        return int(s.getsockname()[1])


def _stat(path: Path) -> list[str] | None:
    """A /proc stat file after the command name (which may hold spaces), or None if gone.
    Field N of proc(5) is item N - 3."""
    try:
        return path.read_text().rsplit(")", 1)[1].split()
    except (FileNotFoundError, ProcessLookupError, PermissionError):
        return None


def _stat_fields(pid: int) -> list[str] | None:
    return _stat(Path(f"/proc/{pid}/stat"))


def cpu_s(pid: int) -> float | None:
    """User + system CPU seconds of a process (fields 14, 15 of /proc/PID/stat)."""
    f = _stat_fields(pid)
    return None if f is None else (int(f[11]) + int(f[12])) / CLK_TCK


def start_ticks(pid: int) -> int | None:
    """When a process started (field 22), to tell a pid from a later one reusing it."""
    f = _stat_fields(pid)
    return None if f is None else int(f[19])


def process_role(pid: int, ppid: int, web_pid: int) -> str:
    """What a process under the web process is: the bench core is its multiprocessing child
    (``backend.core.link.CoreProcess``); device and emulator hosts sit under the core."""
    try:
        argv = Path(f"/proc/{pid}/cmdline").read_bytes()
    except (FileNotFoundError, ProcessLookupError):
        return "gone"
    if b"resource_tracker" in argv:
        return "resource tracker"
    return "core" if ppid == web_pid else "helper"


def descendants(root: int) -> list[tuple[int, int]]:
    """(pid, ppid) of every live process under ``root`` (Linux: ppid from /proc/*/stat)."""
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            f = _stat_fields(int(entry.name))
            if f is not None:
                children.setdefault(int(f[1]), []).append(int(entry.name))
    out: list[tuple[int, int]] = []
    todo = [root]
    while todo:
        parent = todo.pop()
        for c in children.get(parent, []):
            out.append((c, parent))
            todo.append(c)
    return out


def thread_cpu_s(pid: int) -> dict[str, float]:
    """CPU seconds per thread of a process, keyed "main" (the thread whose id is the pid: for
    uvicorn, the asyncio loop) or by the thread's kernel name (libzmq names its I/O threads;
    Python 3.11 leaves the others "python"), summed per name."""
    out: dict[str, float] = {}
    for task in Path(f"/proc/{pid}/task").glob("*"):
        f = _stat(task / "stat")
        if f is None:
            continue
        with contextlib.suppress(OSError):
            key = "main" if task.name == str(pid) else "other:" + (task / "comm").read_text()
            out[key.strip()] = out.get(key.strip(), 0.0) + (int(f[11]) + int(f[12])) / CLK_TCK
    return out


def scheduling(pid: int) -> str:
    """The scheduling policy of each of a process's threads, by policy name."""
    names = {0: "other", 1: "fifo", 2: "rr", 3: "batch", 5: "idle"}
    seen: dict[str, int] = {}
    for task in Path(f"/proc/{pid}/task").glob("*"):
        f = _stat(task / "stat")
        if f is None:
            continue
        pol = names.get(int(f[38]), f[38]) + (f":{f[37]}" if f[37] != "0" else "")
        seen[pol] = seen.get(pol, 0) + 1
    return ", ".join(f"{n} {k}" for k, n in sorted(seen.items()))


def promote_threads(pid: int, priority: int) -> int:
    """SCHED_FIFO at ``priority`` for every normal-policy thread of ``pid``; returns how many.

    An experiment, not a fix: ``backend.core.process._live_core`` means the drivers' threads
    to run real-time just below the loop, but asks with SCHED_RESET_ON_FORK, which also resets
    threads (they are clones), so they run SCHED_OTHER. Preempted while holding the GIL, they
    make the real-time loop wait. This shows what the intended policy would do."""
    flags = os.SCHED_FIFO | getattr(os, "SCHED_RESET_ON_FORK", 0)
    n = 0
    for task in Path(f"/proc/{pid}/task").glob("*"):
        f = _stat(task / "stat")
        if f is not None and int(f[38]) == os.SCHED_OTHER:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.sched_setscheduler(int(task.name), flags, os.sched_param(priority))
                n += 1
    return n


def foreign_rt_threads(ours: set[int]) -> int:
    """Real-time threads of user processes other than ours: on a shared machine, another
    bench's loop (or a test thread left SCHED_FIFO) competes with ours for the same cores at
    the same priority, and with everything else ahead of it."""
    n = 0
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit() or int(proc.name) in ours:
            continue
        try:
            if not (proc / "cmdline").read_bytes():
                continue  # a kernel thread
        except (FileNotFoundError, ProcessLookupError, PermissionError):
            continue
        for task in proc.glob("task/*"):
            f = _stat(task / "stat")
            n += f is not None and int(f[38]) in (os.SCHED_FIFO, os.SCHED_RR)
    return n


@dataclass
class Tracked:
    """Processes this bench started, directly or not, to measure and to make sure they end."""

    web_pid: int
    promote_priority: int | None = None  # see promote_threads
    promoted: int = 0
    start: dict[int, int] = field(default_factory=dict)  # pid -> start ticks
    role: dict[int, str] = field(default_factory=dict)

    def refresh(self) -> None:
        for pid, ppid in descendants(self.web_pid):
            st = start_ticks(pid)
            if st is not None and pid not in self.start:
                self.start[pid] = st
                self.role[pid] = process_role(pid, ppid, self.web_pid)
        if self.promote_priority is not None:
            for pid in self.groups()["core"]:
                self.promoted += promote_threads(pid, self.promote_priority)

    def groups(self) -> dict[str, list[int]]:
        out: dict[str, list[int]] = {"web": [self.web_pid], "core": [], "helpers": []}
        for pid, role in self.role.items():
            out["core" if role == "core" else "helpers"].append(pid)
        return out

    def alive(self) -> list[int]:
        out = [p for p, st in self.start.items() if start_ticks(p) == st]
        f = _stat_fields(self.web_pid)
        return out + ([self.web_pid] if f is not None and f[0] != "Z" else [])


class CpuMeter:
    """CPU time of groups of processes, and of the web process's threads, across a phase, as
    shares of its wall time (1.0 = one core busy)."""

    def __init__(self, groups: dict[str, list[int]], web_pid: int) -> None:
        self.groups = groups
        self.web_pid = web_pid
        self.t0 = time.monotonic()
        self.c0 = {k: self._sum(v) for k, v in groups.items()}
        self.th0 = thread_cpu_s(web_pid)

    @staticmethod
    def _sum(pids: list[int]) -> float:
        return sum(c for c in (cpu_s(p) for p in pids) if c is not None)

    def shares(self) -> dict[str, Any]:
        wall = time.monotonic() - self.t0
        out: dict[str, Any] = {
            k: round((self._sum(v) - self.c0[k]) / wall, 4) for k, v in self.groups.items()
        }
        out["load_average_1min"] = load_average()  # how shared the machine was
        ours = {os.getpid(), self.web_pid, *(p for v in self.groups.values() for p in v)}
        out["foreign_rt_threads"] = foreign_rt_threads(ours)
        th1 = thread_cpu_s(self.web_pid)
        out["web_threads"] = {
            k: round((v - self.th0.get(k, 0.0)) / wall, 4) for k, v in sorted(th1.items())
        }
        return out


# -- the clients ----------------------------------------------------------------------------
@dataclass
class ClientLog:
    """What one client received: its receive times, the snapshot seqs and core stamps."""

    recv_s: list[float] = field(default_factory=list)
    seq: list[int] = field(default_factory=list)
    t_core_s: list[float] = field(default_factory=list)
    bad: int = 0  # messages that were not telemetry JSON
    error: str | None = None


async def _client(url: str, compression: str | None, log: ClientLog, ready: asyncio.Event) -> None:
    """Read and parse every message until cancelled."""
    import websockets.asyncio.client as wsc

    try:
        async with wsc.connect(
            url,
            compression=compression,
            proxy=None,  # loopback only, whatever the environment says
            open_timeout=CONNECT_TIMEOUT_S,
            max_size=None,
        ) as ws:
            ready.set()
            async for msg in ws:
                now = time.monotonic()
                try:
                    body = json.loads(msg)
                    seq, t = int(body["seq"]), float(body["t"])
                    if body.get("type") != "telemetry":
                        raise ValueError(body.get("type"))
                except (ValueError, KeyError, TypeError):
                    log.bad += 1
                    continue
                log.recv_s.append(now)
                log.seq.append(seq)
                log.t_core_s.append(t)
            log.error = "the server closed the connection"
    except Exception as exc:  # refused, reset, timed out: report it, do not hang the bench
        log.error = f"{type(exc).__name__}: {exc}"
    finally:
        ready.set()


def summarize(logs: list[ClientLog], t0: float, t1: float, expected_hz: float) -> dict[str, Any]:
    """Per-client counts inside [t0, t1] (monotonic s), pooled message ages."""
    wall = t1 - t0
    counts, gaps, ages = [], 0, []
    for lg in logs:
        r = np.asarray(lg.recv_s)
        inside = (r >= t0) & (r <= t1)
        counts.append(int(inside.sum()))
        s = np.asarray(lg.seq)[inside]
        if s.size > 1:
            d = np.diff(s)
            gaps += int(np.clip(d - 1, 0, None).sum())
        ages.append((r[inside] - np.asarray(lg.t_core_s)[inside]) * 1e3)
    c = np.asarray(counts, dtype=float)
    age = np.concatenate(ages) if ages else np.zeros(0)
    rates = c / wall
    return {
        "measured_s": round(wall, 3),
        "connected": sum(lg.error is None for lg in logs),
        "errors": sorted({lg.error for lg in logs if lg.error is not None}),
        "bad_messages": sum(lg.bad for lg in logs),
        "messages_per_client": {
            "min": int(c.min()) if c.size else 0,
            "median": float(np.median(c)) if c.size else 0.0,
            "max": int(c.max()) if c.size else 0,
            "total": int(c.sum()),
        },
        "rate_hz_per_client": {
            "min": round(float(rates.min()), 2) if c.size else 0.0,
            "median": round(float(np.median(rates)), 2) if c.size else 0.0,
            "expected": round(expected_hz, 2),
        },
        "clients_below_90pct_rate": int((rates < 0.9 * expected_hz).sum()),
        "snapshots_skipped": gaps,
        "message_age_ms": {
            "p50": round(float(np.median(age)), 3) if age.size else None,
            "p99": round(float(np.percentile(age, 99)), 3) if age.size else None,
            "max": round(float(age.max()), 3) if age.size else None,
        },
    }


def clients_process(
    url: str, n: int, compression: str | None, expected_hz: float, conn: Any
) -> None:
    """Run ``n`` clients; tell the parent when all are connected; on (t0, t1), stop and send
    back the summary of that window."""

    async def main() -> dict[str, Any]:
        logs = [ClientLog() for _ in range(n)]
        readies = [asyncio.Event() for _ in range(n)]
        tasks = [
            asyncio.create_task(_client(url, compression, lg, rd))
            for lg, rd in zip(logs, readies, strict=True)
        ]
        await asyncio.gather(*(r.wait() for r in readies))
        conn.send(
            {
                "connected": sum(lg.error is None for lg in logs),
                "errors": sorted({lg.error for lg in logs if lg.error}),
            }
        )
        loop = asyncio.get_running_loop()
        window = await loop.run_in_executor(None, conn.recv)
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        return summarize(logs, window[0], window[1], expected_hz)

    try:
        result = asyncio.run(main())
    except Exception as exc:  # the parent must hear of it, not wait for ever
        result = {"error": f"{type(exc).__name__}: {exc}"}
    with contextlib.suppress(OSError):  # the parent gone: nobody to tell
        conn.send(result)
    conn.close()


# -- the loop's timing ----------------------------------------------------------------------
def call(client: httpx.Client, method: str, path: str, latencies_ms: list[float]) -> Any:
    """One REST call, retried once on a timeout (a starved web process on a loaded machine);
    its latency goes to ``latencies_ms``."""
    for attempt in (1, 2):
        t0 = time.monotonic()
        try:
            r = client.request(method, path)
        except httpx.TimeoutException:
            if attempt == 2:
                raise SystemExit(
                    f"{method} {path}: no answer within {HTTP_TIMEOUT_S:.0f} s, twice"
                ) from None
            continue
        latencies_ms.append((time.monotonic() - t0) * 1e3)
        if r.status_code != 200:
            raise SystemExit(f"{method} {path}: HTTP {r.status_code} {r.text[:300]}")
        return r.json()
    raise AssertionError("unreachable")


def chunked_timing(
    client: httpx.Client, seconds: float, rate_hz: float, window_ticks: int
) -> dict[str, Any]:
    """The loop's timing over ``seconds``, in chunks its ``window_ticks`` window holds whole."""
    max_chunk = CHUNK_FILL * window_ticks / rate_hz
    n = max(1, math.ceil(seconds / max_chunk))
    chunks = []
    rest_ms: list[float] = []
    for _ in range(n):
        call(client, "POST", "/api/controller/timing/reset", rest_ms)
        time.sleep(seconds / n)
        chunks.append(call(client, "GET", "/api/controller", rest_ms)["timing"])
    ticks = np.asarray([c["window"] for c in chunks], dtype=float)
    w = ticks / ticks.sum()

    def mean_of(group: str, key: str) -> float:
        return round(float(sum(wi * c[group][key] for wi, c in zip(w, chunks, strict=True))), 4)

    return {
        "jitter_ms": {
            "p50": mean_of("jitter_ms", "p50"),
            "p99": mean_of("jitter_ms", "p99"),
            "max": max(c["jitter_ms"]["max"] for c in chunks),
            "p99_chunks": [c["jitter_ms"]["p99"] for c in chunks],
        },
        "cost_ms": {"p50": mean_of("cost_ms", "p50"), "p99": mean_of("cost_ms", "p99")},
        "rate_hz": round(float(sum(wi * c["rate_hz"] for wi, c in zip(w, chunks, strict=True))), 2),
        "ticks": int(sum(c["ticks"] for c in chunks)),
        "overruns": int(sum(c["overruns"] for c in chunks)),
        "missed_deadlines": int(sum(c["missed_deadlines"] for c in chunks)),
        # more than 1 % overruns pin the p99 at about one period: then this is the finer figure
        "overrun_fraction": round(
            sum(c["overruns"] for c in chunks) / max(1, sum(c["ticks"] for c in chunks)), 4
        ),
        # a chunk read late holds more ticks than the window: its figures cover the last 5000
        "truncated_chunks": sum(c["ticks"] > c["window"] for c in chunks),
        "rest_latency_ms_max": round(max(rest_ms), 1),
    }


def telemetry_drops(client: httpx.Client) -> int:
    """Snapshots the web process missed from the core (the mirror's seq gaps)."""
    return int(call(client, "GET", "/api/health", [])["telemetry_drops"])


# -- the run --------------------------------------------------------------------------------
# the web process under cProfile, timing its main thread's CPU (not wall) time: on a shared
# machine wall time mostly measures waiting for a core. SIGUSR1 / SIGUSR2 start and stop it
# (the clients phase only). uvicorn raises the SIGTERM it caught again once it has shut down:
# a handler turns that into an exit that writes the profile.
PROFILE_MAIN = """
import cProfile, runpy, signal, sys, time
out = sys.argv.pop(1)
prof = cProfile.Profile(time.thread_time)
signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
signal.signal(signal.SIGUSR1, lambda *_: prof.enable())
signal.signal(signal.SIGUSR2, lambda *_: prof.disable())
try:
    runpy.run_module("backend", run_name="__main__", alter_sys=True)
finally:
    prof.disable()
    prof.dump_stats(out)
"""


def start_server(
    config: str, port: int, viser_port: int, viz: bool, profile: Path | None, log: Any
) -> subprocess.Popen[bytes]:
    """``needlebench serve``, its output to ``log`` (a file: a pipe nobody reads would block
    it); with ``profile``, under cProfile (its main thread: the asyncio loop that runs FastAPI
    and the WebSocket sends), written there when it exits on SIGTERM."""
    entry = ["-m", "backend"] if profile is None else ["-c", PROFILE_MAIN, str(profile)]
    cmd = [
        sys.executable,
        *entry,
        "serve",
        "--config",
        config,
        "--host",
        HOST,
        "--port",
        str(port),
        "--viser-port",
        str(viser_port),
        "--log-level",
        "warning",
    ]
    if not viz:
        cmd.append("--no-viz")
    return subprocess.Popen(cmd, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)


def wait_healthy(client: httpx.Client, server: subprocess.Popen[bytes], log: Any) -> None:
    deadline = time.monotonic() + START_TIMEOUT_S
    while True:
        with contextlib.suppress(httpx.HTTPError, ValueError, KeyError):
            if client.get("/api/health").json()["status"] == "ok":
                return
        if server.poll() is not None:
            log.seek(0)
            err = log.read().decode(errors="replace")
            raise SystemExit(f"the server exited ({server.returncode}):\n{err[-3000:]}")
        if time.monotonic() > deadline:
            raise SystemExit(f"the server was not healthy within {START_TIMEOUT_S:.0f} s")
        time.sleep(0.3)


def stop_server(server: subprocess.Popen[bytes], tracked: Tracked | None) -> list[int]:
    """SIGTERM (the lifespan makes the drives safe and stops the core), then insist; every
    process it started must be gone. Returns the pids that had to be killed."""
    if tracked is not None:
        tracked.refresh()
    if server.poll() is None:
        server.send_signal(signal.SIGTERM)
        try:
            server.wait(TERM_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait(10)
    killed: list[int] = []
    if tracked is None:
        return killed
    deadline = time.monotonic() + 10.0  # the core notices its parent is gone within 50 ticks
    while tracked.alive() and time.monotonic() < deadline:
        time.sleep(0.2)
    for pid in tracked.alive():
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)
            killed.append(pid)
    return killed


@dataclass(frozen=True)
class Run:
    """What every phase needs: the served bench, how to read its loop, the REST client."""

    port: int
    rate_hz: float
    window_ticks: int  # the loop's timing window (backend.control.loop.TIMING_WINDOW_TICKS)
    expected_ws_hz: float
    window_s: float
    client: httpx.Client
    tracked: Tracked
    profile: bool  # the web process runs PROFILE_MAIN

    def profiling(self, on: bool) -> None:
        if self.profile:
            os.kill(self.tracked.web_pid, signal.SIGUSR1 if on else signal.SIGUSR2)

    def timing(self) -> dict[str, Any]:
        return chunked_timing(self.client, self.window_s, self.rate_hz, self.window_ticks)


def phase_idle(run: Run) -> tuple[dict[str, Any], dict[str, Any]]:
    time.sleep(SETTLE_S)
    run.tracked.refresh()
    meter = CpuMeter(run.tracked.groups(), run.tracked.web_pid)
    timing = run.timing()
    return timing, meter.shares()


def phase_clients(
    run: Run, n_clients: int, compression: str | None
) -> tuple[dict[str, Any], dict[str, Any], dict[str, Any]]:
    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe()
    url = f"ws://{HOST}:{run.port}/ws/telemetry"
    proc = ctx.Process(
        target=clients_process,
        args=(url, n_clients, compression, run.expected_ws_hz, child),
        name="ws-clients",
    )
    proc.start()
    child.close()
    clients_pid = proc.pid
    if clients_pid is None:
        raise SystemExit("the client process did not start")
    try:
        if not parent.poll(CONNECT_TIMEOUT_S + 30):
            raise SystemExit("the WebSocket clients did not connect in time")
        hello = parent.recv()
        if "connected" not in hello:
            raise SystemExit(f"the client process failed: {hello.get('error')}")
        time.sleep(SETTLE_S)
        run.tracked.refresh()
        meter = CpuMeter(run.tracked.groups() | {"clients": [clients_pid]}, run.tracked.web_pid)
        run.profiling(True)
        t0 = time.monotonic()
        timing = run.timing()
        t1 = time.monotonic()
        run.profiling(False)
        cpu = meter.shares()
        parent.send((t0, t1))
        if not parent.poll(60):
            raise SystemExit("the client process did not report")
        summary = parent.recv()
        if "error" in summary:
            raise SystemExit(f"the client process failed: {summary['error']}")
    finally:
        proc.join(15)
        if proc.is_alive():
            proc.terminate()
            proc.join(5)
        parent.close()
    return timing, summary, cpu


def print_profile(path: Path, top: int = 25) -> None:
    """The web process's hottest functions by own time, to stderr (the JSON line stays alone
    on stdout)."""
    import pstats

    if not path.exists():
        print(f"no profile at {path}: the web process did not exit cleanly", file=sys.stderr)
        return
    stats = pstats.Stats(str(path), stream=sys.stderr)
    stats.sort_stats("tottime").print_stats(top)
    stats.sort_stats("cumulative").print_stats(top)


def parse_args() -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    ap.add_argument("--window-s", type=float, default=30.0, help="length of each phase")
    ap.add_argument("--clients", type=int, default=50)
    ap.add_argument("--config", default=str(ROOT / "configs" / "sim.yaml"))
    ap.add_argument(
        "--no-compression", action="store_true", help="clients do not offer permessage-deflate"
    )
    ap.add_argument("--no-viz", action="store_true", help="serve without the viser view")
    ap.add_argument(
        "--promote-core-threads",
        action="store_true",
        help="experiment: the core's normal threads SCHED_FIFO just below the loop "
        "(what backend.core.process intends for driver threads)",
    )
    ap.add_argument(
        "--profile-web",
        type=Path,
        default=None,
        help="profile the web process's asyncio thread (CPU time) during the clients phase; "
        "write the stats here, print the top to stderr",
    )
    args = ap.parse_args()
    if args.window_s <= 0 or args.clients < 1:
        ap.error("--window-s must be > 0 and --clients >= 1")
    return args


def measure(args: argparse.Namespace, ctl: dict[str, Any], log: Any) -> dict[str, Any]:
    """Serve the bench, run the three phases, stop everything; the raw figures."""
    from backend.api.telemetry import SEND_HZ
    from backend.control.loop import TIMING_WINDOW_TICKS
    from backend.core.process import DRIVER_THREAD_PRIORITY_BELOW_LOOP

    rate_hz = float(ctl.get("rate_hz", 500.0))
    # the web side looks at the mirror every 1/SEND_HZ s and sends what is new
    expected_hz = min(SEND_HZ, float(ctl.get("telemetry_hz", 60.0)))
    promote = None
    if args.promote_core_threads:
        promote = max(1, int(ctl.get("realtime_priority", 0)) - DRIVER_THREAD_PRIORITY_BELOW_LOOP)
    port = free_port()
    server = start_server(args.config, port, free_port(), not args.no_viz, args.profile_web, log)
    tracked = Tracked(server.pid, promote)
    out: dict[str, Any] = {"nominal_rate_hz": rate_hz, "expected_ws_rate_hz": expected_hz}
    try:
        with httpx.Client(
            base_url=f"http://{HOST}:{port}", timeout=HTTP_TIMEOUT_S, trust_env=False
        ) as client:
            wait_healthy(client, server, log)
            tracked.refresh()
            run = Run(
                port,
                rate_hz,
                TIMING_WINDOW_TICKS,
                expected_hz,
                args.window_s,
                client,
                tracked,
                profile=args.profile_web is not None,
            )
            client.put(
                "/api/controller/reference",
                json={"waveform": "sine", "amplitude_deg": 10, "period_s": 10},
            ).raise_for_status()
            drops0 = telemetry_drops(client)
            out["baseline"], out["cpu_baseline"] = phase_idle(run)
            compression = None if args.no_compression else "deflate"
            out["clients"], out["ws"], out["cpu_clients"] = phase_clients(
                run, args.clients, compression
            )
            out["baseline2"], out["cpu_baseline2"] = phase_idle(run)
            out["core_to_web_drops"] = telemetry_drops(client) - drops0
            out["scheduling"] = {
                "core": ", ".join(scheduling(p) for p in tracked.groups()["core"]),
                "web": scheduling(tracked.web_pid),
            }
            out["helper_processes"] = len(tracked.groups()["helpers"])
    finally:
        killed = stop_server(server, tracked)
    out["promoted_core_threads"] = tracked.promoted
    out["killed_leftovers"] = killed
    return out


def figures(args: argparse.Namespace, m: dict[str, Any]) -> dict[str, Any]:
    """The JSON line: the p99 per phase and their ratio first, the details after."""
    p99 = {k: m[k]["jitter_ms"]["p99"] for k in ("baseline", "clients", "baseline2")}
    p99_base = (p99["baseline"] + p99["baseline2"]) / 2.0
    ws = m["ws"]
    cpu = {k: m[f"cpu_{k}"] for k in ("baseline", "clients", "baseline2")}
    # what a message cost in CPU time (not wall time: on a loaded machine the web process gets
    # a share of a core, not what it asks for): the web process's asyncio thread above the
    # baselines', and the client process's
    sent = ws["messages_per_client"]["total"]
    main = {k: c["web_threads"].get("main", 0.0) for k, c in cpu.items()}
    main_extra = main["clients"] - (main["baseline"] + main["baseline2"]) / 2.0
    per_msg_us = (
        {
            "web_main_thread": round(main_extra * ws["measured_s"] / sent * 1e6, 1),
            "client": round(cpu["clients"]["clients"] * ws["measured_s"] / sent * 1e6, 1),
        }
        if sent
        else None
    )
    return {
        "benchmark": "ws_clients",
        "window_s": args.window_s,
        "clients": args.clients,
        "compression": not args.no_compression,
        "viz": not args.no_viz,
        "nominal_rate_hz": m["nominal_rate_hz"],
        "expected_ws_rate_hz": m["expected_ws_rate_hz"],
        "p99_jitter_ms": p99,
        "p99_ratio": round(p99["clients"] / max(p99_base, 1e-9), 3),
        "baseline_drift": round(p99["baseline2"] / max(p99["baseline"], 1e-9), 3),
        "overrun_fraction": {k: m[k]["overrun_fraction"] for k in p99},
        "phases": {k: m[k] for k in ("baseline", "clients", "baseline2")},
        "ws": ws,
        "core_to_web_drops": m["core_to_web_drops"],
        "cpu_us_per_message": per_msg_us,
        "cpu_share_of_one_core": cpu,
        "helper_processes": m["helper_processes"],
        "scheduling": m["scheduling"],
        "promoted_core_threads": m["promoted_core_threads"],
        "killed_leftovers": m["killed_leftovers"],
    }


def main() -> None:
    import yaml

    args = parse_args()
    ctl = yaml.safe_load(Path(args.config).read_text())["controller"]
    with tempfile.TemporaryFile() as log:
        m = measure(args, ctl, log)
    if args.profile_web is not None:
        print_profile(args.profile_web)
    print(json.dumps(figures(args, m)))


if __name__ == "__main__":
    main()
