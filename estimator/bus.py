"""The CAN link: kernel filters, drain, send, and reconnect with backoff. Nothing numeric.

Two transports behind one ``CanLink``:

- **SocketCAN** (interface ``socketcan``): a raw AF_CAN socket of its own (``open_raw_can``) with kernel filters
  for the input IDs and any monitored IDs (CAN_RAW_FILTER), so unrelated traffic never wakes the process; every
  error frame (CAN_RAW_ERR_FILTER); CAN FD frames allowed (CAN_RAW_FD_FRAMES), so an FD frame on an input ID
  arrives and is counted as the wrong frame type; each frame with the kernel's receive time (SO_TIMESTAMPNS)
  and the socket's drop count (SO_RXQ_OVFL, shown as ``rx_drops``). ``drain_frames`` reads non-blocking
  batches with one recvmmsg(2) into preallocated buffers and parses them in one jitted call
  (``kernels/canframes.py``): no Python object per frame. A cycle's frames go out packed into preallocated
  ``struct can_frame`` slots with one sendmmsg(2) (inside the emulated VM every syscall costs ~0.5 ms).
- **python-can** (virtual, pcan, kvaser, ...): ``drain`` hands one ``can.Message`` per frame to a sink, with
  its receive time on the link's clock; the link applies the kernel filters' rule itself (input and monitored
  IDs, and error frames); ``drain_records`` does the same into the estimator's frame queue without a call per
  message. ``send`` reuses one ``can.Message`` per output ID, its payload a copy (bytes on the virtual bus).

When the interface goes down (ENETDOWN) or away (ENODEV), every call keeps returning normally: the link reports
the fault once, closes the socket or bus and reopens it with exponential backoff until the interface is back.
"""
from __future__ import annotations

import ctypes
import errno
import functools
import logging
import math
import os
import socket
import struct
import time
from collections.abc import Callable, Sequence

import can
import numpy as np

from estimator.errors import BusError
from estimator.kernels import canframes

log = logging.getLogger(__name__)

STANDARD_ID_MASK = 0x7FF
HEALTHY_S = 1.0  # [s] a link that failed sooner after opening keeps backing off (an interface that is down)
# send errors that mean "try again next cycle", not "the interface is gone": the transmit queue is full
TRANSIENT_SEND_ERRNOS = frozenset({errno.ENOBUFS, errno.EAGAIN, errno.EWOULDBLOCK})
# receive errors that mean "nothing queued"
EMPTY_RECEIVE_ERRNOS = frozenset({errno.EAGAIN, errno.EWOULDBLOCK, errno.EINTR})


SO_TIMESTAMPNS = canframes.SCM_TIMESTAMPNS  # asm-generic/socket.h
SO_RXQ_OVFL = canframes.SO_RXQ_OVFL  # asm-generic/socket.h: ancillary uint32, frames dropped on this socket so far
CAN_RAW_ERR_FILTER = 2  # linux/can/raw.h (absent from Python's socket module)
BATCH_FRAMES = 256  # frames per recvmmsg(2) call (a drain makes as many calls as it needs, up to its limit)
_CONTROL_BYTES = socket.CMSG_SPACE(16) + socket.CMSG_SPACE(4)  # struct timespec + uint32, per frame
_CAN_FILTER = struct.Struct("=II")  # struct can_filter: can_id, can_mask
_CAN_HEADER = struct.Struct("=IB3x")  # struct can_frame: can_id, len, pad, res0, len8_dlc (then data[8])
TX_FRAMES = 8  # frames per sendmmsg(2) call
# the frame queue's flag bits (estimator.ingest.FLAG), for the python-can drain
_EXTENDED, _FD, _ERROR, _REMOTE = (canframes.FLAG_EXTENDED, canframes.FLAG_FD, canframes.FLAG_ERROR,
                                   canframes.FLAG_REMOTE)


def _message_flags(message: can.Message) -> int:
    """The frame queue's flag bits (EXTENDED | FD | ERROR | REMOTE) of a python-can message."""
    return ((_EXTENDED if message.is_extended_id else 0) | (_FD if message.is_fd else 0)
            | (_ERROR if message.is_error_frame else 0) | (_REMOTE if message.is_remote_frame else 0))


def enable_drop_count(sock: socket.socket) -> bool:
    """SO_RXQ_OVFL: every received frame then carries the socket's cumulative drop count; False if refused."""
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_RXQ_OVFL, 1)
        return True
    except OSError as exc:
        log.warning("SO_RXQ_OVFL not available (%s): kernel receive-queue drops are not counted", exc)
        return False


def open_raw_can(channel: str, can_ids: Sequence[int]) -> socket.socket:
    """A raw CAN socket bound to channel: only the standard IDs can_ids pass (any RTR bit, as python-can's
    filters), every error class, CAN FD frames allowed. Raises OSError (errno 97 without AF_CAN, 19 without
    the interface)."""
    sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    try:
        filters = b"".join(_CAN_FILTER.pack(can_id, STANDARD_ID_MASK | canframes.CAN_EFF_FLAG) for can_id in can_ids)
        sock.setsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_FILTER, filters)
        sock.setsockopt(socket.SOL_CAN_RAW, CAN_RAW_ERR_FILTER, struct.pack("=I", socket.CAN_ERR_MASK))
        sock.setsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_FD_FRAMES, 1)
        sock.bind((channel,))
    except BaseException:
        sock.close()
        raise
    return sock


class _IoVec(ctypes.Structure):
    _fields_ = [("iov_base", ctypes.c_void_p), ("iov_len", ctypes.c_size_t)]


class _MsgHdr(ctypes.Structure):
    _fields_ = [("msg_name", ctypes.c_void_p), ("msg_namelen", ctypes.c_uint32), ("msg_iov", ctypes.c_void_p),
                ("msg_iovlen", ctypes.c_size_t), ("msg_control", ctypes.c_void_p),
                ("msg_controllen", ctypes.c_size_t), ("msg_flags", ctypes.c_int)]


class _MMsgHdr(ctypes.Structure):
    _fields_ = [("msg_hdr", _MsgHdr), ("msg_len", ctypes.c_uint)]


def _message_headers(buffer, size: int, slots: int, control=None, control_size: int = 0):
    """(iovecs, mmsghdrs) for `slots` messages of `size` bytes in buffer (and control_size bytes of ancillary
    data each in control), message k at offset k * size."""
    iov, headers = (_IoVec * slots)(), (_MMsgHdr * slots)()
    for k in range(slots):
        iov[k].iov_base = ctypes.addressof(buffer) + k * size
        iov[k].iov_len = size
        header = headers[k].msg_hdr
        header.msg_iov = ctypes.addressof(iov[k])
        header.msg_iovlen = 1
        if control is not None:
            header.msg_control = ctypes.addressof(control) + k * control_size
            header.msg_controllen = control_size
    return iov, headers


def _libc_call(name: str, *last_argtypes):
    """recvmmsg(2) / sendmmsg(2) from the C library: (fd, struct mmsghdr *, vlen, flags, ...) -> int."""
    function = getattr(ctypes.CDLL(None, use_errno=True), name)
    function.argtypes = [ctypes.c_int, ctypes.c_void_p, ctypes.c_uint, ctypes.c_int, *last_argtypes]
    function.restype = ctypes.c_int
    return function


class RxBatch:
    """Preallocated recvmmsg(2) buffers for ``slots`` frames and the parsed arrays handed to the sink.

    ``receive(sock, n)`` reads up to n frames without blocking (0 when none is queued); ``parse(n, now, offset,
    oldest)`` fills ``t`` [s], ``ids``, ``dlcs`` [byte], ``flags`` (the queue's FLAG bits) and ``data``
    (uint8[slots, 8]) from slot 0 and returns (frames written, the last drop count or -1).
    """

    def __init__(self, slots: int = BATCH_FRAMES):
        self.slots = slots
        self._frames = (ctypes.c_uint8 * (slots * canframes.CANFD_MTU))()
        self._control = (ctypes.c_uint8 * (slots * _CONTROL_BYTES))()
        self._iov, self._headers = _message_headers(self._frames, canframes.CANFD_MTU, slots, self._control,
                                                    _CONTROL_BYTES)
        self.frames = np.frombuffer(self._frames, dtype=np.uint8).reshape(slots, canframes.CANFD_MTU)
        self._frame_words = self.frames.view(np.uint32)
        self.control = np.frombuffer(self._control, dtype=np.uint8).reshape(slots, _CONTROL_BYTES)
        self._control_words, self._control_longs = self.control.view(np.int32), self.control.view(np.int64)
        headers = np.frombuffer(self._headers, dtype=np.uint8).reshape(slots, ctypes.sizeof(_MMsgHdr))
        self.header_words, self.header_longs = headers.view(np.uint32), headers.view(np.int64)
        self.size_column = _MMsgHdr.msg_len.offset // 4
        self.control_length_column = (_MMsgHdr.msg_hdr.offset + _MsgHdr.msg_controllen.offset) // 8
        self.t = np.zeros(slots)
        self.ids = np.zeros(slots, dtype=np.int64)
        self.dlcs = np.zeros(slots, dtype=np.int64)
        self.flags = np.zeros(slots, dtype=np.int64)
        self.data = np.zeros((slots, canframes.QUEUE_PAYLOAD), dtype=np.uint8)
        self._recvmmsg = _libc_call("recvmmsg", ctypes.c_void_p)
        self.parse(0, 0.0, 0.0, 0.0)  # load the compiled parser now, not in the loop's first cycle

    def receive(self, sock: socket.socket, n: int) -> int:
        """Up to n frames from sock into slots 0 .. n-1 without blocking; raises can.CanOperationError."""
        got = self._recvmmsg(sock.fileno(), self._headers, n, socket.MSG_DONTWAIT, None)
        if got >= 0:
            return got
        code = ctypes.get_errno()
        if code in EMPTY_RECEIVE_ERRNOS:
            return 0
        raise can.CanOperationError(f"Error receiving: {os.strerror(code)}", code)

    def parse(self, n: int, now: float, offset: float, oldest: float) -> tuple[int, int]:
        return canframes.parse_frames(n, self.frames, self._frame_words, self.header_words, self.size_column,
                                      self.header_longs, self.control_length_column, self._control_words,
                                      self._control_longs, now, offset, oldest, self.t, self.ids, self.dlcs,
                                      self.flags, self.data)


class TxBatch:
    """Preallocated ``struct can_frame`` slots sent with one sendmmsg(2) per TX_FRAMES frames."""

    def __init__(self, slots: int = TX_FRAMES):
        self.slots = slots
        self._frames = (ctypes.c_uint8 * (slots * canframes.CAN_MTU))()
        self._view = memoryview(self._frames).cast("B")
        self._iov, self._headers = _message_headers(self._frames, canframes.CAN_MTU, slots)
        self._header_size = ctypes.sizeof(_MMsgHdr)
        self._sendmmsg = _libc_call("sendmmsg")

    def send(self, sock: socket.socket, frames: Sequence[tuple[int, bytes]]) -> None:
        """Send (frame_id, data) classic frames (at most 8 data bytes each) without blocking; raises OSError
        with the errno of the first frame not sent."""
        view, start = self._view, 0
        while start < len(frames):
            chunk = frames[start:start + self.slots]
            for k, (frame_id, data) in enumerate(chunk):
                offset = k * canframes.CAN_MTU
                _CAN_HEADER.pack_into(view, offset, frame_id, len(data))
                view[offset + canframes.CAN_HEADER:offset + canframes.CAN_HEADER + len(data)] = data
            sent = 0
            while sent < len(chunk):
                got = self._sendmmsg(sock.fileno(), ctypes.addressof(self._headers) + sent * self._header_size,
                                     len(chunk) - sent, socket.MSG_DONTWAIT)
                if got < 0:
                    code = ctypes.get_errno()
                    raise OSError(code, os.strerror(code))
                sent += got
            start += len(chunk)


def error_errno(exc: BaseException) -> int | None:
    """The errno behind a send/receive error: OSError.errno, python-can's CanError.error_code, or the cause's."""
    while exc is not None:
        code = exc.errno if isinstance(exc, OSError) else getattr(exc, "error_code", None)
        if isinstance(code, int):
            return code
        exc = exc.__cause__
    return None


class CanLink:
    """One CAN link that survives the interface going away: a native raw socket on SocketCAN, python-can else.

    ``native`` is True on SocketCAN, where ``drain_frames(sink, limit)`` hands batches of parsed arrays to
    ``sink(t, ids, dlcs, flags, data, n)``; elsewhere ``drain(sink, limit)`` hands every queued message to
    ``sink(t, message)``. ``send(frames)`` writes (frame_id, data) pairs; ``faults`` counts interface faults (each
    reported once to the caller through ``take_new_faults``; ``new_faults`` is their count until then and
    ``is_up`` whether the socket or bus is open: plain attributes, read every cycle). ``monitor_ids`` pass the
    filters beside the input IDs (the outputs, so that a frame another sender puts on one is seen).
    ``open_socket(channel, can_ids)`` opens the native link's bound socket (``open_raw_can``; tests give a
    loopback stand-in).
    """

    def __init__(self, interface: str, channel: str, input_ids: Sequence[int], *, bitrate: int | None = None,
                 monitor_ids: Sequence[int] = (), backoff_min_s: float = 0.05, backoff_max_s: float = 2.0,
                 clock: Callable[[], float] = time.monotonic, wall_clock: Callable[[], float] | None = None,
                 open_socket: Callable[[str, Sequence[int]], socket.socket] = open_raw_can):
        self.interface = interface
        self.channel = channel
        self.passed_ids = tuple(dict.fromkeys([*input_ids, *monitor_ids]))  # what the filters let through
        self.native = interface == "socketcan"
        self._passed = frozenset(self.passed_ids)
        self.bitrate = bitrate
        self._backoff_min = backoff_min_s
        self._backoff_max = backoff_max_s
        self._backoff = backoff_min_s
        self._clock = clock
        # the clock of the receive timestamps (the kernel's and python-can's: time.time, which runs at the
        # monotonic clock's rate); an injected (simulated) link clock without a matching wall clock stamps
        # frames at the drain
        if wall_clock is None and clock is time.monotonic:
            wall_clock = time.time
        self._wall_clock = wall_clock
        self._open_socket = open_socket
        self._bus: can.BusABC | None = None
        self._sock: socket.socket | None = None
        self._rx = RxBatch() if self.native else None
        self._tx = TxBatch() if self.native else None
        self._messages: dict[int, can.Message] = {}  # python-can: one Message per output ID, reused
        # the payload copy each send puts in it: bytes on the virtual bus, whose send deep-copies the message (a
        # bytearray payload costs that deepcopy ~4.5 us more per frame; the receiver still gets a bytearray, as
        # can.Message makes one), a bytearray (can.Message's type) elsewhere: gs_usb, for one, extends it
        self._payload_copy = bytes if interface == "virtual" else bytearray
        self._planned_frames: Sequence[tuple[int, bytes]] | None = None  # the frames sent last, if a tuple,
        self._send_plan: tuple = ()  # and their _plan_sends
        self._retry_at = 0.0
        self._opened_at = -math.inf
        self._drained_at = -math.inf
        self.faults = 0
        self.new_faults = 0  # faults not yet taken by take_new_faults
        self.is_up = False  # a socket or bus is open (set by open, cleared by close)
        self.send_drops = 0
        self.rx_drops = 0  # frames the kernel dropped from a full receive queue (SocketCAN, SO_RXQ_OVFL)
        self._rx_drops_base = 0
        self.down_reason: str | None = "not opened yet"  # why the link is not open (None while it is)
        self._last_reason: str | None = None

    def open(self, *, required: bool = False) -> bool:
        """Open the link; with required=True a failure raises BusError, else it is retried later."""
        try:
            if self.native:
                self._sock = self._open_native()
            else:
                kwargs = {"interface": self.interface, "channel": self.channel}
                if self.bitrate and self.interface != "virtual":
                    kwargs["bitrate"] = self.bitrate
                self._bus = can.Bus(**kwargs)
        except (can.CanError, OSError, ValueError, ImportError) as exc:
            reason = describe_open_error(self.interface, self.channel, exc)
            self.down_reason = reason
            if required:
                raise BusError(reason) from exc
            self._schedule_retry(reason)
            return False
        self.down_reason = None
        self.is_up = True
        self._opened_at = self._clock()
        self._rx_drops_base = self.rx_drops  # a new socket counts its drops from 0
        log.info("CAN %s:%s open, filters for %d IDs", self.interface, self.channel, len(self.passed_ids))
        return True

    def _open_native(self) -> socket.socket:
        sock = self._open_socket(self.channel, self.passed_ids)
        try:
            sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
            enable_drop_count(sock)
            sock.setblocking(False)
        except BaseException:
            sock.close()
            raise
        return sock

    def poll(self) -> None:
        """Reopen the link if it is down and its backoff has elapsed (call once per cycle)."""
        if not self.is_up and self._clock() >= self._retry_at:
            self.open()

    def _stamp_window(self) -> tuple[float, float, float]:
        """(now, offset, oldest) [s] for this drain: receive stamps + offset are on the link's clock, clamped to
        [oldest, now] (the previous drain, or the opening of the link: a frame drained now arrived in that
        interval, so only a wall-clock step, NTP or settimeofday, could put it outside). A link on an injected
        clock without a wall_clock (a simulation whose clock does not run in real time) stamps at now."""
        now = self._clock()
        wall = self._wall_clock
        offset = 0.0 if wall is None else now - wall()
        oldest = now if wall is None else min(max(self._drained_at, self._opened_at), now)
        self._drained_at = now
        return now, offset, oldest

    def drain_frames(self, sink: Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, int], None],
                     limit: int) -> int:
        """Native link: hand every queued frame (at most limit) to sink(t, ids, dlcs, flags, data, n) in
        batches of at most BATCH_FRAMES; returns the count read.

        t [s] float64 (the kernel's receive time moved onto the link's clock, see ``_stamp_window``), ids,
        dlcs [byte], flags (the frame queue's FLAG bits) int64, data uint8[:, 8]; only the first n entries are
        this batch's, and the arrays are reused by the next batch (the sink copies them).
        """
        sock, rx = self._sock, self._rx
        if sock is None:
            return 0
        now, offset, oldest = self._stamp_window()
        count = 0
        try:
            while count < limit:
                wanted = min(limit - count, rx.slots)
                got = rx.receive(sock, wanted)
                if got == 0:
                    break
                count += got
                n, drops = rx.parse(got, now, offset, oldest)
                if drops >= 0:
                    self._note_rx_drops(drops)
                sink(rx.t, rx.ids, rx.dlcs, rx.flags, rx.data, n)
                if got < wanted:
                    break
        except (can.CanError, OSError) as exc:
            self._fault("receive", exc)
        return count

    def drain(self, sink: Callable[[float, can.Message], None], limit: int,
              on_error: Callable[[can.Message], None] | None = None) -> int:
        """python-can link: hand every queued message (at most limit) to sink(t, message); returns the count.

        t [s] is the message's receive time (python-can's ``msg.timestamp``, the send time on the virtual bus)
        moved onto the link's clock and clamped, as in ``drain_frames``, so live frames are stamped as a replay
        stamps them from the log (the message itself is handed on as received). Frames the kernel filters
        would drop (other IDs, extended IDs; error frames pass) are read and counted but not handed on.

        An exception raised by sink for one message goes to on_error(message) (called inside the except
        block, so it can log the traceback) and the drain goes on; without on_error it propagates.
        """
        return self._drain_python_can(sink, None, limit, on_error)

    def drain_records(self, queue, limit: int, on_error: Callable[[can.Message], None] | None = None) -> int:
        """python-can link: ``drain`` into a frame queue without a call per message; returns the count read.

        Each message ``drain`` would hand on (the same filters, stamps and order) is packed straight into the
        queue (``estimator.core.FrameQueue``): ``queue.pack(queue.records, k * queue.record_size, t,
        arbitration_id, len(data), flags, data)`` for k = queue.queued, queue.queued + 1, ... below
        queue.capacity, flags the EXTENDED | FD | ERROR | REMOTE bits; ``queue.queued`` advances, and the messages
        beyond the capacity go to ``queue.drop(n)``. A payload that is neither bytes nor bytearray is packed as
        bytes(data); a message that still cannot be packed goes to on_error(message) (inside the except block)
        and the drain goes on; without on_error the exception propagates.
        """
        return self._drain_python_can(None, queue, limit, on_error)

    def _drain_python_can(self, sink, queue, limit: int, on_error) -> int:
        """``drain`` (a sink, queue None) or ``drain_records`` (a queue, sink None): one loop, one pass per message."""
        bus = self._bus
        if bus is None:
            return 0
        passed, recv = self._passed, bus.recv
        if queue is not None:
            pack, records, size, capacity, queued = (queue.pack, queue.records, queue.record_size, queue.capacity,
                                                     queue.queued)
        dropped = count = 0
        now, offset, oldest = self._stamp_window()
        try:
            while count < limit:
                message = recv(0.0)
                if message is None:
                    break
                count += 1
                arbitration_id = message.arbitration_id
                if message.is_extended_id or arbitration_id not in passed:
                    if not message.is_error_frame:
                        continue  # what the kernel filter would have dropped
                t = message.timestamp + offset
                if t < oldest:
                    t = oldest
                elif t > now:
                    t = now
                try:
                    if sink is not None:
                        sink(t, message)
                        continue
                    if queued >= capacity:
                        dropped += 1
                        continue
                    if message.is_extended_id or message.is_fd or message.is_error_frame or message.is_remote_frame:
                        flags = _message_flags(message)
                    else:
                        flags = 0
                    data = message.data  # a bytearray from python-can
                    try:
                        pack(records, queued * size, t, arbitration_id, len(data), flags, data)
                    except struct.error:
                        pack(records, queued * size, t, arbitration_id, len(data), flags, bytes(data))
                except Exception:  # noqa: BLE001 - one unreadable frame must not stop the drain
                    if on_error is None:
                        raise
                    on_error(message)
                    continue
                queued += 1
        except (can.CanError, OSError) as exc:
            self._fault("receive", exc)
        finally:
            if queue is not None:
                queue.queued = queued
                if dropped:
                    queue.drop(dropped)
        return count

    def send(self, frames: Sequence[tuple[int, bytes]]) -> bool:
        """Send (frame_id, data) classic frames (at most 8 data bytes); False if any was not sent.

        Errors are classified by errno: a full transmit queue (ENOBUFS, EAGAIN) drops this cycle's frames and
        is counted in ``send_drops``; any other error is an interface fault (close, reconnect with backoff).
        On SocketCAN the frame is written to the raw socket with MSG_DONTWAIT, so a full queue is the
        kernel's errno (python-can's own send reports it as the text "Transmit buffer full", without errno).
        """
        sock, bus = self._sock, self._bus
        if sock is None and bus is None:  # down
            return False
        try:
            if sock is not None:
                self._tx.send(sock, frames)
            else:
                self._send_python_can(bus, frames)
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

    def _send_python_can(self, bus: can.BusABC, frames: Sequence[tuple[int, bytes]]) -> None:
        plan = self._send_plan
        if frames is not self._planned_frames:
            plan = self._plan_sends(frames)
            if type(frames) is tuple:  # an immutable sequence (Estimator.out_frames): the same plan every cycle
                self._planned_frames, self._send_plan = frames, plan
        send = bus.send
        for message, copy in plan:
            message.data = copy()  # a copy: the caller may rewrite data (Estimator.out_frames)
            send(message, 0.0)

    def _plan_sends(self, frames: Sequence[tuple[int, bytes]]) -> tuple[tuple[can.Message, Callable[[], bytes]], ...]:
        """(the reused Message of its ID, a zero-argument copy of its payload) for each frame."""
        plan = []
        for frame_id, data in frames:
            message = self._messages.get(frame_id)
            if message is None:
                message = can.Message(arbitration_id=frame_id, is_extended_id=False, data=data)
                self._messages[frame_id] = message
            plan.append((message, self._payload_copier(data)))
        return tuple(plan)

    def _payload_copier(self, data) -> Callable[[], bytes]:
        """A zero-argument copy of data: bytes on the virtual bus, through a memoryview (``tobytes``: ~70 ns, where
        ``bytes(bytearray)`` parses its arguments and looks up ``__bytes__``: ~260), else a bytearray."""
        if self._payload_copy is bytes:
            try:
                return memoryview(data).tobytes
            except TypeError:  # not a buffer (a list of ints): bytes() takes it as before
                pass
        return functools.partial(self._payload_copy, data)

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
        new, self.new_faults = self.new_faults, 0
        return new

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
        if self._bus is not None:
            try:
                self._bus.shutdown()
            except (can.CanError, OSError) as exc:
                log.debug("shutdown of %s:%s: %s", self.interface, self.channel, exc)
            self._bus = None
        self.is_up = False

    def _fault(self, what: str, exc: Exception) -> None:
        self.faults += 1
        self.new_faults += 1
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

