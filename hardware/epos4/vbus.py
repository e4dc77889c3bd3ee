"""python-can's in-process virtual bus without its per-frame ``deepcopy``.

``VirtualBus.send`` deep-copies every frame for every receiver: on the simulated bench (two
drives, three frames each way every 2 ms period) that was about a tenth of a simulated tick.
A CAN frame is an id, flags and at most 8 data bytes: building each receiver's copy directly
gives the same frame for a fraction of the cost. Both sides of a virtual channel use it, the
driver's ``CanLink`` and the emulated drives' hub."""

from __future__ import annotations

import queue
import time

import can
from can.interfaces.virtual import VirtualBus


class CopyFreeVirtualBus(VirtualBus):
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """As ``VirtualBus.send``: every other receiver on the channel gets its own frame,
        stamped now, or ``CanOperationError`` when a receiver's queue stays full."""
        self._check_if_open()
        now = time.time()
        for receiver in self.channel:
            if receiver is self.queue:
                continue
            copy = can.Message(
                timestamp=now,
                arbitration_id=msg.arbitration_id,
                is_extended_id=msg.is_extended_id,
                is_remote_frame=msg.is_remote_frame,
                is_error_frame=msg.is_error_frame,
                dlc=msg.dlc,
                data=bytes(msg.data),
                channel=self.channel_id,
                is_rx=True,
            )
            try:
                receiver.put(copy, block=True, timeout=timeout)
            except queue.Full:
                raise can.CanOperationError("a receiver's queue is full") from None
