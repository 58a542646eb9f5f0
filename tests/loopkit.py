"""Test harness: the real daemon loop on a python-can virtual channel, paced by a simulated clock.

The daemon's clock/sleep are the harness's: ``sleep(d)`` collects the frames the daemon sent, advances the
simulated time by d and puts the next cycle's input frames on the bus (from ``traffic(cycle, t)``). Nothing
of the code under test is replaced: the loop, the link, the codec and the kernels all run for real.
"""
from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import can
import numpy as np

from estimator import config as config_module
from estimator.bus import CanLink
from estimator.codec import load_codec
from estimator.core import Estimator
from estimator.daemon import Daemon
from estimator.sdnotify import Notifier
from framekit import ESTIMATOR, INPUT_NAMES, InputFrames, cornering_values, output_crc_ok

_channels = itertools.count()
OUTPUT_IDS = (768, 769, 770, 771)  # EST_STIFFNESS, EST_SIDESLIP, EST_STATUS, EST_DIAG


def messages(frames) -> list[can.Message]:
    return [can.Message(arbitration_id=fid, data=data, is_extended_id=False) for fid, data in frames]


@dataclass
class Record:
    """What one cycle produced."""

    t: float
    frames: list  # [(id, bytes)] the daemon sent
    outputs: np.ndarray
    inputs: np.ndarray
    status: dict
    decoded: dict = field(default_factory=dict)  # name -> cantools decode


class VirtualCar:
    """The daemon on its own virtual channel; the test plays the car (see the module docstring)."""

    def __init__(self, cfg: config_module.Config | None = None, *, traffic=None, events=None, environ=None,
                 state_file=None):
        self.cfg = cfg or config_module.default()
        channel = f"virtualcar-{next(_channels)}"
        self.t = 1000.0
        self.car = can.Bus(interface="virtual", channel=channel)
        self.estimator = Estimator(self.cfg)
        codec = load_codec()  # the inputs and the EST_* IDs, as `estimator run` builds its link (build_link)
        self.link = CanLink("virtual", channel, codec.input_ids, monitor_ids=codec.output_ids, clock=self.clock)
        self.link.open(required=True)
        self.daemon = Daemon(self.cfg, self.estimator, self.link, Notifier(environ or {}), state_file=state_file,
                             clock=self.clock, sleep=self.sleep)
        self.kit = InputFrames()
        self.traffic = traffic or self.cornering
        self.events = events or {}
        self.cycle = 0
        self.records: list[Record] = []

    # the car side
    def cornering(self, cycle: int, t: float) -> list[can.Message]:
        return messages(self.kit.all(cornering_values(25.0, 40.0, cycle * self.cfg.period_s)))

    def clock(self) -> float:
        return self.t

    def sleep(self, delay: float) -> None:
        self._collect()
        self.t += delay
        self.cycle += 1
        self._send()

    def _send(self) -> None:
        event = self.events.get(self.cycle)
        if event is not None:
            event(self)
        for message in self.traffic(self.cycle, self.t):
            self.car.send(message)

    def _collect(self) -> None:
        frames = []
        while (message := self.car.recv(0.0)) is not None:
            frames.append((message.arbitration_id, bytes(message.data)))
        self.records.append(Record(self.t, frames, self.estimator.outputs.copy(), self.estimator.inputs.copy(),
                                   self.estimator.status))

    def run(self, cycles: int) -> list[Record]:
        self._send()
        exit_code = self.daemon.run(max_cycles=cycles)
        assert exit_code == 0
        if len(self.records) < cycles:
            self._collect()
        self.car.shutdown()
        for record in self.records:
            record.decoded = {ESTIMATOR.get_message_by_frame_id(fid).name: ESTIMATOR.decode_message(fid, data,
                                                                                            decode_choices=False)
                              for fid, data in record.frames}
        return self.records


def assert_healthy_outputs(records: list[Record]) -> None:
    """Every cycle: the 4 EST_* frames, CHECKSUM valid, COUNTER +1 mod 16, finite in-range values."""
    previous = None
    for k, record in enumerate(records):
        ids = [fid for fid, _ in record.frames]
        assert ids == list(OUTPUT_IDS), f"cycle {k}: sent {ids}"
        assert np.all(np.isfinite(record.outputs)), f"cycle {k}: non-finite outputs {record.outputs}"
        counters = []
        for fid, data in record.frames:
            assert len(data) == 8
            assert output_crc_ok(fid, data), f"cycle {k}: bad CHECKSUM on 0x{fid:X}"
            counters.append(data[1] & 0xF)
            message = ESTIMATOR.get_message_by_frame_id(fid)
            for signal in message.signals:
                value = record.decoded[message.name][signal.name]
                assert math.isfinite(value) and signal.minimum <= value <= signal.maximum, (k, signal.name, value)
        if previous is not None:
            assert counters == [(c + 1) % 16 for c in previous], f"cycle {k}: counters {previous} -> {counters}"
        previous = counters


def status_of(record: Record) -> dict:
    return record.decoded["EST_STATUS"]


def bit(name: str) -> int:
    return 1 << INPUT_NAMES.index(name)


def replay_traffic(frames, period_s: float):
    """traffic(cycle, t) that sends the (time-sorted, t=0-based) frames due by cycle * period_s."""
    position = [0]

    def traffic(cycle, t):
        out, limit, i = [], cycle * period_s + 1e-9, position[0]
        while i < len(frames) and frames[i].timestamp <= limit:
            out.append(frames[i])
            i += 1
        position[0] = i
        return out
    return traffic


def run_simulation(result) -> tuple[VirtualCar, list[Record]]:
    """Every frame of a firmware_sim result through a default VirtualCar, one cycle per period to its end."""
    car = VirtualCar()
    car.traffic = replay_traffic(result.frames, car.cfg.period_s)
    return car, car.run(int(result.truth["t"][-1] / car.cfg.period_s))
