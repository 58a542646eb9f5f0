"""The frame checks in estimator/ingest.py, the batch queue (Estimator.queue_frames) and the named-tuple kernel
arguments: the same outputs as frame-by-frame queueing, overflow counted, and the kernels loaded from numba's cache
by a second process."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np

from estimator import config, ingest, kernelcache
from estimator.core import QUEUE_CAPACITY, Estimator
from framekit import ID, InputFrames, cornering_values

PAPER = config.default().with_mode("paper")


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
from estimator.core import Estimator, cycle_kernel, log_kernel
e = Estimator(config.default())
e.run_cycle(0.0)
e.run_log(np.array([0.0, 0.02]), np.array([0x555, 0x555]), np.array([8, 8]), np.zeros((2, 8), dtype=np.uint8))
print(json.dumps({f.__name__: [sum(f.stats.cache_hits.values()), sum(f.stats.cache_misses.values())]
                  for f in (cycle_kernel, log_kernel)}))
"""


def test_a_second_process_loads_the_named_tuple_kernels_from_the_cache():
    first = subprocess.run([sys.executable, "-c", _SECOND_PROCESS], capture_output=True, text=True, timeout=600,
                           env=os.environ.copy())
    assert first.returncode == 0, first.stderr  # compiles (or loads) and saves
    second = subprocess.run([sys.executable, "-c", _SECOND_PROCESS], capture_output=True, text=True, timeout=600,
                            env=os.environ.copy())
    assert second.returncode == 0, second.stderr
    stats = json.loads(second.stdout.strip().splitlines()[-1])
    assert stats == {"cycle_kernel": [1, 0], "log_kernel": [1, 0]}, stats
