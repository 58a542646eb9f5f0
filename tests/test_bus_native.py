"""The native SocketCAN link on this host, which has no AF_CAN: everything but the AF_CAN socket itself.

``LoopbackSocketCan`` stands in for one SocketCAN interface: UDP datagrams on loopback carry the 16/72-byte
``struct can_frame``/``canfd_frame`` between the car's socket and the link's (recvmmsg, SO_TIMESTAMPNS and
SO_RXQ_OVFL are the same socket-layer code), and the car applies the kernel filters' rule (the link's IDs,
standard only, any RTR bit; every error frame). ``NativeLinkCar`` is loopkit's VirtualCar on that link: the
fault catalogue (tests/test_faults.py) and the daemon's link tests run on both links. The AF_CAN socket, its
kernel filters and a real interface going down or away are checked in the vcan VM
(tests/vcan/test_native_link.py).
"""
from __future__ import annotations

import errno
import socket
import time

import can
import pytest
from can.interfaces.socketcan.socketcan import build_can_frame, dissect_can_frame

from estimator.bus import CanLink
from estimator.codec import load_codec
from framekit import OUTPUT_ID, InputFrames, cornering_values
from loopkit import VirtualCar

CODEC = load_codec()


class LoopbackSocketCan:
    """One stand-in SocketCAN interface (see the module docstring). The car's side is python-can's bus API
    (send, recv, shutdown) as VirtualCar uses it; ``open_socket`` is the link's opener."""

    def __init__(self, receive_buffer: int | None = None):
        self._car = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._car.bind(("127.0.0.1", 0))
        self._car.setblocking(False)
        self._receive_buffer = receive_buffer
        self._link_address = None
        self._passed: frozenset[int] = frozenset()
        self.link_socket: socket.socket | None = None

    def open_socket(self, channel: str, can_ids) -> socket.socket:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        if self._receive_buffer is not None:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, self._receive_buffer)
        sock.bind(("127.0.0.1", 0))
        sock.connect(self._car.getsockname())
        self._link_address, self._passed, self.link_socket = sock.getsockname(), frozenset(can_ids), sock
        return sock

    def passes(self, message: can.Message) -> bool:
        """The kernel filters: error frames (CAN_RAW_ERR_FILTER), else a standard ID the link asked for."""
        return message.is_error_frame or (not message.is_extended_id and message.arbitration_id in self._passed)

    def send(self, message: can.Message) -> None:
        if self._link_address is not None and self.passes(message):
            self._car.sendto(build_can_frame(message), self._link_address)

    def recv(self, timeout: float = 0.0) -> can.Message | None:
        try:
            raw = self._car.recv(72)
        except BlockingIOError:
            return None
        can_id, length, _flags, payload = dissect_can_frame(raw)
        return can.Message(timestamp=time.time(), arbitration_id=can_id & socket.CAN_SFF_MASK, dlc=length,
                           data=payload, is_extended_id=False)

    def shutdown(self) -> None:
        self._car.close()


class NativeLinkCar(VirtualCar):
    """loopkit's VirtualCar with the daemon on the native link over a LoopbackSocketCan, built as `estimator run`
    builds it: the input IDs and the EST_* IDs (monitor_ids) pass the filters."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.car.shutdown()
        self.link.close()
        self.car = LoopbackSocketCan()
        self.link = self.daemon.link = CanLink("socketcan", "loopback", CODEC.input_ids, monitor_ids=CODEC.output_ids,
                                               clock=self.clock, open_socket=self.car.open_socket)
        self.link.open(required=True)


def vanish(car: VirtualCar) -> None:
    """The interface goes away under the open socket or bus: receive and send now fail."""
    if car.link.native:
        car.car.link_socket.close()
    else:
        car.link._bus.shutdown()


def _frames(sink_batches):
    return [(float(t[k]), int(ids[k]), int(dlcs[k]), int(flags[k]), data[k].tobytes())
            for t, ids, dlcs, flags, data, n in sink_batches for k in range(n)]


def _collect(batches):
    def sink(t, ids, dlcs, flags, data, n):
        batches.append((t.copy(), ids.copy(), dlcs.copy(), flags.copy(), data.copy(), n))
    return sink


@pytest.fixture
def native():
    """native(input_ids, receive_buffer=None, **link_kwargs) -> (loop, open link); both closed afterwards."""
    opened = []

    def open_link(input_ids, receive_buffer=None, **kwargs):
        loop = LoopbackSocketCan(receive_buffer)
        link = CanLink("socketcan", "loopback", input_ids, open_socket=loop.open_socket, **kwargs)
        assert link.native and link.open(required=True)
        opened.append((loop, link))
        return loop, link
    yield open_link
    for loop, link in opened:
        link.close()
        loop.shutdown()


def test_native_link_drains_batches_with_kernel_stamps_and_monitored_ids(native):
    loop, link = native([0x100, 0x101], receive_buffer=1 << 20, monitor_ids=[0x300])  # room for the burst
    assert link.passed_ids == (0x100, 0x101, 0x300)
    before = time.time()
    for k in range(600):  # more than one recvmmsg batch
        loop.send(can.Message(arbitration_id=(0x100, 0x101, 0x300, 0x555)[k % 4], data=bytes([k % 256] * 8),
                              is_extended_id=False))
    after = time.time()
    batches = []
    assert link.drain_frames(_collect(batches), 4096) == 450  # 0x555: not passed by the (stand-in) kernel
    assert [n for *_, n in batches] == [256, 194]
    frames = _frames(batches)
    assert [f[1] for f in frames[:4]] == [0x100, 0x101, 0x300, 0x100]
    assert all(f[2] == 8 and f[3] == 0 for f in frames)
    assert frames[1][4] == bytes([1] * 8)
    offset = time.monotonic() - time.time()  # the link's clock is the monotonic one
    assert all(before + offset - 2e-3 <= f[0] <= after + offset + 2e-3 for f in frames)
    assert link.drain_frames(_collect(batches), 4096) == 0  # nothing queued: no blocking


def test_native_drain_honours_its_limit(native):
    loop, link = native([0x100])
    for k in range(10):
        loop.send(can.Message(arbitration_id=0x100, data=bytes([k]), is_extended_id=False))
    batches = []
    assert link.drain_frames(_collect(batches), 4) == 4
    assert link.drain_frames(_collect(batches), 100) == 6
    assert [f[4][0] for f in _frames(batches)] == list(range(10)) and all(f[2] == 1 for f in _frames(batches))


def test_native_receive_counts_kernel_drops(native):
    """A receive queue too small for the burst: the drop count SO_RXQ_OVFL reports equals the frames that
    never arrived (the frames queued before the drops carry 0; one queued after them, the total)."""
    loop, link = native([0x100, 0x7FF], receive_buffer=4096)
    sent = 300
    for k in range(sent):
        loop.send(can.Message(arbitration_id=0x100, data=bytes(8), is_extended_id=False))
    batches = []
    got = link.drain_frames(_collect(batches), 4096)
    assert 0 < got < sent and link.rx_drops == 0
    loop.send(can.Message(arbitration_id=0x7FF, data=b"", is_extended_id=False))
    assert link.drain_frames(_collect(batches), 4096) == 1
    assert link.rx_drops == sent - got
    assert _frames(batches)[-1][1:3] == (0x7FF, 0)


def test_native_sends_in_one_batch_and_classifies_errors_by_errno(native):
    loop, link = native([0x100])
    frames = [(0x300 + k, bytes(range(k, k + 8))) for k in range(11)] + [(0x320, b"\x01\x02\x03")]
    assert link.send(frames)  # two sendmmsg calls: 8 + 4 frames
    assert link.send([(0x300, bytes(range(10, 18)))])
    got = [loop.recv() for _ in range(13)]
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == frames + [(0x300, bytes(range(10, 18)))]

    class FailingTx:  # the kernel refusing the batch with one errno
        def __init__(self, code):
            self.code = code

        def send(self, sock, frames):
            raise OSError(self.code, "injected")

    link._tx = FailingTx(errno.ENOBUFS)  # a full transmit queue: dropped, the link stays up
    assert not link.send([(0x300, bytes(8))])
    assert link.send_drops == 1 and link.faults == 0 and link.is_up
    link._tx = FailingTx(errno.ENETDOWN)  # the interface went down: a fault, reopened later
    assert not link.send([(0x300, bytes(8))])
    assert link.faults == 1 and not link.is_up
    assert link.down_reason == "send on socketcan:loopback failed: [Errno 100] injected"


def test_native_and_python_can_links_give_the_daemon_the_same_frames():
    """The same traffic through both links: identical EST_* payloads and statuses, cycle by cycle."""
    kit = InputFrames()
    traffic = [[can.Message(arbitration_id=fid, data=data, is_extended_id=False)
                for fid, data in kit.all(cornering_values(25.0, 40.0, k * 0.01))] for k in range(120)]
    for k in (40, 41):  # FD, error, extended and remote frames among them, and another sender's EST_STATUS
        traffic[k] += [can.Message(arbitration_id=0x140, data=bytes(8), is_fd=True, is_extended_id=False),
                       can.Message(arbitration_id=0x040, is_error_frame=True, data=bytes(8)),
                       can.Message(arbitration_id=0x140, data=bytes(8), is_extended_id=True),
                       can.Message(arbitration_id=0x140, is_remote_frame=True, dlc=8, is_extended_id=False),
                       can.Message(arbitration_id=OUTPUT_ID["EST_STATUS"], data=bytes(8), is_extended_id=False)]
    runs = []
    for kind in (VirtualCar, NativeLinkCar):
        car = kind(traffic=lambda cycle, t: traffic[cycle] if cycle < len(traffic) else [])
        runs.append(car.run(len(traffic)))
    assert [r.frames for r in runs[0]] == [r.frames for r in runs[1]]
    assert runs[0][-1].status == runs[1][-1].status
    assert runs[1][-1].status["fd_frames"] >= 1 and runs[1][-1].status["bus_off"] == 2
    assert runs[1][-1].status["foreign_output_frames"] == 2  # the monitored EST_* IDs pass both links' filters


def test_a_missing_interface_is_explained_as_before():
    def refuse(channel, can_ids):
        raise OSError(errno.ENODEV, "No such device")  # what bind() says for an interface that does not exist
    link = CanLink("socketcan", "nosuchcan9", CODEC.input_ids, open_socket=refuse)
    assert not link.open() and not link.is_up
    assert link.down_reason == ("cannot open CAN interface socketcan:nosuchcan9: no such network interface "
                                "(errno 19): check `ip link show nosuchcan9`")


@pytest.mark.parametrize("opener", ["socket", "setsockopt"])
def test_a_failing_open_closes_the_socket(opener):
    closed = []

    class Refusing(socket.socket):
        def setsockopt(self, *args):
            raise OSError(errno.ENOPROTOOPT, "Protocol not available")

        def close(self):
            closed.append(True)
            super().close()

    def open_socket(channel, can_ids):
        if opener == "socket":
            raise OSError(errno.EAFNOSUPPORT, "Address family not supported by protocol")
        return Refusing(socket.AF_INET, socket.SOCK_DGRAM)
    link = CanLink("socketcan", "can0", [0x100], open_socket=open_socket)
    assert not link.open() and not link.is_up
    assert closed == ([] if opener == "socket" else [True])
