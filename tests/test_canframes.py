"""The jitted SocketCAN frame parser (estimator/kernels/canframes.py) against python-can's dissect_can_frame."""
from __future__ import annotations

import socket
import struct

import can
import numpy as np
import pytest
from can.interfaces.socketcan.socketcan import build_can_frame, dissect_can_frame

from estimator.bus import RxBatch
from estimator import ingest
from estimator.kernels import canframes

CMSG = struct.Struct("@QiI")  # struct cmsghdr on 64-bit Linux: size_t cmsg_len, int cmsg_level, int cmsg_type


def _put(batch: RxBatch, k: int, raw: bytes, stamp: tuple[int, int] | None = None, drops: int | None = None):
    """Slot k as recvmmsg(2) leaves it: the read's bytes, its size in msg_len, its ancillary data."""
    batch.frames[k, :len(raw)] = np.frombuffer(raw, dtype=np.uint8)
    batch.header_words[k, batch.size_column] = len(raw)
    control = b""
    if stamp is not None:
        control += CMSG.pack(socket.CMSG_LEN(16), socket.SOL_SOCKET, canframes.SCM_TIMESTAMPNS)
        control += struct.pack("@qq", *stamp)
    if drops is not None:
        control += CMSG.pack(socket.CMSG_LEN(4), socket.SOL_SOCKET, canframes.SO_RXQ_OVFL)
        control += struct.pack("@I", drops).ljust(8, b"\0")
    batch.control[k, :len(control)] = np.frombuffer(control, dtype=np.uint8)
    batch.header_longs[k, batch.control_length_column] = len(control)


def _expected(raw: bytes) -> tuple[int, int, int, bytes]:
    """(id, dlc [byte], flags, 8 data bytes) as the python-can path queued a frame: dissect_can_frame, the ID
    without its flag bits, the payload's length as the DLC, FD for any read that is not a classic frame."""
    can_id, _length, _fd_flags, payload = dissect_can_frame(raw)
    extended = bool(can_id & socket.CAN_EFF_FLAG)
    flags = ((ingest.EXTENDED if extended else 0) | (ingest.FD if len(raw) != canframes.CAN_MTU else 0)
             | (ingest.ERROR if can_id & socket.CAN_ERR_FLAG else 0)
             | (ingest.REMOTE if can_id & socket.CAN_RTR_FLAG else 0))
    return (can_id & (socket.CAN_EFF_MASK if extended else socket.CAN_SFF_MASK), len(payload), flags,
            bytes(payload[:8]).ljust(8, b"\0"))


FRAMES = {
    "classic": build_can_frame(can.Message(arbitration_id=0x123, data=bytes(range(1, 9)), is_extended_id=False)),
    "short classic": build_can_frame(can.Message(arbitration_id=0x7FF, data=b"\xaa\xbb\xcc", is_extended_id=False)),
    "extended": build_can_frame(can.Message(arbitration_id=0x1ABCDE12, data=b"\x01\x02", is_extended_id=True)),
    "remote": build_can_frame(can.Message(arbitration_id=0x140, is_remote_frame=True, dlc=8, is_extended_id=False)),
    "error bus-off": build_can_frame(can.Message(arbitration_id=0x040, is_error_frame=True, data=bytes(8))),
    "fd": build_can_frame(can.Message(arbitration_id=0x150, data=bytes(range(20)), is_fd=True,
                                      is_extended_id=False)),
    "fd extended": build_can_frame(can.Message(arbitration_id=0x1FFFFFFF, data=bytes(range(64)), is_fd=True,
                                               is_extended_id=True)),
    "len field 12 in a classic read": struct.pack("=IB3x", 0x100, 12) + bytes(range(8)),
    "wrong size (40 bytes)": struct.pack("=IB3x", 0x101, 8) + bytes(range(32)),
    "header only": struct.pack("=IB3x", 0x102, 0),
}


def test_flag_bits_are_the_frame_queues():
    assert (canframes.FLAG_EXTENDED, canframes.FLAG_FD, canframes.FLAG_ERROR, canframes.FLAG_REMOTE) == (
        ingest.EXTENDED, ingest.FD, ingest.ERROR, ingest.REMOTE)


def test_parser_agrees_with_python_cans_dissect_can_frame():
    batch = RxBatch(16)
    names = list(FRAMES)
    for k, name in enumerate(names):
        _put(batch, k, FRAMES[name])
    _put(batch, len(names), b"\x01\x02\x03")  # shorter than the header: nothing to read, skipped
    written, drops = batch.parse(len(names) + 1, 100.0, 0.0, 0.0)
    assert (written, drops) == (len(names), -1)
    for k, name in enumerate(names):
        got = (int(batch.ids[k]), int(batch.dlcs[k]), int(batch.flags[k]), batch.data[k].tobytes())
        assert got == _expected(FRAMES[name]), name
        assert batch.t[k] == 100.0  # no timestamp: stamped at the drain


def test_kernel_timestamps_move_onto_the_link_clock_clamped_and_drops_are_read():
    batch = RxBatch(4)
    raw = FRAMES["classic"]
    _put(batch, 0, raw, stamp=(1_700_000_000, 250_000_000), drops=7)
    _put(batch, 1, raw, stamp=(1_700_000_000, 500_000_000))
    _put(batch, 2, raw, stamp=(1_699_999_000, 0), drops=9)  # a wall-clock step: clamped to the oldest
    _put(batch, 3, raw, stamp=(1_700_001_000, 0))  # clamped to now
    offset = 10.0 - 1_700_000_000.0  # wall clock 1_700_000_000 s is 10 s on the link's clock
    written, drops = batch.parse(4, 11.0, offset, 9.0)
    assert written == 4 and drops == 9
    assert batch.t[:4] == pytest.approx([10.25, 10.5, 9.0, 11.0], abs=1e-6)
    # the kernel overwrote msg_controllen with what it used: reset to the buffer's size for the next call
    assert set(batch.header_longs[:4, batch.control_length_column]) == {batch.control.shape[1]}
