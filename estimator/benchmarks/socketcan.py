"""Frames drained per CPU-second on a real SocketCAN interface: the native link against python-can's socketcan
bus, in the same run, on the same bursts. Needs AF_CAN and the interface up (the vcan VM runs it:
tests/vcan/test_native_link.py); not one of ``estimator bench``'s suites.

Every round sends one burst of input frames on the interface from a third socket; each receiver has its own
copy queued (an 8 MB receive buffer: none is dropped) and drains it while its process CPU time is measured:

- ``native``: ``CanLink.drain_frames`` (one recvmmsg per 256 frames, the jitted parse) into
  ``Estimator.queue_frames``, as the daemon drains;
- ``python_can``: python-can's ``SocketcanBus.recv(0.0)`` per frame into ``Estimator.handle_message``, as the
  daemon drained before the native link;
- ``recvmsg_into``: the batch-of-single-reads alternative, one ``recvmsg_into`` per frame into a slot of one
  preallocated buffer, without parsing (a lower bound of its cost, for the design choice).
"""
from __future__ import annotations

import socket
import struct
import time

SO_RCVBUFFORCE = 33  # asm-generic/socket.h: a receive buffer beyond rmem_max (root)
RECEIVE_BUFFER = 8 << 20  # [byte]
BURST = 2000  # frames per round (all queued before a drain)


def _queue_room(sock: socket.socket) -> None:
    sock.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, RECEIVE_BUFFER)


def _cpu(drain) -> tuple[int, float]:
    start = time.process_time()
    count = drain()
    return count, time.process_time() - start


class _Receivers:
    """The three receivers of one run on ``channel`` (each its own socket and its own copy of every burst), their
    drains, and the sender of the bursts."""

    def __init__(self, channel: str):
        import can

        from estimator import config
        from estimator.bus import CanLink, open_raw_can
        from estimator.codec import load_codec
        from estimator.core import QUEUE_CAPACITY, Estimator
        from estimator.kernels.canframes import CANFD_MTU

        codec = load_codec()
        ids = list(codec.input_ids)
        self.estimators = {name: Estimator(config.default(), codec) for name in ("native", "python_can")}
        self.capacity = QUEUE_CAPACITY

        def native_socket(name, can_ids):
            sock = open_raw_can(name, can_ids)
            _queue_room(sock)
            return sock
        self.link = CanLink("socketcan", channel, ids, open_socket=native_socket)
        self.link.open(required=True)
        self.bus = can.Bus(interface="socketcan", channel=channel, fd=True,
                           can_filters=[{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ids])
        _queue_room(self.bus.socket)
        self.plain = open_raw_can(channel, ids)
        _queue_room(self.plain)
        self.plain.setblocking(False)
        slots = bytearray(BURST * CANFD_MTU)
        self.views = [memoryview(slots)[k * CANFD_MTU:(k + 1) * CANFD_MTU] for k in range(BURST)]
        self.ancillary = socket.CMSG_SPACE(16) + socket.CMSG_SPACE(4)
        self.sender = open_raw_can(channel, [])
        self.burst = [struct.pack("=IB3x8s", ids[k % len(ids)], 8, bytes([k % 256] * 8)) for k in range(BURST)]

    def drains(self) -> tuple:
        """(name, drain) of each receiver, in the order a round runs them; a drain returns its frame count."""
        return (("native", self.drain_native), ("python_can", self.drain_python_can),
                ("recvmsg_into", self.drain_recvmsg_into))

    def drain_native(self) -> int:
        return self.link.drain_frames(self.estimators["native"].queue_frames, self.capacity)

    def drain_python_can(self) -> int:
        queue, count = self.estimators["python_can"].handle_message, 0
        while (message := self.bus.recv(0.0)) is not None:
            queue(message.timestamp, message)
            count += 1
        return count

    def drain_recvmsg_into(self) -> int:
        count = 0
        try:
            while count < BURST:
                self.plain.recvmsg_into([self.views[count]], self.ancillary, socket.MSG_DONTWAIT)
                count += 1
        except BlockingIOError:
            pass
        return count

    def send_burst(self) -> None:
        for raw in self.burst:
            self.sender.send(raw)

    def empty_queues(self) -> None:
        """Run each estimator's cycle once (not timed): it empties its frame queue."""
        for estimator in self.estimators.values():
            estimator.run_cycle(0.0)

    def close(self) -> None:
        self.link.close()
        self.bus.shutdown()
        self.plain.close()
        self.sender.close()


def run(quick: bool = False, channel: str = "vcan0") -> dict[str, float]:
    """Figures: ``<receiver>_frames_per_cpu_s`` [1/s] for native, python_can and recvmsg_into, and
    ``native_over_python_can`` [-]; ``frames`` is how many each drained (the same for all three)."""
    rounds = 2 if quick else 6
    receivers = _Receivers(channel)
    totals = {name: [0, 0.0] for name, _drain in receivers.drains()}
    try:
        for _ in range(rounds):
            receivers.send_burst()
            for name, drain in receivers.drains():
                count, cpu = _cpu(drain)
                totals[name][0] += count
                totals[name][1] += cpu
            receivers.empty_queues()
    finally:
        receivers.close()
    figures = {f"{name}_frames_per_cpu_s": count / cpu for name, (count, cpu) in totals.items()}
    figures["native_over_python_can"] = figures["native_frames_per_cpu_s"] / figures["python_can_frames_per_cpu_s"]
    figures["frames"] = float(totals["native"][0])
    if len({count for count, _ in totals.values()}) != 1:
        raise RuntimeError(f"the receivers drained different counts: {totals} (a receive queue overflowed?)")
    return figures
