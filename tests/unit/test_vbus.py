"""The copy-free virtual CAN bus delivers what python-can's own would."""

from __future__ import annotations

import can
import pytest

from hardware.epos4.vbus import CopyFreeVirtualBus


@pytest.mark.parametrize("stock_receiver", [True, False])
def test_frames_reach_every_other_receiver_unchanged(stock_receiver: bool) -> None:
    sender = CopyFreeVirtualBus(channel="vbus-test")
    receiver = (
        can.Bus(interface="virtual", channel="vbus-test")
        if stock_receiver
        else CopyFreeVirtualBus(channel="vbus-test")
    )
    other = can.Bus(interface="virtual", channel="another")
    try:
        sent = [
            can.Message(arbitration_id=0x201, data=b"\x01\x02\x03\x04", is_extended_id=False),
            can.Message(arbitration_id=0x80, data=b"", is_extended_id=False),  # SYNC
            can.Message(arbitration_id=0x1ABCDE, data=b"\xff" * 8, is_extended_id=True),
        ]
        for m in sent:
            sender.send(m)
        got = [receiver.recv(1.0) for _ in sent]
        assert all(g is not None for g in got)
        for m, g in zip(sent, got, strict=True):
            assert g is not None
            assert (g.arbitration_id, g.is_extended_id, g.dlc, bytes(g.data)) == (
                m.arbitration_id,
                m.is_extended_id,
                m.dlc,
                bytes(m.data),
            )
            assert g.is_rx
            assert g is not m  # a copy: the sender may reuse its message
        assert sender.recv(0.0) is None  # not its own frames
        assert other.recv(0.0) is None  # nor another channel's
        receiver.send(can.Message(arbitration_id=0x181, data=b"\x07", is_extended_id=False))
        back = sender.recv(1.0)
        assert back is not None
        assert back.arbitration_id == 0x181
    finally:
        for bus in (sender, receiver, other):
            bus.shutdown()
