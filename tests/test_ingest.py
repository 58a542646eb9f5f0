"""The frame checks in estimator/ingest.py, the batch queue (Estimator.queue_frames) and the named-tuple kernel
arguments: the same outputs as frame-by-frame queueing, overflow counted, the kernels loaded from numba's cache
by a second process, and each input-intrusion check on the ingest directly."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np

from estimator import config, ingest, kernelcache
from estimator.codec import load_codec
from estimator.core import QUEUE_CAPACITY, Estimator
from estimator.kernels.slots import N_INPUTS
from framekit import ID, INPUT_NAMES, InputFrames, cornering_values

PAPER = config.default().with_mode("paper")
RATE_CHECKED = PAPER.with_values("estimator", intrusion_rate_factor=1.5)  # the default, said explicitly


def _traffic(cycles: int):
    """Per cycle: (t [s], [(id, data, flags)]) of clean cornering plus one frame of each odd kind."""
    kit = InputFrames()
    out = []
    for k in range(cycles):
        t = 0.01 * k
        frames = [(fid, data, 0) for fid, data in kit.all(cornering_values(25.0, 40.0, t))]
        if k % 7 == 3:
            frames += [(0x555, bytes(8), 0), (ID["IMU"], bytes(8), ingest.EXTENDED), (ID["IMU"], bytes(8), ingest.FD),
                       (0x40, bytes(8), ingest.ERROR), (ID["STEERING"], b"", ingest.REMOTE),
                       (ID["STEERING"], b"\x01\x02\x03", 0)]
        out.append((t, frames))
    return out


def _handle(estimator: Estimator, t: float, frames) -> None:
    for fid, data, flags in frames:
        estimator.handle_frame(t, fid, data, is_extended=bool(flags & ingest.EXTENDED), is_fd=bool(flags & ingest.FD),
                               is_error=bool(flags & ingest.ERROR), is_remote=bool(flags & ingest.REMOTE))


def _batch(t: float, frames, slack: int = 3):
    """The arrays a native link hands over: n frames followed by `slack` stale entries the callee must ignore."""
    n = len(frames)
    times = np.full(n + slack, -1.0)
    ids, dlcs, flags = (np.full(n + slack, 0x7FF, dtype=np.int64) for _ in range(3))
    data = np.full((n + slack, 8), 0xAA, dtype=np.uint8)
    for i, (fid, payload, flag) in enumerate(frames):
        times[i], ids[i], dlcs[i], flags[i] = t, fid, len(payload), flag
        data[i] = np.frombuffer(bytes(payload).ljust(8, b"\0"), dtype=np.uint8)
    return times, ids, dlcs, flags, data, n


def test_flag_constants_are_the_queue_bits():
    assert (ingest.EXTENDED, ingest.FD, ingest.ERROR, ingest.REMOTE) == tuple(int(f) for f in ingest.FLAG)
    assert len({ingest.EXTENDED, ingest.FD, ingest.ERROR, ingest.REMOTE}) == 4


def test_queue_frames_gives_the_outputs_of_handle_frame():
    one_by_one, batched = Estimator(PAPER), Estimator(PAPER)
    for t, frames in _traffic(300):
        _handle(one_by_one, t, frames)
        batched.queue_frames(*_batch(t, frames))
        assert one_by_one.run_cycle(t) == batched.run_cycle(t)
        np.testing.assert_array_equal(one_by_one.outputs, batched.outputs)
    assert one_by_one.status == batched.status
    assert batched.status["unknown_frames"] > 0 and batched.status["fd_frames"] > 0  # the odd frames got in
    assert batched.status["error_frames"] > 0 and batched.status["dlc_errors"] > 0
    odd_cycles = len(range(3, 300, 7))  # an unreadable FD / short frame takes a counter value: the next IMU
    assert batched.status["accepted_frames"] == 300 * 10 - 2 * odd_cycles  # and STEERING frames are a jump


def test_queue_frames_after_handle_frame_appends_and_counts_the_overflow_as_handle_frame_does():
    one_by_one, batched = Estimator(PAPER), Estimator(PAPER)
    t, frames = _traffic(1)[0]
    flood = frames * (QUEUE_CAPACITY // len(frames) + 2)  # more than one cycle's queue holds
    _handle(one_by_one, t, frames[:3])
    _handle(batched, t, frames[:3])
    _handle(one_by_one, t, flood)
    batched.queue_frames(*_batch(t, flood[:1000]))
    batched.queue_frames(*_batch(t, flood[1000:]))
    dropped = 3 + len(flood) - QUEUE_CAPACITY
    assert one_by_one.status["dropped_frames"] == batched.status["dropped_frames"] == dropped
    assert one_by_one.run_cycle(t) == batched.run_cycle(t)
    assert one_by_one.status == batched.status
    batched.queue_frames(*_batch(t, flood[:5]))  # the next cycle's queue starts empty again
    batched.run_cycle(t + 0.01)
    assert batched.status["dropped_frames"] == dropped


def test_ingest_is_in_the_cache_digest():
    import estimator.core  # noqa: F401  (imports the ingest)

    assert "estimator.ingest" in {d.py_func.__module__ for d in kernelcache.loaded_dispatchers()}
    assert "estimator.ingest" in kernelcache.JITTED_MODULES


_SECOND_PROCESS = """
import json, numpy as np
from estimator import config
from estimator.core import Estimator, held_cycle_kernel, hold_arguments, log_kernel
e = Estimator(config.default())
e.run_cycle(0.0)
e.run_log(np.array([0.0, 0.02]), np.array([0x555, 0x555]), np.array([8, 8]), np.zeros((2, 8), dtype=np.uint8))
print(json.dumps({f.__name__: [sum(f.stats.cache_hits.values()), sum(f.stats.cache_misses.values())]
                  for f in (hold_arguments, held_cycle_kernel, log_kernel)}))
"""


def test_a_second_process_loads_the_named_tuple_kernels_from_the_cache():
    first = subprocess.run([sys.executable, "-c", _SECOND_PROCESS], capture_output=True, text=True, timeout=600,
                           env=os.environ.copy())
    assert first.returncode == 0, first.stderr  # compiles (or loads) and saves
    second = subprocess.run([sys.executable, "-c", _SECOND_PROCESS], capture_output=True, text=True, timeout=600,
                            env=os.environ.copy())
    assert second.returncode == 0, second.stderr
    stats = json.loads(second.stdout.strip().splitlines()[-1])
    assert stats == {"hold_arguments": [1, 0], "held_cycle_kernel": [1, 0], "log_kernel": [1, 0]}, stats


# ------------------------------------------------------------------ input-intrusion checks, on the ingest directly

CODEC = load_codec()
STEERING = INPUT_NAMES.index("STEERING")
CYCLE_S = 0.01


class Ingest:
    """check_frames and intrusion_masks on their own, one call per 10 ms cycle, for one configuration."""

    def __init__(self, cfg=RATE_CHECKED):
        self.layout = ingest.input_layout(cfg, CODEC)
        self.tracking = ingest.new_tracking(len(INPUT_NAMES), len(CODEC.output_ids))
        self.inputs = np.zeros(N_INPUTS)
        self.kit = InputFrames()

    def steering(self, counter: int) -> tuple[int, bytes]:
        return self.kit.frame("STEERING", {"STEER_WHEEL_ANGLE": 10.0}, counter % 16)

    def cycle(self, t: float, frames) -> tuple[int, int]:
        """frames [(t_frame [s], id, data, flags)] into one check_frames call at cycle time t; the masks after."""
        n = len(frames)
        batch = ingest.Frames(np.array([f[0] for f in frames], dtype=np.float64).reshape(n),
                              np.array([f[1] for f in frames], dtype=np.int64).reshape(n),
                              np.array([len(f[2]) for f in frames], dtype=np.int64).reshape(n),
                              np.array([f[3] for f in frames], dtype=np.int64).reshape(n),
                              np.array([np.frombuffer(f[2], dtype=np.uint8) for f in frames],
                                       dtype=np.uint8).reshape(n, 8))
        ingest.check_frames(t, batch, 0, n, self.layout, self.tracking, self.inputs)
        return ingest.intrusion_masks(t, self.tracking)

    def run(self, stream, seconds: float, t0: float = 0.0) -> list[tuple[float, int, int, int]]:
        """stream: time-sorted [(t [s], id, data)]; per cycle (t, input mask, output mask, accepted frames)."""
        out, i = [], 0
        for k in range(1, int(round(seconds / CYCLE_S)) + 1):
            t = t0 + k * CYCLE_S
            frames = []
            while i < len(stream) and stream[i][0] <= t + 1e-9:
                frames.append((*stream[i], 0))
                i += 1
            masks = self.cycle(t, frames)
            out.append((t, *masks, int(self.tracking.counters[ingest.CNT.ACCEPTED_FRAMES])))
        return out

    def count(self, name: str) -> int:
        return int(self.tracking.counters[ingest.CNT[name]])


def _sender(ingest_: Ingest, rate_hz: float, seconds: float, t0: float = 0.0, first_counter: int = 0):
    """One STEERING sender at rate_hz [Hz] with consecutive counters, from t0 [s] for seconds [s]."""
    return [(t0 + (k + 0.5) / rate_hz, *ingest_.steering(first_counter + k)) for k in range(int(seconds * rate_hz))]


def _flagged(records, bit: int, mask_index: int = 1) -> list[float]:
    return [r[0] for r in records if r[mask_index] >> bit & 1]


def test_rate_check_flags_an_input_at_1_5x_its_dbc_rate_not_at_1_4x_and_clears_after_the_hold():
    for rate_hz in (100.0, 140.0):  # the DBC rate, and below the 1.5x limit: never flagged, every frame used
        below = Ingest()
        records = below.run(_sender(below, rate_hz, 5.0), 5.0)
        assert _flagged(records, STEERING) == [] and below.count("ACCEPTED_FRAMES") == int(5 * rate_hz), rate_hz
    fast = Ingest()
    stream = _sender(fast, 160.0, 3.0)  # 1.6x: one sender too fast (its counters consecutive, E2E is happy)
    stream += _sender(fast, 100.0, 3.0, t0=3.0, first_counter=len(stream))  # then its DBC rate again
    records = fast.run(stream, 6.0)
    flagged = _flagged(records, STEERING)
    assert 0.5 < flagged[0] < 3.0 and flagged[-1] < 3.0 + 1.6  # the rate decays to 1.5x, then the 1 s hold
    assert flagged == [r[0] for r in records if flagged[0] <= r[0] <= flagged[-1]]  # it stood throughout
    assert fast.count("RATE_DETECTIONS") > 0 and fast.count("INTERLEAVE_DETECTIONS") == 0
    accepted = {round(r[0], 2): r[3] for r in records}
    first, last = round(flagged[0], 2), round(flagged[-1], 2)
    assert accepted[round(first + 0.5, 2)] == accepted[first]  # not used while flagged
    assert fast.count("INTRUSION_FRAMES") > 0
    assert accepted[6.0] > accepted[round(last + 0.01, 2)]  # used again after it cleared


def _interleaved(ingest_: Ingest, seconds: float, counters_b, t0: float = 0.0):
    """The ECU's STEERING frames (counters 0, 1, 2 ...) at 50 Hz, and a second sender's between them with the
    counters counters_b(k): the ID's total rate stays its DBC rate."""
    stream = []
    for k in range(int(seconds * 50)):
        stream.append((t0 + 0.02 * k + 0.005, *ingest_.steering(k)))
        stream.append((t0 + 0.02 * k + 0.015, *ingest_.steering(counters_b(k))))
    return stream


def test_interleaved_counters_flag_a_second_sender_but_not_a_stuck_counter_a_jump_a_repeat_or_a_babble():
    cases = {"two sequences": lambda k: k + 8,
             "copied counter, +1/0": lambda k: k + 1,  # the ECU's next counter, sent just before the ECU's
             "a step behind, -1/+2": lambda k: k - 1}
    for name, counters_b in cases.items():
        attacked = Ingest()
        stream = _interleaved(attacked, 2.0, counters_b)
        stream += [(2.0 + (k + 0.5) / 100.0, *attacked.steering(200 + k)) for k in range(300)]  # the ECU alone
        records = attacked.run(stream, 5.0)
        flagged = _flagged(records, STEERING)
        assert flagged and flagged[0] < 0.3 and 2.9 < flagged[-1] < 3.2, name  # within 0.3 s; 1 s hold
        assert attacked.count("INTERLEAVE_DETECTIONS") > 0 and attacked.count("RATE_DETECTIONS") == 0, name
    ordinary = Ingest()
    counters = list(range(40)) + [39] * 10 + list(range(40, 60)) + list(range(64, 100))  # stuck, then a jump
    for k in range(100, 500):
        counters += [k, k] if k % 50 == 0 else [k]  # a repeated frame every 0.5 s
    for k in range(500, 510):
        counters += [k] + [499] * 3  # an old frame repeated between the live ones
    for k in range(510, 515):
        counters += [k] * 40  # a babbling ECU repeating each of its frames (firmware_sim's 4 kHz flood)
    stream = [(0.005 + 0.01 * k, *ordinary.steering(c)) for k, c in enumerate(counters)]
    records = ordinary.run(stream, stream[-1][0] + 0.01)
    assert _flagged(records, STEERING) == [] and ordinary.count("INTERLEAVE_DETECTIONS") == 0
    assert ordinary.count("COUNTER_ERRORS") > 10  # what E2E rejects, it still rejects


def test_a_frame_on_an_output_id_flags_that_output_for_the_hold():
    probe = Ingest()
    foreign = [(1.0, 0x302, bytes(8))]  # EST_STATUS (output 2)
    records = probe.run(foreign + [(1.5, 0x302, bytes(8))], 3.0)
    flagged = _flagged(records, 2, mask_index=2)
    assert flagged[0] == 1.0 and round(flagged[-1], 2) == 2.49  # 1 s after the last of them
    assert all(r[2] in (0, 1 << 2) for r in records) and all(r[1] == 0 for r in records)
    assert probe.count("FOREIGN_OUTPUT_FRAMES") == 2 and probe.count("UNKNOWN_FRAMES") == 0
    extended = Ingest()  # a 29-bit ID 0x302 is not the estimator's frame
    assert extended.cycle(1.0, [(1.0, 0x302, bytes(8), ingest.EXTENDED)]) == (0, 0)
    assert extended.count("UNKNOWN_FRAMES") == 1


def test_an_intrusion_check_set_to_zero_is_off():
    no_rate = Ingest(PAPER.with_values("estimator", intrusion_rate_factor=0.0))
    records = no_rate.run(_sender(no_rate, 300.0, 2.0), 2.0)
    assert _flagged(records, STEERING) == [] and no_rate.count("ACCEPTED_FRAMES") == 600
    no_interleave = Ingest(RATE_CHECKED.with_values("estimator", intrusion_interleaved_counters=0))
    records = no_interleave.run(_interleaved(no_interleave, 2.0, lambda k: k + 8), 2.0)
    assert _flagged(records, STEERING) == [] and no_interleave.count("COUNTER_ERRORS") > 0
