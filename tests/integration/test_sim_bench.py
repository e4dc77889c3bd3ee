"""The whole simulated bench in one process on the simulated clock."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import yaml

from backend.config import load_bench
from backend.core.bench import BenchCore, CommandError
from backend.records import ControlRecord
from hardware.clock import SimClock
from hardware.errors import DevicesInitError
from tests.conftest import SIM, sim_clock_bench_file


@pytest.fixture
def sim_bench(tmp_path: Path) -> Path:
    return sim_clock_bench_file(tmp_path)


@pytest.fixture
def core(sim_bench: Path) -> Iterator[BenchCore]:
    c = BenchCore(load_bench(sim_bench), SimClock())
    c.connect()
    c.run_for(0.1)  # the first tracker samples arrive
    try:
        yield c
    finally:
        c.close()


def record(core: BenchCore) -> list[tuple[float, float | None, float | None, float]]:
    rows: list[tuple[float, float | None, float | None, float]] = []
    assert core.twin is not None
    twin = core.twin

    def on(_name: str, s: ControlRecord) -> None:
        rows.append((s.host_time_s, s.reference_deg, s.measured_deg, twin.truth().bend_deg))

    core.bus.subscribe("controller", on)
    return rows


def test_sixty_seconds_of_sine_on_the_simulated_clock(core: BenchCore) -> None:
    # how much faster than real time this runs is a benchmark figure (bench/epos4.py)
    rows = record(core)
    core.run_for(0.5)
    core.command("set_reference", {"waveform": "sine", "amplitude_deg": 10, "period_s": 10})
    core.run_for(60.0)
    a = np.array([r for r in rows if r[1] is not None and r[2] is not None], dtype=float)
    assert a[-1, 0] - a[0, 0] == pytest.approx(60.0, abs=0.01)
    assert np.corrcoef(a[:, 1], a[:, 2])[0, 1] > 0.95  # measured (noisy EM) follows the reference
    settled = a[a[:, 0] > a[0, 0] + 10.0]
    assert (
        np.mean(np.abs(settled[:, 1] - settled[:, 3])) < 0.5
    )  # the true bend tracks within 0.5 deg
    stats = core.loop.timing.stats()
    assert stats.rate_hz == pytest.approx(500.0)
    assert core.controller.state.value == "running"
    assert all(r["drops"] == 0 for r in core.device_rows(core.clock.now()))


def test_same_seed_same_run(sim_bench: Path) -> None:
    def run() -> float:
        c = BenchCore(load_bench(sim_bench), SimClock())
        c.connect()
        c.run_for(0.1)
        c.command("set_reference", {"waveform": "sine", "amplitude_deg": 10, "period_s": 2})
        c.run_for(3.0)
        assert c.twin is not None
        bend = c.twin.truth().bend_deg
        c.close()
        return bend

    assert run() == run()


def test_estop_disables_the_drives_within_one_period(core: BenchCore) -> None:
    core.command("set_reference", {"waveform": "sine", "amplitude_deg": 15, "period_s": 4})
    core.run_for(1.0)
    assert all(core.bus.latest(f"devices/{m}").enabled for m in ("motor_pos", "motor_neg"))
    reply = core.command("estop", {})
    # the command itself disables the drives, before the next tick starts
    assert reply == {"state": "estopped", "drives_enabled": False}
    core.run_for(core.loop.period_s)  # one period later, the drives report it
    for m in ("motor_pos", "motor_neg"):
        s = core.bus.latest(f"devices/{m}")
        assert not s.enabled
        assert s.state == "switch_on_disabled"
        assert s.current_a == 0.0
    with pytest.raises(CommandError, match="cannot start while estopped"):
        core.command("set_reference", {"waveform": "constant", "offset_deg": 5})
    assert core.command("reset", {})["state"] == "idle"


def test_lost_feedback_faults_and_makes_safe(core: BenchCore) -> None:
    core.command("set_reference", {"waveform": "constant", "offset_deg": 10})
    core.run_for(2.0)
    core.devices["em"].device.unplug("distal")
    core.run_for(0.3)
    fault = core.controller.fault
    assert core.controller.state.value == "faulted"
    assert fault is not None
    assert fault.code == "stale_feedback"
    assert "em_fused" in fault.message  # the tracker's loss silences the fused angle too
    # on_fault: hold (the default): the drives stay where they are, powered
    held = core.bus.latest("devices/motor_pos").position
    core.run_for(0.3)
    s = core.bus.latest("devices/motor_pos")
    assert s.enabled
    assert s.position == pytest.approx(held, abs=0.002)


@pytest.mark.parametrize(
    "fault", ["over_current", "following_error", "node_silent", "lost_heartbeat"]
)
def test_an_axis_fault_faults_the_controller_and_the_other_tendon_holds(
    core: BenchCore, fault: str
) -> None:
    core.command("set_reference", {"waveform": "constant", "offset_deg": 5})
    core.run_for(1.0)
    held = core.bus.latest("devices/motor_pos").position
    core.emulators["motor_neg"].inject(fault)  # type: ignore[attr-defined]
    # the drive's EMCY, or the silence of a node, is seen within one period (a silent node
    # one period after its reply was due); a drive that stops hearing the host's heartbeat
    # faults when its consumer time runs out (3 x 50 ms), and the host knows one period later
    if fault == "lost_heartbeat":
        core.run_for(0.05)  # the last heartbeat was at most 50 ms before: 100 ms remain at least
        assert core.controller.state.value == "running"  # the consumer time has not run out
        firmware = core.emulators["motor_neg"].drive.firmware  # type: ignore[attr-defined]
        for _ in range(200):
            core.run_for(core.loop.period_s)
            if firmware.state == "fault":
                break
        assert firmware.state == "fault"
    core.run_for(core.loop.period_s * (2 if fault == "node_silent" else 1))
    assert core.controller.state.value == "faulted"
    assert core.controller.fault is not None
    code = {
        "over_current": "0x2310",
        "following_error": "0x8611",
        "node_silent": "0x8130",
        "lost_heartbeat": "0x8130",
    }
    assert core.controller.fault.message.startswith("motor_neg: ")
    assert f"({code[fault]})" in core.controller.fault.message
    core.run_for(0.5)
    pos = core.bus.latest("devices/motor_pos")
    assert pos.enabled  # on_fault: hold
    assert pos.position == pytest.approx(held, abs=0.005)
    assert not core.bus.latest("devices/motor_neg").enabled
    core.command("reset", {})
    core.run_for(0.01)
    assert not core.bus.latest("devices/motor_pos").enabled  # idle: powered off


def test_reset_clears_a_drive_fault_and_the_loop_closes_again(core: BenchCore) -> None:
    core.command("set_reference", {"waveform": "constant", "offset_deg": 5})
    core.run_for(1.0)
    core.emulators["motor_neg"].inject("over_current")  # type: ignore[attr-defined]
    core.run_for(0.1)
    assert core.controller.state.value == "faulted"
    assert core.bus.latest("devices/motor_neg").fault is not None
    core.command("reset", {})  # the operator's reset: the controller's, and the drives' faults
    core.run_for(0.3)
    assert core.controller.state.value == "idle"  # a fault that is going away does not re-trip
    assert core.bus.latest("devices/motor_neg").fault is None
    core.command("set_reference", {"waveform": "constant", "offset_deg": 5})
    core.run_for(2.0)
    assert core.controller.state.value == "running"
    assert core.twin is not None
    assert abs(core.twin.truth().bend_deg - 5.0) < 1.0


def test_on_fault_release_pays_the_tendons_out_to_home(tmp_path: Path, sim_bench: Path) -> None:
    data = yaml.safe_load(sim_bench.read_text())
    data["controller"]["on_fault"] = "release"
    path = tmp_path / "release.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    c = BenchCore(load_bench(path), SimClock())
    c.connect()
    try:
        c.run_for(0.5)
        c.command("set_reference", {"waveform": "constant", "offset_deg": 10})
        c.run_for(2.0)
        assert c.bus.latest("devices/motor_pos").position > 0.3
        c.emulators["motor_neg"].inject("over_current")  # type: ignore[attr-defined]
        c.run_for(0.01)
        assert c.controller.state.value == "faulted"
        c.run_for(3.0)
        pos = c.bus.latest("devices/motor_pos")
        assert pos.position == pytest.approx(0.0, abs=0.01)
        assert not pos.enabled  # home, then powered off
        assert c.twin is not None
        assert abs(c.twin.truth().bend_deg) < 1.0  # the needle straightened
    finally:
        c.close()


def test_no_closed_loop_without_feedback(sim_bench: Path) -> None:
    c = BenchCore(load_bench(sim_bench), SimClock())
    c.connect()
    with pytest.raises(
        CommandError, match="no fresh feedback from 'em_fused' \\(none received yet\\)"
    ):
        c.command("set_reference", {"waveform": "constant", "offset_deg": 5})
    assert c.controller.state.value == "idle"
    c.close()


def test_reference_beyond_the_bend_limit_is_refused(core: BenchCore) -> None:
    with pytest.raises(CommandError, match="beyond this bench's bend limit of 25 deg") as err:
        core.command("set_reference", {"waveform": "sine", "amplitude_deg": 20, "offset_deg": 10})
    assert err.value.status == 422
    assert core.controller.state.value == "idle"


def test_real_time_emulators_refuse_a_simulated_clock() -> None:
    with pytest.raises(DevicesInitError, match="cannot follow a simulated clock"):
        BenchCore(load_bench(SIM), SimClock())


def test_the_tendon_drives_exchange_pdos_every_period(core: BenchCore) -> None:
    link = core.devices["motor_pos"].device.link
    assert link is core.devices["motor_neg"].device.link  # one bus, one SYNC for both
    ticks, syncs, received = core.loop.timing.ticks, link.syncs_sent, link.frames_received
    core.command("set_reference", {"waveform": "sine", "amplitude_deg": 5, "period_s": 2})
    core.run_for(1.0)
    periods = core.loop.timing.ticks - ticks
    assert periods in (500, 501)  # run_for includes the tick at its end time
    assert link.syncs_sent - syncs == periods
    # TPDO1 and TPDO2 from each of the two drives, every period (plus their heartbeats)
    assert link.frames_received - received >= 4 * periods
    for name in ("motor_pos", "motor_neg"):
        assert core.devices[name].device.transport == "pdo"
