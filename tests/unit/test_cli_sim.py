"""``needlebench sim epos4``: an emulated EPOS4 on its own, that another program drives."""

from __future__ import annotations

import threading
import time

import pytest
from typer.testing import CliRunner

from backend.cli import build
from backend.cli.sim import run_epos4
from backend.config import load_bench
from backend.twin import Twin
from hardware.clock import WallClock
from hardware.epos4.canopen_driver import Epos4Axis
from hardware.epos4.params import Epos4EmulatorParams, Epos4Params
from hardware.protocols import ControlMode
from hardware.registry import DeviceContext
from tests.conftest import SIM


def test_a_standalone_emulator_is_driven_by_another_client() -> None:
    bench = load_bench(SIM)
    assert bench.file.twin is not None
    clock = WallClock()
    twin = Twin(bench.file.twin, bench.needle, clock)
    params = Epos4EmulatorParams(bus="virtual:standalone", node_id=5, actuator="tendon_neg")
    stop = threading.Event()
    server = threading.Thread(target=run_epos4, args=(params, twin, clock, stop))
    server.start()
    try:
        time.sleep(0.1)
        axis = Epos4Axis(
            "client",
            Epos4Params(bus="virtual:standalone", node_id=5),
            DeviceContext(clock=clock),
        )
        axis.connect()
        try:
            axis.enable(ControlMode.POSITION)
            deadline = time.monotonic() + 3.0
            target = 0.25
            while time.monotonic() < deadline:
                s = axis.read()
                if s.enabled:
                    axis.command_position(min(target, s.position + 0.004))
                axis.end_cycle(clock.now())
                if s.enabled and abs(s.position - target) < 0.002:
                    break
                time.sleep(0.005)
            assert s.position == pytest.approx(target, abs=0.002)
            # hold the target a moment: the drive settles (on a starved machine its position
            # loop may overshoot by a few um), then the twin's nut and the encoder agree
            settle_until = time.monotonic() + 0.3
            while time.monotonic() < settle_until:
                axis.read()
                axis.command_position(target)
                axis.end_cycle(clock.now())
                time.sleep(0.005)
            held = axis.read()
            assert held.position == pytest.approx(target, abs=0.005)
            assert twin.actuator("tendon_neg").nut_mm == pytest.approx(held.position, abs=0.003)
        finally:
            axis.close()
    finally:
        stop.set()
        server.join(5.0)
    assert not server.is_alive()


def test_bad_bus_specs_are_refused_cleanly() -> None:
    result = CliRunner().invoke(build(), ["sim", "epos4", "--bus", "can0"])
    assert result.exit_code == 2
    assert "bus 'can0' is not 'interface:channel'" in result.output
    assert "Traceback" not in result.output
