"""Replay throughput: cycles per second of decode + estimate + encode (``Estimator.run_log``) from a
pre-parsed log, and, for reference, file to file (read the candump log, replay, write the output log)."""
from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from estimator import config, logio

TILES = 8  # the 13 s road-change run, repeated: ~104 s of driving, ~10,400 cycles


def bench_log() -> logio.FrameLog:
    """A firmware_sim road change (dry lane change, wet lane change), tiled end to end on one clock."""
    from firmware_sim import simulate

    from estimator.replay import input_lengths

    one = logio.frames_from_messages(simulate("road_change", seed=0).frames, expected_dlc=input_lengths())
    span = float(one.timestamps[-1]) + 0.01
    return logio.FrameLog(
        path="<road_change x8>",
        timestamps=np.concatenate([one.timestamps + k * span for k in range(TILES)]),
        ids=np.tile(one.ids, TILES), dlcs=np.tile(one.dlcs, TILES), data=np.tile(one.data, (TILES, 1)),
        flags=np.tile(one.flags, TILES), lines=np.arange(1, TILES * len(one) + 1), channel=one.channel)


def run(quick: bool = False) -> dict[str, float]:
    from estimator.codec import load_codec
    from estimator.core import Estimator
    from estimator.replay import core_flags, replay

    cfg = config.default()
    codec = load_codec()
    frames = bench_log()
    ids, dlcs, flags = frames.ids.astype(np.int64), frames.dlcs.astype(np.int64), core_flags(frames.flags)
    Estimator(cfg, codec).run_log(frames.timestamps, ids, dlcs, frames.data, flags)  # load the compiled kernels
    rates = []
    for _ in range(3 if quick else 7):
        estimator = Estimator(cfg, codec)
        started = time.perf_counter()
        _, _, _, outputs = estimator.run_log(frames.timestamps, ids, dlcs, frames.data, flags)
        rates.append(outputs.shape[0] / (time.perf_counter() - started))
    with tempfile.TemporaryDirectory() as tmp:
        source, target = Path(tmp) / "in.log", Path(tmp) / "out.log"
        logio.write_candump(source, frames.timestamps, frames.ids, frames.data, is_rx=True, channel=frames.channel)
        file_rates = []
        for _ in range(1 if quick else 3):
            started = time.perf_counter()
            result = replay(source, cfg, output=target, progress=False)
            file_rates.append(result.cycles / (time.perf_counter() - started))
    return {"replay_cycles_per_s": statistics.median(rates), "replay_file_cycles_per_s": statistics.median(file_rates)}
