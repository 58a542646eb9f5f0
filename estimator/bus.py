"""The CAN link: python-can open with kernel filters, drain, send, and reconnect with backoff. Nothing numeric.

Only the input IDs of ``vehicle.dbc`` pass: on SocketCAN through kernel filters (CAN_RAW_FILTER), so unrelated
traffic never wakes the process; error frames arrive separately (python-can enables CAN_RAW_ERR_FILTER). On
other interfaces (the virtual test bus) the link applies the same rule itself: input IDs and error frames. When
the interface goes down (ENETDOWN) or away (ENODEV), every call keeps returning normally: the link reports the
fault once, closes the bus and reopens it with exponential backoff until the interface is back. On SocketCAN the
link reads the raw socket itself (MSG_DONTWAIT): each frame with its kernel receive timestamp and the socket's
drop count (SO_RXQ_OVFL), shown as ``rx_drops``.
"""
from __future__ import annotations

import errno
import logging
import math
import socket
import struct
import time
from collections.abc import Callable, Sequence

import can
from can.interfaces.socketcan.socketcan import build_can_frame, dissect_can_frame

from estimator.errors import BusError

log = logging.getLogger(__name__)

STANDARD_ID_MASK = 0x7FF
HEALTHY_S = 1.0  # [s] a link that failed sooner after opening keeps backing off (an interface that is down)
# send errors that mean "try again next cycle", not "the interface is gone": the transmit queue is full
TRANSIENT_SEND_ERRNOS = frozenset({errno.ENOBUFS, errno.EAGAIN, errno.EWOULDBLOCK})


SO_TIMESTAMPNS = 35  # asm-generic/socket.h (python-can enables it on every SocketCAN socket)
SO_RXQ_OVFL = 40  # asm-generic/socket.h: ancillary uint32, frames the kernel dropped on this socket so far
CANFD_MTU = 72  # sizeof(struct canfd_frame)
CAN_EFF_FLAG, CAN_RTR_FLAG, CAN_ERR_FLAG = 0x80000000, 0x40000000, 0x20000000
_ANCILLARY_SIZE = socket.CMSG_SPACE(16) + socket.CMSG_SPACE(4)  # struct timespec + uint32
_TIMESPEC = struct.Struct("@ll")
_DROPS = struct.Struct("@I")


def enable_drop_count(sock: socket.socket) -> bool:
    """SO_RXQ_OVFL: every received frame then carries the socket's cumulative drop count; False if refused."""
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_RXQ_OVFL, 1)
        return True
    except OSError as exc:
        log.warning("SO_RXQ_OVFL not available (%s): kernel receive-queue drops are not counted", exc)
        return False


def receive_frame(sock: socket.socket) -> tuple[can.Message | None, int | None]:
    """One frame from a raw CAN socket without blocking: (message or None, the kernel's drop count or None).

    The message's timestamp is the kernel's receive time (SO_TIMESTAMPNS, CLOCK_REALTIME like time.time());
    the drop count (SO_RXQ_OVFL) is cumulative since the socket was opened. This replaces python-can's recv on
    SocketCAN, whose parser accepts exactly one control message (the timestamp) and so cannot take both.
    """
    try:
        frame, ancillary, _flags, _address = sock.recvmsg(CANFD_MTU, _ANCILLARY_SIZE, socket.MSG_DONTWAIT)
    except (BlockingIOError, InterruptedError):
        return None, None
    except OSError as error:
        raise can.CanOperationError(f"Error receiving: {error.strerror}", error.errno) from error
    timestamp, drops = None, None
    for level, kind, data in ancillary:
        if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(data) >= _TIMESPEC.size:
            seconds, nanoseconds = _TIMESPEC.unpack_from(data)
            timestamp = seconds + nanoseconds * 1e-9
        elif level == socket.SOL_SOCKET and kind == SO_RXQ_OVFL and len(data) >= _DROPS.size:
            drops = _DROPS.unpack_from(data)[0]
    can_id, length, fd_flags, payload = dissect_can_frame(frame)
    extended = bool(can_id & CAN_EFF_FLAG)
    message = can.Message(timestamp=time.time() if timestamp is None else timestamp,
                          arbitration_id=can_id & (0x1FFFFFFF if extended else STANDARD_ID_MASK),
                          is_extended_id=extended, is_remote_frame=bool(can_id & CAN_RTR_FLAG),
                          is_error_frame=bool(can_id & CAN_ERR_FLAG), is_fd=len(frame) == CANFD_MTU,
                          dlc=length, data=payload, check=False)
    return message, drops


def error_errno(exc: BaseException) -> int | None:
    """The errno behind a send/receive error: OSError.errno, python-can's CanError.error_code, or the cause's."""
    while exc is not None:
        code = exc.errno if isinstance(exc, OSError) else getattr(exc, "error_code", None)
        if isinstance(code, int):
            return code
        exc = exc.__cause__
    return None


class CanLink:
    """One python-can bus that survives the interface going away.

    ``drain(sink)`` hands every queued message to ``sink(message)``; ``send(frames)`` writes
    (frame_id, data) pairs; ``faults`` counts interface faults (each reported once to the caller through
    ``take_new_faults``).
    """

    def __init__(self, interface: str, channel: str, input_ids: Sequence[int], *, bitrate: int | None = None,
                 backoff_min_s: float = 0.05, backoff_max_s: float = 2.0,
                 clock: Callable[[], float] = time.monotonic, wall_clock: Callable[[], float] | None = None):
        self.interface = interface
        self.channel = channel
        self.filters = [{"can_id": frame_id, "can_mask": STANDARD_ID_MASK, "extended": False}
                        for frame_id in input_ids]
        self._kernel_filters = interface == "socketcan"
        self._input_ids = frozenset(input_ids)
        self.bitrate = bitrate
        self._backoff_min = backoff_min_s
        self._backoff_max = backoff_max_s
        self._backoff = backoff_min_s
        self._clock = clock
        # the clock of the bus's receive timestamps (python-can: time.time, which runs at the monotonic clock's
        # rate); an injected (simulated) link clock without a matching wall clock stamps frames at the drain
        if wall_clock is None and clock is time.monotonic:
            wall_clock = time.time
        self._wall_clock = wall_clock
        self._bus: can.BusABC | None = None
        self._retry_at = 0.0
        self._opened_at = -math.inf
        self._drained_at = -math.inf
        self._messages: dict[int, can.Message] = {}
        self.faults = 0
        self._new_faults = 0
        self.send_drops = 0
        self.rx_drops = 0  # frames the kernel dropped from a full receive queue (SocketCAN, SO_RXQ_OVFL)
        self._rx_drops_base = 0
        self._raw: socket.socket | None = None
        self.down_reason: str | None = "not opened yet"  # why the bus is not open (None while it is)
        self._last_reason: str | None = None

    @property
    def is_up(self) -> bool:
        return self._bus is not None

    def open(self, *, required: bool = False) -> bool:
        """Open the bus; with required=True a failure raises BusError, else it is retried later."""
        kwargs = {"interface": self.interface, "channel": self.channel}
        if self._kernel_filters:
            kwargs["can_filters"] = self.filters
            kwargs["fd"] = True  # receive CAN FD frames too, so a wrong frame type is seen and counted
        elif self.bitrate and self.interface not in ("virtual",):
            kwargs["bitrate"] = self.bitrate
        try:
            self._bus = can.Bus(**kwargs)
        except (can.CanError, OSError, ValueError, ImportError) as exc:
            reason = describe_open_error(self.interface, self.channel, exc)
            self.down_reason = reason
            if required:
                raise BusError(reason) from exc
            self._schedule_retry(reason)
            return False
        self.down_reason = None
        self._opened_at = self._clock()
        raw = getattr(self._bus, "socket", None) if self._kernel_filters else None
        self._raw = raw if isinstance(raw, socket.socket) and enable_drop_count(raw) else None
        self._rx_drops_base = self.rx_drops  # a new socket counts its drops from 0
        log.info("CAN %s:%s open, filters for %d input IDs", self.interface, self.channel, len(self.filters))
        return True

    def poll(self) -> None:
        """Reopen the bus if it is down and its backoff has elapsed (call once per cycle)."""
        if self._bus is None and self._clock() >= self._retry_at:
            self.open()

    def drain(self, sink: Callable[[can.Message], None], limit: int,
              on_error: Callable[[can.Message], None] | None = None) -> int:
        """Hand every queued message (at most limit) to sink; returns the count.

        Each message's timestamp is its receive time (python-can's ``msg.timestamp``: the kernel's SO_TIMESTAMPNS
        on SocketCAN, the send time on the virtual bus), moved from the bus's wall clock onto the link's clock
        (the loop's monotonic clock), so live frames are stamped as a replay stamps them from the log. A stamp
        is clamped to [the previous drain (or the opening of the bus), now]: a frame drained now arrived in that
        interval, so only a wall-clock step (NTP, settimeofday) could put it outside. A link on an injected clock
        without a wall_clock (a simulation whose clock does not run in real time) stamps at the drain time.

        An exception raised by sink for one message goes to on_error(message) (called inside the except
        block, so it can log the traceback) and the drain goes on; without on_error it propagates.
        """
        bus = self._bus
        if bus is None:
            return 0
        count = 0
        input_ids = None if self._kernel_filters else self._input_ids
        raw = self._raw
        now = self._clock()
        wall = self._wall_clock
        offset = 0.0 if wall is None else now - wall()
        oldest = now if wall is None else min(max(self._drained_at, self._opened_at), now)
        self._drained_at = now
        try:
            while count < limit:
                if raw is not None:
                    message, drops = receive_frame(raw)
                    if drops is not None:
                        self._note_rx_drops(drops)
                else:
                    message = bus.recv(0.0)
                if message is None:
                    break
                count += 1
                if input_ids is not None and not message.is_error_frame and (
                        message.is_extended_id or message.arbitration_id not in input_ids):
                    continue  # what the kernel filter would have dropped
                message.timestamp = min(max(message.timestamp + offset, oldest), now)
                try:
                    sink(message)
                except Exception:  # noqa: BLE001 - one unreadable frame must not stop the drain
                    if on_error is None:
                        raise
                    on_error(message)
        except (can.CanError, OSError) as exc:
            self._fault("receive", exc)
        return count

    def send(self, frames: Sequence[tuple[int, bytes]]) -> bool:
        """Send (frame_id, data) classic frames; False if any was not sent.

        Errors are classified by errno: a full transmit queue (ENOBUFS, EAGAIN) drops this cycle's frames and
        is counted in ``send_drops``; any other error is an interface fault (close, reconnect with backoff).
        On SocketCAN the frame is written to the raw socket with MSG_DONTWAIT, so a full queue is the
        kernel's errno (python-can's own send reports it as the text "Transmit buffer full", without errno).
        """
        bus = self._bus
        if bus is None:
            return False
        raw_socket = getattr(bus, "socket", None) if self._kernel_filters else None
        try:
            for frame_id, data in frames:
                message = self._messages.get(frame_id)
                if message is None:
                    message = self._messages[frame_id] = can.Message(arbitration_id=frame_id, is_extended_id=False,
                                                                     data=data)
                else:
                    message.data = bytearray(data)
                if raw_socket is not None:
                    raw_socket.send(build_can_frame(message), socket.MSG_DONTWAIT)
                else:
                    bus.send(message, timeout=0.0)
        except (can.CanError, OSError) as exc:
            if error_errno(exc) in TRANSIENT_SEND_ERRNOS:
                self.send_drops += 1
                if self.send_drops == 1 or self.send_drops % 1000 == 0:
                    log.warning("%s: transmit queue full, %d output cycles not sent so far (%s)",
                                self.channel, self.send_drops, exc)
                return False
            self._fault("send", exc)
            return False
        return True

    def _note_rx_drops(self, drops: int) -> None:
        total = self._rx_drops_base + drops
        if total > self.rx_drops:
            first = self.rx_drops == 0
            self.rx_drops = total
            if first or total // 1000 != (total - 1) // 1000:
                log.warning("%s: the kernel dropped %d received frames so far (receive queue full)", self.channel,
                            total)

    def take_new_faults(self) -> int:
        """Faults since the last call (the caller flags them in the status)."""
        new, self._new_faults = self._new_faults, 0
        return new

    def close(self) -> None:
        self._raw = None
        if self._bus is not None:
            try:
                self._bus.shutdown()
            except (can.CanError, OSError) as exc:
                log.debug("shutdown of %s:%s: %s", self.interface, self.channel, exc)
            self._bus = None

    def _fault(self, what: str, exc: Exception) -> None:
        self.faults += 1
        self._new_faults += 1
        self.close()
        if self._clock() - self._opened_at > HEALTHY_S:  # it had worked for a while: retry quickly
            self._backoff = self._backoff_min
        self.down_reason = f"{what} on {self.interface}:{self.channel} failed: {exc}"
        self._schedule_retry(self.down_reason)

    def _schedule_retry(self, reason: str) -> None:
        self._retry_at = self._clock() + self._backoff
        # the same reason again (an interface that stays away) is logged once, then only at debug level
        level = logging.DEBUG if reason == self._last_reason else logging.WARNING
        log.log(level, "%s; retrying in %.2f s", reason, self._backoff)
        self._last_reason = reason
        self._backoff = min(self._backoff * 2.0, self._backoff_max)


KERNEL_CAN_HELP = ("load it with `sudo modprobe -a can can_raw` (a real interface also needs its driver); "
                   "to try without hardware: `sudo modprobe vcan && sudo ip link add dev vcan0 type vcan && "
                   "sudo ip link set up vcan0`, then --channel vcan0")


def describe_open_error(interface: str, channel: str, exc: BaseException) -> str:
    """One line: why interface:channel cannot be opened, with the remedy for the errors a user can fix."""
    code = error_errno(exc)
    where = f"cannot open CAN interface {interface}:{channel}"
    if code == errno.EAFNOSUPPORT:
        return (f"{where}: this kernel has no CAN support (errno 97, address family AF_CAN not supported): "
                f"{KERNEL_CAN_HELP}")
    if code == errno.ENODEV:
        return f"{where}: no such network interface (errno 19): check `ip link show {channel}`"
    return f"{where}: {exc}"

