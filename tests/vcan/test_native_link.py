"""The native SocketCAN link on a real vcan0: its AF_CAN socket, kernel filters, CAN FD and error frames,
kernel timestamps and drops, the interface going down or away, and frames drained per CPU-second against
python-can's socketcan bus (the figure the README quotes)."""
from __future__ import annotations

import socket
import struct
import subprocess
import time

import can
import numpy as np
import pytest
from can.interfaces.socketcan.socketcan import build_can_frame

from estimator.benchmarks import socketcan as socketcan_bench
from estimator.bus import CanLink, open_raw_can
from estimator.kernels.canframes import FLAG_ERROR, FLAG_FD, FLAG_REMOTE
from vcankit import ip_link
from vmkit import CHANNEL

pytestmark = pytest.mark.vcan


@pytest.fixture
def sender():
    sock = open_raw_can(CHANNEL, [])  # sends only (no filter passes anything to it)
    yield sock
    sock.close()


def _drain(link: CanLink, limit: int = 4096) -> list[tuple[float, int, int, int, bytes]]:
    frames = []

    def sink(t, ids, dlcs, flags, data, n):
        frames.extend((float(t[k]), int(ids[k]), int(dlcs[k]), int(flags[k]), data[k].tobytes()) for k in range(n))
    link.drain_frames(sink, limit)
    return frames


def _send(sock: socket.socket, message: can.Message) -> None:
    sock.send(build_can_frame(message))


def _wait_drain(link: CanLink, count: int, timeout: float = 5.0) -> list:
    frames, deadline = [], time.monotonic() + timeout
    while len(frames) < count and time.monotonic() < deadline:
        frames += _drain(link)
        time.sleep(0.01)
    return frames


def test_kernel_filters_pass_inputs_monitored_ids_errors_and_fd_frames(sender):
    link = CanLink("socketcan", CHANNEL, [0x100, 0x101], monitor_ids=[0x300])
    link.open(required=True)
    before = time.monotonic()
    for message in (can.Message(arbitration_id=0x100, data=b"\x01" * 8, is_extended_id=False),
                    can.Message(arbitration_id=0x555, data=b"\x02" * 8, is_extended_id=False),  # filtered out
                    can.Message(arbitration_id=0x100, data=b"\x03" * 8, is_extended_id=True),  # filtered out
                    can.Message(arbitration_id=0x300, data=b"\x04" * 8, is_extended_id=False),  # monitored
                    can.Message(arbitration_id=0x101, is_remote_frame=True, dlc=8, is_extended_id=False),
                    can.Message(arbitration_id=0x040, is_error_frame=True, data=bytes(8),  # bus-off
                                is_extended_id=False),  # as a controller reports it (no CAN_EFF_FLAG)
                    can.Message(arbitration_id=0x101, data=bytes(range(12)), is_fd=True, is_extended_id=False)):
        _send(sender, message)
    frames = _wait_drain(link, 5)
    after = time.monotonic()
    link.close()
    assert [(f[1], f[2], f[3]) for f in frames] == [
        (0x100, 8, 0), (0x300, 8, 0), (0x101, 8, FLAG_REMOTE), (0x040, 8, FLAG_ERROR), (0x101, 12, FLAG_FD)]
    assert frames[0][4] == b"\x01" * 8 and frames[-1][4] == bytes(range(8))
    assert all(before <= f[0] <= after for f in frames)  # the kernel's receive time, on the monotonic clock


def test_kernel_drops_are_counted(sender):
    def small_queue(channel, can_ids):
        sock = open_raw_can(channel, can_ids)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        return sock
    link = CanLink("socketcan", CHANNEL, [0x100, 0x7FF], open_socket=small_queue)
    link.open(required=True)
    sent = 300
    for _ in range(sent):
        _send(sender, can.Message(arbitration_id=0x100, data=bytes(8), is_extended_id=False))
    got = len(_drain(link))
    _send(sender, can.Message(arbitration_id=0x7FF, data=b"", is_extended_id=False))
    last = _wait_drain(link, 1)
    link.close()
    assert 0 < got < sent and link.rx_drops == sent - got
    assert [f[1:3] for f in last] == [(0x7FF, 0)]


def test_sends_reach_the_bus_as_classic_frames():
    listener = open_raw_can(CHANNEL, [0x300, 0x301])
    listener.settimeout(5.0)
    link = CanLink("socketcan", CHANNEL, [0x100])
    link.open(required=True)
    assert link.send([(0x300, bytes(range(8))), (0x301, bytes(range(8, 16)))])
    got = [listener.recv(72) for _ in range(2)]
    link.close()
    listener.close()
    assert [struct.unpack("=IB3x8s", raw) for raw in got] == [(0x300, 8, bytes(range(8))),
                                                              (0x301, 8, bytes(range(8, 16)))]


def test_interface_down_and_deleted_are_faults_and_the_link_comes_back(sender):
    link = CanLink("socketcan", CHANNEL, [0x100], backoff_min_s=0.01, backoff_max_s=0.05)
    link.open(required=True)
    try:
        ip_link("set", CHANNEL, "down")
        _drain(link)
        assert link.faults == 1 and not link.is_up
        assert link.down_reason == f"receive on socketcan:{CHANNEL} failed: Error receiving: Network is down " \
                                   "[Error Code 100]"
        ip_link("set", CHANNEL, "up")
        time.sleep(0.1)
        link.poll()
        assert link.is_up
        ip_link("delete", CHANNEL)
        _drain(link)
        assert link.faults == 2 and not link.is_up
        time.sleep(0.1)
        link.poll()  # the interface is still away: reopening fails with the same text as python-can's
        assert not link.is_up and link.down_reason == (
            f"cannot open CAN interface socketcan:{CHANNEL}: no such network interface (errno 19): "
            f"check `ip link show {CHANNEL}`")
    finally:
        if subprocess.run(["ip", "link", "show", CHANNEL], capture_output=True).returncode != 0:
            ip_link("add", "dev", CHANNEL, "type", "vcan")
        ip_link("set", "up", CHANNEL)
    time.sleep(0.2)
    link.poll()
    assert link.is_up
    fresh = open_raw_can(CHANNEL, [])
    _send(fresh, can.Message(arbitration_id=0x100, data=b"\x05" * 8, is_extended_id=False))
    frames = _wait_drain(link, 1)
    fresh.close()
    link.close()
    assert [f[1] for f in frames] == [0x100]


def test_frames_drained_per_cpu_second_native_against_python_can(record_property):
    figures = socketcan_bench.run(channel=CHANNEL)
    for name, value in figures.items():
        record_property(name, f"{value:.4g}")
    print(" ".join(f"{name}={value:.4g}" for name, value in figures.items()))
    assert figures["native_over_python_can"] >= 5.0, figures
    assert np.isfinite(list(figures.values())).all()
