"""Shared fixtures: leak checks on every test, a served bench for the API and browser tests."""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import pytest

ROOT = Path(__file__).resolve().parent.parent
SIM = ROOT / "configs" / "sim.yaml"


def sim_clock_bench_file(tmp: Path) -> Path:
    """The shipped simulated bench for the simulated clock (``backend.experiments.simclock``:
    the wall-clock emulators swapped for the in-process backends reading the same twin), as a
    file a test may edit."""
    import yaml

    from backend.config import load_bench
    from backend.experiments.simclock import sim_clock_data

    path = tmp / "sim-clock.yaml"
    path.write_text(yaml.safe_dump(sim_clock_data(load_bench(SIM)), sort_keys=False))
    return path


def sim_bench_file(tmp: Path, **server: Any) -> Path:
    """The shipped simulated bench as a file under ``tmp`` that writes its data there too, its
    ``server`` section updated with ``server`` (its needle files still the shipped ones)."""
    import yaml

    data = yaml.safe_load(SIM.read_text())
    data["needle"] = str((SIM.parent / data["needle"]).resolve())
    for est in data.get("estimators", []):
        if "needle" in est:
            est["needle"] = str((SIM.parent / est["needle"]).resolve())
    data["server"] = {**data["server"], "data_dir": str(tmp / "data"), **server}
    path = tmp / "bench.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


@pytest.fixture(autouse=True)
def _no_leaks() -> Iterator[None]:
    """Fail a test that leaves threads or child processes running."""
    before = set(threading.enumerate())
    yield
    deadline = time.monotonic() + 5.0
    while True:
        threads = [t for t in threading.enumerate() if t not in before and t.is_alive()]
        children = multiprocessing.active_children()
        if not threads and not children:
            return
        if time.monotonic() > deadline:
            pytest.fail(f"test left running: threads {threads}, processes {children}")
        time.sleep(0.05)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class Served:
    url: str
    viser_url: str
    log: Path

    def client(self) -> httpx.Client:
        return httpx.Client(base_url=self.url, timeout=10.0)


def wait_healthy(
    url: str, proc: subprocess.Popen[bytes], log: Path, timeout_s: float = 90.0
) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            pytest.fail(f"server exited with {proc.returncode}:\n{log.read_text()}")
        with contextlib.suppress(httpx.HTTPError):
            r = httpx.get(f"{url}/api/health", timeout=2.0)
            if r.status_code == 200 and r.json()["status"] == "ok":
                return
        time.sleep(0.2)
    pytest.fail(f"server not healthy after {timeout_s} s:\n{log.read_text()}")


@contextlib.contextmanager
def serve(tmp: Path, config: Path = SIM, *extra: str) -> Iterator[Served]:
    with serving(tmp, "serve", "--config", str(config), *extra) as served:
        yield served


@contextlib.contextmanager
def serving(tmp: Path, *command: str) -> Iterator[Served]:
    """``needlebench COMMAND...`` (serve, replay) on free ports, until healthy; stopped after."""
    port, vport = free_port(), free_port()
    log = tmp / "server.log"
    with log.open("wb") as out:
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "backend",
                *command,
                "--host",
                "127.0.0.1",
                "--port",
                str(port),
                "--viser-port",
                str(vport),
            ],
            stdout=out,
            stderr=subprocess.STDOUT,
            cwd=ROOT,
        )
    url = f"http://127.0.0.1:{port}"
    try:
        wait_healthy(url, proc, log)
        yield Served(url, f"http://127.0.0.1:{vport}", log)
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)


@pytest.fixture(scope="package")
def served_bench(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Served]:
    """One simulated bench served for the API tests and one for the browser tests (start-up
    takes seconds): per package, not per session, because a served bench takes most of a core
    while it runs and the unit tests after them need it."""
    with serve(tmp_path_factory.mktemp("served")) as served:
        yield served


def chromium_path() -> str | None:
    return os.environ.get("NEEDLEBENCH_CHROMIUM") or shutil.which("chromium")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Tests marked ``hardware("epos4")`` run only where ``NEEDLEBENCH_HARDWARE`` lists that
    device (comma-separated): they need it attached."""
    available = {d.strip() for d in os.environ.get("NEEDLEBENCH_HARDWARE", "").split(",") if d}
    for item in items:
        for mark in item.iter_markers("hardware"):
            wanted = set(mark.args)
            if not wanted & available:
                needed = ",".join(sorted(wanted)) or "<device>"
                item.add_marker(
                    pytest.mark.skip(reason=f"needs the real device: NEEDLEBENCH_HARDWARE={needed}")
                )
