"""Raw SocketCAN reads to the frame queue's arrays, in one jitted call per batch (no Python object per frame).

A batch is what one recvmmsg(2) returned: frame k's bytes in ``frames[k]`` (``struct can_frame``, 16 bytes, or
``struct canfd_frame``, 72 bytes; the read's size in the mmsghdr's ``msg_len``) and its ancillary data in
``control[k]`` (``SO_TIMESTAMPNS``: the kernel's receive time, CLOCK_REALTIME; ``SO_RXQ_OVFL``: the socket's
cumulative drop count). The same rules as python-can's ``dissect_can_frame``: the ID without its flag bits
(29 bits with CAN_EFF_FLAG, else 11), the payload ``frame[8:8 + len]`` with ``len`` rounded up to a CAN FD
length, so the queue's DLC is the payload's byte count. A read of any size other than a classic frame's is a
wrong frame type for the classic-CAN contract (the FD flag; the ingest counts it); one too short to hold the
8-byte header carries nothing and is skipped.
"""
from __future__ import annotations

import numpy as np
from numba import njit

CAN_MTU = 16  # [byte] sizeof(struct can_frame)
CANFD_MTU = 72  # [byte] sizeof(struct canfd_frame)
CAN_HEADER = 8  # [byte] can_id (u32), len, flags/pad, res0, len8_dlc/res1
CAN_EFF_FLAG, CAN_RTR_FLAG, CAN_ERR_FLAG = 0x80000000, 0x40000000, 0x20000000
CAN_EFF_MASK, CAN_SFF_MASK = 0x1FFFFFFF, 0x7FF
SOL_SOCKET = 1  # asm-generic/socket.h
SCM_TIMESTAMPNS = 35  # = SO_TIMESTAMPNS: struct timespec (two longs)
SO_RXQ_OVFL = 40  # uint32
CMSG_HEADER = 16  # [byte] CMSG_ALIGN(sizeof(struct cmsghdr)) on 64-bit Linux: size_t len, int level, int type
# the frame queue's flag bits (estimator.ingest.EXTENDED, FD, ERROR, REMOTE; tests/test_canframes.py checks them)
FLAG_EXTENDED, FLAG_FD, FLAG_ERROR, FLAG_REMOTE = 1, 2, 4, 8
QUEUE_PAYLOAD = 8  # [byte] data bytes kept per frame (the queue's FRAME_LENGTH: the contract is classic CAN)
_FD_LENGTHS = np.array([12, 16, 20, 24, 32, 48, 64], dtype=np.int64)  # CAN FD payload lengths above 8 [byte]


@njit(cache=True)
def payload_length(length):
    """A frame's len field [byte] as python-can reads it: 0..8 as is, else the next CAN FD length (at most 64)."""
    if length <= 8:
        return length
    for fd_length in _FD_LENGTHS:
        if fd_length >= length:
            return fd_length
    return 64


@njit(cache=True)
def parse_frames(n, frames, frame_words, header_words, size_column, header_longs, control_length_column,
                 control_words, control_longs, now, offset, oldest, t, ids, dlcs, flags, data):
    """Parse the first n reads of a recvmmsg batch into t, ids, dlcs, flags, data (from slot 0).

    frames uint8[V, CANFD_MTU] and frame_words (its uint32 view, [V, CANFD_MTU / 4]); header_words uint32 and
    header_longs int64 views of the mmsghdr array ([V, ...]), with the columns of msg_len and msg_controllen;
    control_words int32 / control_longs int64 views of the ancillary buffers ([V, control bytes / 4 or 8]).
    Each stamp [s] is the kernel's receive time + offset (wall clock onto the caller's clock), clamped to
    [oldest, now]; a read without one is stamped now. msg_controllen is reset to the buffer's size for the next
    call (the kernel overwrites it). Returns (frames written, the last SO_RXQ_OVFL drop count or -1 if none).
    """
    control_size = control_longs.shape[1] * 8
    written = 0
    drops = -1
    for k in range(n):
        stamp = now
        used = header_longs[k, control_length_column]
        position = 0
        while position + CMSG_HEADER <= used:
            length = control_longs[k, position // 8]
            if length < CMSG_HEADER:
                break
            level = control_words[k, position // 4 + 2]
            kind = control_words[k, position // 4 + 3]
            if level == SOL_SOCKET and kind == SCM_TIMESTAMPNS and length >= CMSG_HEADER + 16:
                seconds = control_longs[k, position // 8 + 2]
                nanoseconds = control_longs[k, position // 8 + 3]
                stamp = min(max(seconds + nanoseconds * 1e-9 + offset, oldest), now)
            elif level == SOL_SOCKET and kind == SO_RXQ_OVFL and length >= CMSG_HEADER + 4:
                drops = control_words[k, position // 4 + 4] & 0xFFFFFFFF
            position += (length + 7) // 8 * 8
        header_longs[k, control_length_column] = control_size
        size = header_words[k, size_column]
        if size < CAN_HEADER:
            continue
        can_id = np.int64(frame_words[k, 0])
        dlc = min(payload_length(np.int64(frames[k, 4])), np.int64(size) - CAN_HEADER)
        frame_flags = 0 if size == CAN_MTU else FLAG_FD
        if can_id & CAN_EFF_FLAG:
            frame_flags |= FLAG_EXTENDED
            ids[written] = can_id & CAN_EFF_MASK
        else:
            ids[written] = can_id & CAN_SFF_MASK
        if can_id & CAN_RTR_FLAG:
            frame_flags |= FLAG_REMOTE
        if can_id & CAN_ERR_FLAG:
            frame_flags |= FLAG_ERROR
        t[written] = stamp
        dlcs[written] = dlc
        flags[written] = frame_flags
        for b in range(QUEUE_PAYLOAD):
            data[written, b] = frames[k, CAN_HEADER + b] if b < dlc else 0
        written += 1
    return written, drops
