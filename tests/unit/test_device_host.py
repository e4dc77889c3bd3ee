"""The device host's pipe holds a whole frame, so the core never waits inside a receive."""

from __future__ import annotations

import multiprocessing as mp
import threading

import numpy as np

from backend.core.device_host import widen_buffers
from hardware.samples import FrameSample, Quality


def test_a_whole_frame_fits_in_the_widened_pipe_with_nobody_reading() -> None:
    here, there = mp.get_context("spawn").Pipe(duplex=True)
    try:
        widen_buffers(here)
        widen_buffers(there)
        image = np.zeros((480, 640), np.uint8)  # 300 kB: more than a default socket buffer
        frame = FrameSample(
            seq=1, host_time_s=0.0, device_time_s=None, quality=Quality.OK, image=image
        )
        sent = threading.Event()

        def send() -> None:
            for _ in range(3):
                there.send(frame)
            sent.set()

        sender = threading.Thread(target=send, daemon=True)
        sender.start()
        # three frames are written in full before the other end reads a byte
        assert sent.wait(2.0)
        got = [here.recv() for _ in range(3)]
        assert all(isinstance(g, FrameSample) and g.image.shape == (480, 640) for g in got)
        assert not got[0].image.flags.writeable
    finally:
        here.close()
        there.close()
