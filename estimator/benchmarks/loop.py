"""Daemon-cycle benchmark on python-can's virtual bus, in one process: 15 frames in, 4 frames out per cycle.

The 15 frames of a cycle are the 10 input messages at their DBC rate and 5 frames of other ECUs (IDs the daemon
does not read: the link receives and drops them, as the kernel filters would on SocketCAN).

An absolute figure here mostly measures python-can and the machine, so each comes with a floor measured in the
same run, side by side: python-can alone moving the same frames (a plain virtual bus on a channel of its own,
with its own car; issue 12). ``estimator bench`` derives the differences (``cycle_overhead_us``, ``*_excess``).

Figures (see ``estimator bench``):

* ``cycle_us``: median back-to-back cycle of the real loop body (``Daemon.cycle``: drain 15 frames from the
  virtual bus, the one jitted estimator call, send 4 frames); the car side sends and drains outside the timing.
* ``bus_floor_us``: median of the same 15 receives (``recv(0.0)`` until empty) and 4 sends of prebuilt
  messages on a plain python-can virtual bus, nothing else; timed interleaved with ``cycle_us`` (alternating
  which goes first), so both see the same machine.
* ``naive_cycle_us``: the same cycle with cantools ``decode_message``/``encode_message``, the library CRC and a
  Python E2E/timeout check around the same jitted ``cycle_step``.
* ``cpu_pct_100hz``: CPU time of the loop thread over wall time, paced at 100 Hz (the car's work excluded);
  ``cpu_pct_100hz_floor``: the same for a loop that only sleeps to the same deadlines and moves the same frames
  with python-can. Medians of interleaved repeats (daemon, floor, floor, daemon, ...).
* ``miss_pct_1khz``: overruns (deadlines missed) per 100 cycles of the real loop paced at 1 kHz;
  ``miss_pct_1khz_floor``: the same for the sleep-only loop. Medians of interleaved repeats.
"""
from __future__ import annotations

import gc
import itertools
import math
import statistics
import time
from typing import NamedTuple

import can
import numpy as np
from cantools.autosar.end_to_end import compute_profile2_crc

from estimator import config as config_module
from estimator.bus import CanLink
from estimator.codec import INPUT_CONTRACT, OUTPUT_CONTRACT, STATUS, UNIT_TO_SI, load_codec
from estimator.core import Estimator
from estimator.daemon import Daemon, reduce_timer_slack
from estimator.kernels import step
from estimator.kernels.slots import FIRST_OK_SLOT, IN, INPUT_MESSAGES, N_INPUTS, N_OUTPUTS, P
from estimator.sdnotify import Notifier

# per 10 ms cycle: the 10 input messages at their DBC rate (every one 10 ms: one more of an ID would be a second
# sender, flagged by the intrusion checks of issue 12) and 5 frames of other ECUs that the link receives and drops
# (on SocketCAN the kernel filters drop them; the virtual bus delivers them)
FOREIGN_IDS = (0x400, 0x401, 0x402, 0x403, 0x404)  # in neither DBC
FRAMES_PER_CYCLE = len(INPUT_MESSAGES) + len(FOREIGN_IDS)  # 15
FRAMES_OUT = len(OUTPUT_CONTRACT)  # EST_STIFFNESS, EST_SIDESLIP, EST_STATUS, EST_DIAG
_channels = itertools.count()


def _input_batches(codec, n_batches: int = 16) -> list[list[can.Message]]:
    """Valid E2E-protected frames of steady cornering, one per input message and batch, counters consecutive,
    then the foreign frames: FRAMES_PER_CYCLE per batch."""
    db = codec.vehicle_db
    assert not set(FOREIGN_IDS) & (set(codec.input_ids) | set(codec.output_ids))
    values = {f"MOTOR_{w}": {"MOTOR_TORQUE": 40.0, "MOTOR_CURRENT": 26.0, "WHEEL_SPEED": 83.3}
              for w in ("FL", "FR", "RL", "RR")}
    values.update({f"TIRE_{w}": {"FY": 1500.0, "FZ": 2800.0} for w in ("FL", "FR", "RL", "RR")})
    values["STEERING"] = {"STEER_WHEEL_ANGLE": 30.0}
    values["IMU"] = {"YAW_RATE": 10.0, "LAT_ACCEL": 4.0, "LONG_ACCEL": 0.1}
    counters = dict.fromkeys(INPUT_MESSAGES, 0)
    batches = []
    for _ in range(n_batches):  # 16 batches: every counter sequence wraps back to where it started
        batch = []
        for name in INPUT_MESSAGES:
            message = db.get_message_by_name(name)
            data = bytearray(message.encode({"CHECKSUM": 0, "COUNTER": counters[name], **values[name]}))
            data[0] = compute_profile2_crc(bytes(data), message.frame_id & 0xFF)
            counters[name] = (counters[name] + 1) % 16
            batch.append(can.Message(arbitration_id=message.frame_id, data=data, is_extended_id=False))
        batch.extend(can.Message(arbitration_id=frame_id, data=bytes(8), is_extended_id=False)
                     for frame_id in FOREIGN_IDS)
        batches.append(batch)
    assert all(len(b) == FRAMES_PER_CYCLE for b in batches)
    return batches


class _Car:
    """The car's side of one virtual channel: sends the input frames, takes the outputs (not the loop's work)."""

    def __init__(self, codec):
        self.channel = f"bench-loop-{next(_channels)}"
        self.car = can.Bus(interface="virtual", channel=self.channel)
        self.batches = _input_batches(codec)
        self._next = itertools.cycle(self.batches)

    def feed(self) -> None:
        for message in next(self._next):
            self.car.send(message)

    def drain_car(self) -> int:
        count = 0
        while self.car.recv(0.0) is not None:
            count += 1
        return count


class _Bench(_Car):
    """A car bus and the daemon's link on one virtual channel.

    ``simulated``: the link's clock is ``self.now`` (set by the caller to each cycle's time), so the back-to-back
    benches stamp their frames at the cycle times they pass (k x 10 ms), not at the real time they run at.
    """

    def __init__(self, rate_hz: float = 100.0, *, simulated: bool = False):
        self.cfg = config_module.default().with_values("estimator", rate_hz=rate_hz)
        self.codec = load_codec()
        super().__init__(self.codec)
        self.now = 0.0
        clock = {"clock": lambda: self.now} if simulated else {}
        self.link = CanLink("virtual", self.channel, self.codec.input_ids, monitor_ids=self.codec.output_ids,
                            **clock)  # as `estimator run` builds it
        self.link.open(required=True)
        self.estimator = Estimator(self.cfg, self.codec)
        self.daemon = Daemon(self.cfg, self.estimator, self.link, Notifier({}))

    def counts(self) -> tuple[int, int]:
        return self.daemon.cycles, self.daemon.overruns

    def set_sleep(self, sleep) -> None:
        self.daemon._sleep = sleep

    def run(self, max_cycles: int) -> None:
        self.daemon.run(max_cycles=max_cycles)  # closes the link

    def close(self) -> None:
        self.link.close()
        self.car.shutdown()


class _Floor(_Car):
    """python-can alone: a car bus and one plain virtual bus on a channel of their own, the same frames moved.

    ``cycle`` is the bus floor: receive until the queue is empty (the 15 frames and the empty ``recv`` that ends
    every drain), then send the 4 output frames, prebuilt. ``run`` is the sleep-only loop: the daemon's schedule
    (absolute deadlines, a late cycle's missed deadlines counted and skipped) around nothing but ``cycle``.
    """

    def __init__(self, codec, rate_hz: float = 100.0):
        super().__init__(codec)
        self.period = 1.0 / rate_hz
        self.bus = can.Bus(interface="virtual", channel=self.channel)
        self.outputs = [can.Message(arbitration_id=frame_id, data=bytes(8), is_extended_id=False)
                        for frame_id in codec.output_ids]
        for message in self.outputs:  # bytes payloads, as CanLink.send gives them on the virtual bus (a bytearray
            message.data = bytes(8)  # costs the virtual bus's deepcopy ~4.5 us more per frame)
        self.cycles = 0
        self.overruns = 0
        self._sleep = time.sleep

    def cycle(self) -> int:
        recv, count = self.bus.recv, 0
        while recv(0.0) is not None:
            count += 1
        send = self.bus.send
        for message in self.outputs:
            send(message, timeout=0.0)
        return count

    def counts(self) -> tuple[int, int]:
        return self.cycles, self.overruns

    def set_sleep(self, sleep) -> None:
        self._sleep = sleep

    def run(self, max_cycles: int) -> None:
        clock, period = time.monotonic, self.period
        next_deadline = clock()
        gc.collect()
        gc.freeze()  # as the daemon does before its loop
        while self.cycles < max_cycles:
            self.cycle()
            self.cycles += 1
            next_deadline += period
            end = clock()
            if end > next_deadline:
                missed = int(math.floor((end - next_deadline) / period)) + 1
                self.overruns += missed
                next_deadline += missed * period
            delay = next_deadline - clock()
            if delay > 0.0:
                self._sleep(delay)

    def close(self) -> None:
        self.bus.shutdown()
        self.car.shutdown()


def _median_us(samples: list[int]) -> float:
    return statistics.median(samples) / 1000.0


def hot_cycle_and_floor_us(iterations: int) -> tuple[float, float]:
    """Medians of Daemon.cycle (drain 15, one jitted call, send 4) and of the bus floor, timed interleaved."""
    bench = _Bench(simulated=True)
    floor = _Floor(bench.codec)
    try:
        cycle, bare = [], []
        clock = time.perf_counter_ns
        for k in range(iterations + 50):
            bench.feed()
            floor.feed()
            for daemon_first in ((True, False) if k % 2 == 0 else (False, True)):
                if daemon_first:
                    bench.now = k * 0.01
                    start = clock()
                    bench.daemon.cycle(bench.now)
                    cycle.append(clock() - start)
                else:
                    start = clock()
                    received = floor.cycle()
                    bare.append(clock() - start)
            if bench.drain_car() != FRAMES_OUT or floor.drain_car() != FRAMES_OUT:
                raise RuntimeError(f"the benchmark cycle did not send its {FRAMES_OUT} frames")
            if received != FRAMES_PER_CYCLE:
                raise RuntimeError(f"the bus floor received {received} frames, not {FRAMES_PER_CYCLE}")
        if bench.estimator.status["e2e_errors"] or bench.estimator.status["timeout_mask"]:
            raise RuntimeError(f"benchmark traffic was not clean: {bench.estimator.summary()}")
        return _median_us(cycle[50:]), _median_us(bare[50:])
    finally:
        bench.close()
        floor.close()


class _NaiveCycle:
    """The same cycle written with cantools decode_message/encode_message and Python checks."""

    def __init__(self, bench: _Bench):
        self.bench = bench
        codec = bench.codec
        self.vehicle_db, self.estimator_db = codec.vehicle_db, codec.estimator_db
        self.params = bench.cfg.to_params()
        self.state = step.new_state(self.params)
        self.inputs = np.zeros(N_INPUTS)
        self.outputs = np.zeros(N_OUTPUTS)
        self.index = {fid: m for m, fid in enumerate(codec.input_ids)}
        self.contract = {codec.input_ids[m]: INPUT_CONTRACT[name] for m, name in enumerate(INPUT_MESSAGES)}
        self.last_counter = dict.fromkeys(codec.input_ids, None)
        self.last_good = dict.fromkeys(codec.input_ids, -math.inf)
        self.timeouts = codec.timeouts_s(bench.cfg.estimator.timeout_factor)
        self.out_counter = 0
        self.last_t = None
        self.e2e_errors = 0

    def _handle(self, t: float, message: can.Message) -> None:
        fid = message.arbitration_id
        data = bytes(message.data)
        if fid not in self.index or len(data) != 8 or compute_profile2_crc(data, fid & 0xFF) != data[0]:
            self.e2e_errors += 1
            return
        decoded = self.vehicle_db.decode_message(fid, data, decode_choices=False)
        last = self.last_counter[fid]
        self.last_counter[fid] = decoded["COUNTER"]
        if last is not None and (decoded["COUNTER"] - last) % 16 != 1:
            self.e2e_errors += 1
            return
        for signal, slot, _si, *_ok in self.contract[fid]:
            unit = self.vehicle_db.get_message_by_frame_id(fid).get_signal_by_name(signal).unit
            self.inputs[slot] = decoded[signal] * UNIT_TO_SI[unit][1]
        self.last_good[fid] = t

    def cycle(self, t: float) -> None:
        link = self.bench.link
        link.drain(lambda _stamp, message: self._handle(t, message), 4096)
        for m, fid in enumerate(self.index):
            self.inputs[FIRST_OK_SLOT + m] = 1.0 if t - self.last_good[fid] <= self.timeouts[m] else 0.0
        self.inputs[IN.TORQUE_OK_FL:IN.TORQUE_OK_RR + 1] = 1.0
        self.inputs[IN.DT] = self.params[P.DT] if self.last_t is None else t - self.last_t
        self.last_t = t
        step.cycle_step(self.params, self.inputs, self.state, self.outputs)
        status = {STATUS.MODE: self.params[P.MODE], STATUS.E2E_ERRORS: min(self.e2e_errors, 4095)}
        frames = []
        for name, signals in OUTPUT_CONTRACT.items():
            message = self.estimator_db.get_message_by_name(name)
            values = {"CHECKSUM": 0, "COUNTER": self.out_counter}
            for signal, slot, si_unit in signals:
                sig = message.get_signal_by_name(signal)
                value = self.outputs[slot] if slot < N_OUTPUTS else status.get(STATUS(slot - N_OUTPUTS), 0.0)
                value = value / UNIT_TO_SI[sig.unit or ""][1]
                values[signal] = min(max(value, sig.minimum), sig.maximum)
            data = bytearray(message.encode(values))
            data[0] = compute_profile2_crc(bytes(data), message.frame_id & 0xFF)
            frames.append((message.frame_id, bytes(data)))
        self.out_counter = (self.out_counter + 1) % 16
        link.send(frames)


def naive_cycle_us(iterations: int) -> float:
    bench = _Bench(simulated=True)
    naive = _NaiveCycle(bench)
    try:
        samples = []
        for k in range(iterations + 50):
            bench.feed()
            bench.now = k * 0.01
            start = time.perf_counter_ns()
            naive.cycle(bench.now)
            samples.append(time.perf_counter_ns() - start)
            if bench.drain_car() != FRAMES_OUT:
                raise RuntimeError(f"the naive cycle did not send its {FRAMES_OUT} frames")
        if naive.e2e_errors:
            raise RuntimeError("naive benchmark traffic was not clean")
        return _median_us(samples[50:])
    finally:
        bench.close()


def _paced(loop: _Bench | _Floor, rate_hz: float, duration_s: float, feed_every: int) -> tuple[float, float]:
    """Run a loop (the daemon's or the sleep-only one) paced at rate_hz; returns (CPU % of the loop's work,
    missed-deadline %).

    Both are taken over the steady state: from the first sleep (after start-up and the first cycle) on.
    """
    excluded = [0.0]
    start = {}
    calls = itertools.count()

    def sleep(delay: float) -> None:
        # the car's work (sending the next frames, taking the outputs) is another ECU's: not the loop's CPU
        begin = time.thread_time()
        if not start:
            cycles, overruns = loop.counts()
            start.update(wall=time.monotonic(), cpu=begin, overruns=overruns, cycles=cycles)
        if next(calls) % feed_every == 0:
            loop.feed()
        loop.drain_car()
        car_work = time.thread_time() - begin
        excluded[0] += car_work
        time.sleep(max(0.0, delay - car_work))

    loop.set_sleep(sleep)
    try:
        loop.feed()
        loop.run(max_cycles=int(duration_s * rate_hz) + 1)
        if not start:
            raise RuntimeError(f"no cycle of the {rate_hz:g} Hz loop ended before its deadline")
        wall = time.monotonic() - start["wall"]
        cpu = time.thread_time() - start["cpu"] - excluded[0]
        cycles, overruns = loop.counts()
        return 100.0 * cpu / wall, 100.0 * (overruns - start["overruns"]) / max(1, cycles - start["cycles"])
    finally:
        loop.close()


def side_by_side(rate_hz: float, duration_s: float, feed_every: int,
                 repeats: int) -> dict[str, list[tuple[float, float]]]:
    """Interleaved paced runs of the daemon and of the sleep-only loop (daemon, floor, floor, daemon, ...).

    Returns {"daemon": [(cpu %, miss %), ...], "floor": [...]}, one pair per repeat.
    """
    codec = load_codec()
    runs: dict[str, list[tuple[float, float]]] = {"daemon": [], "floor": []}
    for r in range(repeats):
        for kind in (("daemon", "floor") if r % 2 == 0 else ("floor", "daemon")):
            loop = _Bench(rate_hz) if kind == "daemon" else _Floor(codec, rate_hz)
            runs[kind].append(_paced(loop, rate_hz, duration_s, feed_every))
    return runs


class Sizes(NamedTuple):
    iterations: int  # timed cycles of cycle_us / bus_floor_us / naive_cycle_us (after 50 warm-up ones)
    repeats: int  # paced runs of each loop, interleaved, at each rate
    paced_s: float  # [s] each paced run


SIZES = {False: Sizes(3000, 10, 1.0), True: Sizes(300, 2, 0.5)}  # by quick; short repeats follow the load better


def run(quick: bool = False) -> dict:
    """The loop figures (see the module docstring)."""
    sizes = SIZES[quick]
    reduce_timer_slack()
    Estimator(config_module.default()).run_cycle(0.0)  # load the compiled kernels before timing anything
    at_100hz = side_by_side(100.0, sizes.paced_s, 1, sizes.repeats)
    at_1khz = side_by_side(1000.0, sizes.paced_s, 10, sizes.repeats)
    cycle_us, bus_floor_us = hot_cycle_and_floor_us(sizes.iterations)
    return {"cycle_us": cycle_us, "bus_floor_us": bus_floor_us,
            "naive_cycle_us": naive_cycle_us(sizes.iterations),
            "cpu_pct_100hz": statistics.median([cpu for cpu, _ in at_100hz["daemon"]]),
            "cpu_pct_100hz_floor": statistics.median([cpu for cpu, _ in at_100hz["floor"]]),
            "miss_pct_1khz": statistics.median([miss for _, miss in at_1khz["daemon"]]),
            "miss_pct_1khz_floor": statistics.median([miss for _, miss in at_1khz["floor"]])}
