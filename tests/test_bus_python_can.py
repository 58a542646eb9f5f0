"""The python-can link's drain into the estimator's frame queue and its sends, on python-can's virtual bus."""
from __future__ import annotations

import itertools

import can

from estimator.bus import CanLink
from estimator.codec import load_codec
from estimator import config
from estimator.core import QUEUE_CAPACITY, Estimator

CODEC = load_codec()
_channels = itertools.count()


def _odd_traffic(t):
    """Every kind of frame the drain sorts: passed, dropped by the filters, flagged, mis-sized, stamped outside
    the drain's window, and one no controller can produce (a 65-bit ID: packing it raises)."""
    first, second, third, fourth, fifth = CODEC.input_ids[:5]
    return [
        can.Message(timestamp=t - 0.004, arbitration_id=first, data=bytes(range(8)), is_extended_id=False),
        can.Message(timestamp=t - 0.004, arbitration_id=0x400, data=bytes(8), is_extended_id=False),  # dropped
        can.Message(timestamp=t - 0.003, arbitration_id=first, data=bytes(8), is_extended_id=True),  # dropped
        can.Message(timestamp=t - 0.003, arbitration_id=second, data=bytes(8), is_extended_id=False, is_fd=True),
        can.Message(timestamp=t - 0.003, arbitration_id=third, is_extended_id=False, is_remote_frame=True),
        can.Message(timestamp=t - 0.002, arbitration_id=0x40, data=bytes(8), is_error_frame=True),  # extended
        can.Message(timestamp=t - 0.002, arbitration_id=2 ** 64 + 0x140, data=bytes(8), is_error_frame=True),
        can.Message(timestamp=t - 0.002, arbitration_id=CODEC.output_ids[2], data=bytes(8), is_extended_id=False),
        can.Message(timestamp=t - 0.001, arbitration_id=fourth, data=bytes(3), is_extended_id=False),
        can.Message(timestamp=t + 5.0, arbitration_id=fifth, data=bytes(range(12)), is_extended_id=False),
        can.Message(timestamp=t - 99.0, arbitration_id=first, data=bytes(8), is_extended_id=False),
    ]


def _pair(clock):
    """A sender and two links on one virtual channel: each link receives everything the sender sends."""
    channel = f"python-can-link-{next(_channels)}"
    sender = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    links = [CanLink("virtual", channel, CODEC.input_ids, monitor_ids=CODEC.output_ids, clock=clock,
                     wall_clock=clock) for _ in range(2)]
    for link in links:
        link.open(required=True)
    return sender, links


def _records(estimator):
    queue = estimator.frame_queue
    return bytes(queue.records[:queue.queued * queue.record_size])


def test_drain_records_queues_what_drain_hands_to_handle_message():
    """Filters, stamps, flags, payloads, the frame that raises and the limit: the same records either way."""
    now = {"t": 100.0}
    sender, (by_message, by_record) = _pair(lambda: now["t"])
    estimators = [Estimator(config.default()) for _ in range(2)]
    failed = ([], [])
    try:
        for cycle in range(3):
            now["t"] = 100.0 + 0.01 * cycle
            for message in _odd_traffic(now["t"]):
                sender.send(message)
            limit = 7 if cycle == 1 else QUEUE_CAPACITY  # the limit counts dropped frames too
            counts = (by_message.drain(estimators[0].handle_message, limit, failed[0].append),
                      by_record.drain_records(estimators[1].frame_queue, limit, failed[1].append))
            assert counts[0] == counts[1] == (7 if cycle == 1 else 11 + 4 * (cycle == 2))
            assert estimators[0].frame_queue.queued == estimators[1].frame_queue.queued > 0
            assert _records(estimators[0]) == _records(estimators[1])
            for estimator in estimators:
                estimator.run_cycle(now["t"])
        assert [m.arbitration_id for m in failed[0]] == [m.arbitration_id for m in failed[1]] == [2 ** 64 + 0x140] * 3
        assert estimators[0].status == estimators[1].status
        assert estimators[1].status["fd_frames"] == 3 and estimators[1].status["foreign_output_frames"] == 3
    finally:
        sender.shutdown()
        by_message.close()
        by_record.close()


def test_drain_records_counts_the_frames_beyond_the_queue_capacity():
    now = {"t": 5.0}
    sender, (by_message, by_record) = _pair(lambda: now["t"])
    estimators = [Estimator(config.default()) for _ in range(2)]
    try:
        for estimator in estimators:
            for _ in range(QUEUE_CAPACITY - 2):
                estimator.handle_frame(5.0, 0x555, bytes(8))
        for message in _odd_traffic(5.0)[:6]:  # 4 passed (the first, FD, remote, error frame)
            sender.send(message)
        by_message.drain(estimators[0].handle_message, QUEUE_CAPACITY)
        by_record.drain_records(estimators[1].frame_queue, QUEUE_CAPACITY)
        assert estimators[1].frame_queue.queued == QUEUE_CAPACITY
        assert _records(estimators[0]) == _records(estimators[1])
        for estimator in estimators:
            estimator.run_cycle(5.0)
        assert estimators[0].status["dropped_frames"] == estimators[1].status["dropped_frames"] == 2
    finally:
        sender.shutdown()
        by_message.close()
        by_record.close()


def test_a_payload_may_be_rewritten_after_the_send():
    """Rewriting the caller's bytearray after a send (as every cycle rewrites Estimator.out_frames) never changes
    a frame already sent; bytes payloads go out too, and the receiver gets bytearrays as from any sender."""
    channel = f"python-can-send-{next(_channels)}"
    receiver = can.Bus(interface="virtual", channel=channel)
    link = CanLink("virtual", channel, CODEC.input_ids)
    link.open(required=True)
    try:
        payload = bytearray(b"\x01" * 8)
        assert link.send([(0x300, payload), (0x301, bytes(range(8)))])
        payload[:] = b"\x02" * 8
        assert link.send([(0x300, payload), (0x301, bytes(range(1, 9)))])
        received = list(iter(lambda: receiver.recv(0.0), None))
        assert all(type(m.data) is bytearray for m in received)
        received = [(m.arbitration_id, bytes(m.data), m.dlc) for m in received]
        assert received == [(0x300, b"\x01" * 8, 8), (0x301, bytes(range(8)), 8),
                            (0x300, b"\x02" * 8, 8), (0x301, bytes(range(1, 9)), 8)]
    finally:
        link.close()
        receiver.shutdown()


def test_a_tuple_of_frames_sent_again_goes_out_as_it_is_now_and_a_list_may_change_between_sends():
    """Estimator.out_frames is one tuple sent every cycle, its bytearrays rewritten in place: every send carries
    the payloads as they are then; a list of frames may be changed in place between two sends."""
    channel = f"python-can-send-{next(_channels)}"
    receiver = can.Bus(interface="virtual", channel=channel)
    link = CanLink("virtual", channel, CODEC.input_ids)
    link.open(required=True)
    try:
        payloads = (bytearray(b"\x01" * 8), bytearray(b"\x02" * 8))
        frames = ((0x300, payloads[0]), (0x301, payloads[1]))
        sent = []
        for k in range(3):
            payloads[0][0], payloads[1][7] = k, 10 + k
            assert link.send(frames)
            sent += [(0x300, bytes(payloads[0])), (0x301, bytes(payloads[1]))]
        changing = [(0x302, bytes(8))]
        assert link.send(changing)
        changing[0] = (0x303, [1, 2, 3])  # any payload can.Message takes: a list of ints too
        assert link.send(changing)
        assert link.send(frames)
        sent += [(0x302, bytes(8)), (0x303, bytes([1, 2, 3])), (0x300, bytes(payloads[0])),
                 (0x301, bytes(payloads[1]))]
        assert [(m.arbitration_id, bytes(m.data)) for m in iter(lambda: receiver.recv(0.0), None)] == sent
    finally:
        link.close()
        receiver.shutdown()


class _PaddingBus:
    """A stand-in for python-can's gs_usb bus, whose send pads msg.data in place (msg.data.extend) before packing."""

    def __init__(self):
        self.sent = []

    def send(self, msg, timeout=None):
        msg.data.extend([0x00] * (8 - len(msg.data)))
        self.sent.append((msg.arbitration_id, bytes(msg.data)))


def test_other_interfaces_get_bytearray_payloads_they_may_change_in_place():
    """Only the virtual bus gets bytes payloads (its deepcopy takes them as they are); gs_usb extends msg.data in
    place, so every other interface gets a bytearray copy, as can.Message holds one."""
    link = CanLink("gs_usb", "0", CODEC.input_ids)  # not opened: the sends go to the stand-in bus
    bus = _PaddingBus()
    payload = bytearray(b"\x05" * 6)
    link._send_python_can(bus, [(0x300, payload), (0x301, bytes(3))])
    frames = ((0x300, payload), (0x301, bytes(3)))  # a tuple: the plan kept for the next send
    link._send_python_can(bus, frames)
    link._send_python_can(bus, frames)
    assert bus.sent == [(0x300, b"\x05" * 6 + bytes(2)), (0x301, bytes(8))] * 3
    assert payload == bytearray(b"\x05" * 6)  # the caller's payload is never the one padded
