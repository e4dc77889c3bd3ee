"""The ultrasound capture driver: from video files written here, and end to end from the
emulator's MJPEG stream on loopback, both through the real ``cv2.VideoCapture``."""

from __future__ import annotations

import contextlib
import math
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt
import pytest

from backend.config import NotchedNeedleConfig, TwinConfig, load_needle
from backend.models.notched_needle import NotchedNeedle
from backend.twin import Twin
from hardware.clock import WallClock
from hardware.errors import DeviceInitError, DeviceIOError
from hardware.protocols import Emulator, FrameSource
from hardware.registry import DeviceContext, builtin_registry
from hardware.samples import FrameSample, Sample
from hardware.ultrasound.capture import UltrasoundCapture, classify_source
from hardware.ultrasound.emulator import UltrasoundEmulator
from hardware.ultrasound.params import UltrasoundCaptureParams, UltrasoundEmulatorParams
from hardware.ultrasound.render import BModeRenderer
from tests.conftest import ROOT


def fs1() -> NotchedNeedle:
    config = load_needle(ROOT / "configs/needles/fs1.yaml")
    assert isinstance(config, NotchedNeedleConfig)
    return config.design()


FS1 = fs1()
CLOCK = WallClock()
W, H = 160, 120


def write_video(path: Path, frames: list[npt.NDArray[np.uint8]], fps: float = 30.0) -> Path:
    """Lossless (FFV1) so that a repeat stays an exact repeat and a near one stays near."""
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"FFV1"), fps, (W, H), False)
    assert writer.isOpened(), "this OpenCV cannot write FFV1"
    for f in frames:
        writer.write(f)
    writer.release()
    return path


def noise_frame(seed: int) -> npt.NDArray[np.uint8]:
    return np.random.default_rng(seed).integers(0, 256, (H, W), dtype=np.uint8)


def capture(source: object, **kw: object) -> UltrasoundCapture:
    params = UltrasoundCaptureParams.model_validate({"source": source, **kw})
    return UltrasoundCapture("us", params, DeviceContext(clock=CLOCK))


def read_all(cap: UltrasoundCapture, timeout_s: float = 10.0) -> tuple[list[FrameSample], str]:
    """Drain until the driver reports an error; the frames before it and its message."""
    frames: list[FrameSample] = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            frames += cap.drain()
        except DeviceIOError as exc:
            return frames, str(exc)
        time.sleep(0.01)
    pytest.fail(f"no error within {timeout_s} s; {len(frames)} frames, {cap.stats()}")


def collect(cap: UltrasoundCapture, seconds: float, enough: int | None = None) -> list[FrameSample]:
    """The frames drained for ``seconds``, or until there are ``enough``."""
    frames: list[FrameSample] = []
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline and (enough is None or len(frames) < enough):
        frames += cap.drain()
        time.sleep(0.02)
    return frames


@contextlib.contextmanager
def opened(cap: UltrasoundCapture) -> Iterator[UltrasoundCapture]:
    cap.connect()
    try:
        yield cap
    finally:
        cap.close()


def test_source_kinds() -> None:
    assert classify_source(0) == ("device", 0)
    assert classify_source("2") == ("device", 2)
    assert classify_source("/dev/video1") == ("device", "/dev/video1")
    assert classify_source("http://127.0.0.1:8080/x.mjpg") == (
        "stream",
        "http://127.0.0.1:8080/x.mjpg",
    )
    assert classify_source("session/us.avi") == ("file", "session/us.avi")
    reg = builtin_registry()
    assert reg.get("ultrasound").isolate
    assert reg.emulator("ultrasound-emulator").wall_clock_only


def test_file_repeats_are_dropped_and_counted(tmp_path: Path) -> None:
    repeats = [1, 3, 1, 2, 4, 1]  # how often the display showed each B-mode frame
    originals = [noise_frame(i) for i in range(len(repeats))]
    shown = [f for f, n in zip(originals, repeats, strict=True) for _ in range(n)]
    path = write_video(tmp_path / "us.avi", shown)
    with opened(capture(str(path), playback="asap")) as cap:
        assert isinstance(cap, FrameSource)
        frames, error = read_all(cap)
        stats = cap.stats()
    assert "ended after 12 frames" in error
    assert "us.avi" in error
    assert stats.frames_read == 12
    assert stats.duplicates_dropped == 12 - len(originals)
    assert stats.frames_kept == len(originals)
    assert [f.seq for f in frames] == list(range(len(originals)))
    for f, orig in zip(frames, originals, strict=True):
        assert f.image.shape == (H, W)
        assert np.array_equal(f.image, orig)  # lossless: the frames themselves
    # device time: each kept frame's own time stamp in the file (30 fps), increasing
    first_shown = np.cumsum([0, *repeats[:-1]])
    assert [f.device_time_s for f in frames] == pytest.approx(list(first_shown / 30.0), abs=2e-3)
    hosts = [f.host_time_s for f in frames]
    assert hosts == sorted(hosts)
    assert cap.ended
    assert cap.drain() == []  # the end is reported once


def test_near_repeats_within_the_threshold(tmp_path: Path) -> None:
    base = noise_frame(7)
    grabbed = base.copy()
    grabbed[::7, ::3] ^= 1  # a repeat through an analogue grabber: +/-1 grey here and there
    # near-identical (mean difference ~0.05 grey) but not equal
    path = write_video(tmp_path / "near.avi", [base, grabbed, noise_frame(8)])
    with opened(capture(str(path), playback="asap", duplicate_decimation=1)) as cap:
        frames, _ = read_all(cap)
    assert len(frames) == 2
    assert cap.stats().duplicates_dropped == 1
    strict = capture(str(path), playback="asap", duplicate_threshold=0.0, duplicate_decimation=1)
    with opened(strict):
        frames, _ = read_all(strict)
    assert len(frames) == 3  # only exact repeats dropped
    keep_all = capture(str(path), playback="asap", drop_duplicates=False)
    with opened(keep_all):
        frames, _ = read_all(keep_all)
    assert len(frames) == 3


def test_a_looping_file_keeps_seq_and_time_running(tmp_path: Path) -> None:
    path = write_video(tmp_path / "loop.avi", [noise_frame(i) for i in range(4)])
    with opened(capture(str(path), playback="asap", loop=True, queue_size=8)) as cap:
        frames: list[FrameSample] = []
        deadline = time.monotonic() + 10.0
        while len(frames) < 14 and time.monotonic() < deadline:
            frames += cap.drain()
            time.sleep(0.01)
        assert cap.stats().loops >= 3
    assert [f.seq for f in frames[:14]] == list(range(14))
    times = [f.device_time_s for f in frames[:14]]
    assert all(t is not None for t in times)
    assert np.all(np.diff(np.array(times, float)) > 0.02)  # on past the file's end
    assert times[4] == pytest.approx(4 / 30.0, abs=2e-3)  # the second pass follows the first
    assert cap.stats().overflows == 0  # a file waits for the bench


def test_realtime_playback_follows_the_file_clock(tmp_path: Path) -> None:
    path = write_video(tmp_path / "rt.avi", [noise_frame(i) for i in range(12)], fps=30.0)
    with opened(capture(str(path))) as cap:
        frames, _ = read_all(cap)
    assert len(frames) == 12
    span = frames[-1].host_time_s - frames[0].host_time_s
    assert span == pytest.approx(11 / 30.0, abs=0.08)


def test_missing_unreadable_and_wrong_size_sources(tmp_path: Path) -> None:
    with pytest.raises(DeviceInitError, match=r"nope\.avi.*does not exist"):
        capture(str(tmp_path / "nope.avi")).connect()
    junk = tmp_path / "junk.avi"
    junk.write_bytes(np.random.default_rng(1).bytes(5000))
    with pytest.raises(DeviceInitError, match="cannot open video file"):
        capture(str(junk)).connect()
    path = write_video(tmp_path / "small.avi", [noise_frame(i) for i in range(3)])
    with opened(capture(str(path), playback="asap", expected_size_px=(640, 480))) as cap:
        frames, error = read_all(cap)
        errors = [error]
        if "has no readable frames" not in error:  # drained between the two reports
            more, later = read_all(cap)
            frames += more
            errors.append(later)
        stats = cap.stats()
    assert frames == []
    assert stats.malformed_frames == 3
    assert "160 x 120 px where 640 x 480 px were expected" in " ".join(errors)
    assert "has no readable frames" in errors[-1]


def test_nothing_serving_there_is_a_clear_connect_error() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(DeviceInitError, match=f"cannot open stream 'http://127.0.0.1:{port}/"):
        capture(f"http://127.0.0.1:{port}/stream.mjpg", open_timeout_s=1.0).connect()


# -- end to end through the emulator ---------------------------------------------------------
@pytest.fixture
def world() -> Twin:
    twin = Twin(TwinConfig(seed=3, medium="water"), FS1, CLOCK)
    twin.bending.theta = math.radians(6.0)
    return twin


def emulator(world: Twin, **kw: object) -> UltrasoundEmulator:
    params = UltrasoundEmulatorParams.model_validate({"latency_s": 0.0, **kw})
    return UltrasoundEmulator("us_emu", params, DeviceContext(clock=CLOCK, world=world))


@contextlib.contextmanager
def running(emu: UltrasoundEmulator) -> Iterator[dict[str, object]]:
    overrides = emu.start()
    try:
        yield overrides
    finally:
        emu.stop()


def test_emulator_stream_end_to_end(world: Twin) -> None:
    emu = emulator(world)
    assert isinstance(emu, Emulator)
    with running(emu) as overrides:
        assert str(overrides["source"]).startswith("http://127.0.0.1:")
        with opened(capture(**overrides)) as cap:
            collect(cap, 0.3)  # settle
            before = cap.stats()
            t0 = time.monotonic()
            frames = collect(cap, 1.5)
            elapsed = time.monotonic() - t0
            after = cap.stats()
            truth = emu.renderer.section(world, None)
            renders = [emu.renderer.render_section(truth, k) for k in range(8)]
    read_fps = (after.frames_read - before.frames_read) / elapsed
    kept_fps = len(frames) / elapsed
    dropped = after.duplicates_dropped - before.duplicates_dropped
    assert 25.0 < read_fps < 33.0  # the display, grabbed at 30 fps
    assert 16.0 < kept_fps < 23.0  # 20 B-mode frames a second
    assert dropped == pytest.approx(read_fps * elapsed / 3, abs=4)  # every third is a repeat
    assert after.malformed_frames == after.read_failures == 0
    seqs = [f.seq for f in frames]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))
    hosts = np.array([f.host_time_s for f in frames])
    assert np.all(np.diff(hosts) > 0)  # received in order (the rate is checked above, kept_fps)
    assert all(f.device_time_s is None for f in frames)  # FFmpeg's stream times are made up
    # the content is the renderer's frame of the same world (up to JPEG), one of its bank
    assert truth is not None
    x, y, w, h = emu.renderer.layout.image_rect_px
    img = frames[-1].image.astype(np.int16)
    diffs = [np.abs(img - r.astype(np.int16))[y : y + h, x : x + w].mean() for r in renders]
    assert min(diffs) < 2.5
    assert sorted(diffs)[1] > min(diffs) + 3  # and not any of them: that one
    col, row = (round(v) for v in truth.centre_px)
    assert frames[-1].image[row - 9, col] > 200  # the ring where the truth says


def test_frozen_display_gives_only_repeats(world: Twin) -> None:
    emu = emulator(world)
    with running(emu) as overrides, opened(capture(**overrides)) as cap:
        collect(cap, 0.3)
        emu.frozen = True
        collect(cap, 0.2)
        kept = cap.stats().frames_kept
        collect(cap, 0.6)
        stats = cap.stats()
    assert stats.frames_kept - kept <= 1  # the clock may tick once: a near repeat, or not
    assert stats.duplicates_dropped > 15


def test_reconnects_after_the_emulator_restarts(world: Twin) -> None:
    first = emulator(world)
    overrides = first.start()
    cap = capture(**overrides, reconnect_backoff_s=0.05, max_backoff_s=0.2)
    try:
        cap.connect()
        assert collect(cap, 0.3)
        port = int(str(overrides["source"]).split(":")[2].split("/")[0])
        first.stop()
        t0 = time.monotonic()
        _, error = read_all(cap, timeout_s=5.0)  # the first emulator is gone
        assert time.monotonic() - t0 < 3.0
        assert "lost" in error
        assert not cap.connected
        with running(emulator(world, port=port)):
            frames: list[FrameSample] = []
            deadline = time.monotonic() + 5.0
            while len(frames) < 5 and time.monotonic() < deadline:
                with contextlib.suppress(DeviceIOError):  # failed attempts while it was away
                    frames += cap.drain()
                time.sleep(0.02)
            assert len(frames) >= 5
            assert cap.connected
            stats = cap.stats()
        assert stats.reconnects >= 1
        seqs = [f.seq for f in frames]
        assert seqs == sorted(seqs)
    finally:
        cap.close()
        first.stop()


def test_garbage_parts_are_skipped(world: Twin) -> None:
    emu = emulator(world)
    with running(emu) as overrides, opened(capture(**overrides)) as cap:
        collect(cap, 0.3)
        emu.inject("garbage")
        frames = collect(cap, 5.0, enough=8)  # no error: one bad part is not a lost source
        stats = cap.stats()
        assert cap.connected
    assert stats.read_failures == 1
    assert stats.reconnects == 0
    assert len(frames) >= 8


def test_a_grabber_in_another_mode_is_reported(world: Twin) -> None:
    emu = emulator(world, width_px=320, height_px=240)
    with running(emu) as overrides:
        overrides["expected_size_px"] = (640, 480)
        with opened(capture(**overrides)) as cap:
            frames, error = read_all(cap, timeout_s=3.0)
            more = collect(cap, 0.3)
            stats = cap.stats()
    assert frames == more == []
    assert "320 x 240 px where 640 x 480 px were expected" in error
    assert "3 in a row" in error
    assert stats.malformed_frames >= 9
    assert stats.frames_kept == 0


def test_a_silent_source_never_blocks_drain(world: Twin) -> None:
    emu = emulator(world)
    with running(emu) as overrides:
        cap = capture(**overrides, read_timeout_s=0.5, reconnect_backoff_s=0.05)
        with opened(cap):
            collect(cap, 0.3)
            emu.stall(2.0)
            worst = 0.0
            error = None
            deadline = time.monotonic() + 4.0
            while error is None and time.monotonic() < deadline:
                t = time.perf_counter()
                try:
                    cap.drain()
                except DeviceIOError as exc:
                    error = str(exc)
                worst = max(worst, time.perf_counter() - t)
                time.sleep(0.01)
            assert error is not None
            assert "lost" in error
            assert worst < 0.05  # the reader blocks for 0.5 s, drain() does not
            deadline = time.monotonic() + 5.0
            frames: list[FrameSample] = []
            while not frames and time.monotonic() < deadline:
                with contextlib.suppress(DeviceIOError):
                    frames += cap.drain()
                time.sleep(0.02)
            assert frames  # and the stream came back
    assert not [t for t in threading.enumerate() if t.name.startswith(("ultrasound", "us-emu"))]


def test_isolated_emulator_and_driver_as_the_served_bench_runs_them() -> None:
    """The emulator in its own process reading the twin through the relay, the driver in a
    device host process: frames cross two process boundaries and keep their truth."""
    from backend.core.device_host import IsolatedDevice
    from backend.core.emulator_host import IsolatedEmulator
    from backend.twin.relay import TwinRelay

    needle = load_needle(ROOT / "configs/needles/fs1.yaml")
    assert isinstance(needle, NotchedNeedleConfig)
    config = TwinConfig(seed=3, medium="water")
    twin = Twin(config, needle.design(), CLOCK)
    twin.bending.theta = math.radians(-9.0)
    relay = TwinRelay(twin)
    emu_params = UltrasoundEmulatorParams(latency_s=0.0)
    emu = IsolatedEmulator(
        "ultrasound-emulator",
        "us",
        emu_params.model_dump_json(),
        relay.name,
        relay.records,
        config,
        needle,
    )
    try:
        overrides = emu.start()
        params = UltrasoundCaptureParams.model_validate(overrides)
        dev = IsolatedDevice("ultrasound", "us", params.model_dump_json())
        dev.connect()
        try:
            samples: list[Sample] = []
            deadline = time.monotonic() + 10.0
            while len(samples) < 10 and time.monotonic() < deadline:
                samples += dev.drain()
                time.sleep(0.02)
        finally:
            dev.close()
    finally:
        emu.stop()
        relay.close()
    frames = [f for f in samples if isinstance(f, FrameSample)]
    assert len(frames) == len(samples) >= 10
    assert all(f.image.shape == (480, 640) for f in frames)
    seqs = [f.seq for f in frames]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))
    local = BModeRenderer(emu_params, twin.medium, twin.rng("us"))
    truth = local.section(twin, None)
    assert truth is not None
    assert truth.centre_px[0] < 320.0  # bent toward -x
    col, row = (round(v) for v in truth.centre_px)
    assert frames[-1].image[row - 9, col] > 200  # the remote world's needle is the twin's
