"""DBC-driven simulated ECUs: one sender per message of ``vehicle.dbc``.

Each ECU samples the plant's sensor channels at its own rate (the DBC ``GenMsgCycleTime``) with a random
phase, adds the sensor model (noise, optional bias/gain), quantises by the DBC scaling (clipped to the
signal range), packs the frame, stamps it ``latency + jitter`` after the sample, and protects it with the
AUTOSAR E2E Profile 2 counter and CRC (cantools' ``compute_profile2_crc``, Data-ID = frame_id & 0xFF).
Faults from :mod:`firmware_sim.faults` are applied per ECU and time window.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import can
import numpy as np
from cantools.autosar.end_to_end import compute_profile2_crc

from .errors import DbcContractError, FaultSpecError
from .faults import Fault
from .plant import S
from .vehicle import VP, Vehicle

WHEELS = ("FL", "FR", "RL", "RR")
E2E_SIGNALS = ("CHECKSUM", "COUNTER")


@dataclass(frozen=True)
class SensorOptions:
    """Whole-run sensor errors (all zero by default): gyro bias [rad/s] and drift (the bias grows by
    ``gyro_drift_rad_s2`` per second from t = 0), lateral-force gain error on all hubs (0.05 = +5 %),
    accelerometer offsets [m/s^2], steering offset at the road wheel [rad] (sent x steering ratio), and an
    extra latency of the IMU / STEERING frames in their own cycles (each frame carries the value sampled
    that many cycles earlier)."""

    gyro_bias_rad_s: float = 0.0
    force_gain_error: float = 0.0
    gyro_drift_rad_s2: float = 0.0
    ay_offset_mps2: float = 0.0
    ax_offset_mps2: float = 0.0
    steer_offset_rad: float = 0.0
    imu_delay_cycles: int = 0
    steering_delay_cycles: int = 0

    def delay_cycles(self, message_name: str) -> int:
        return {"IMU": self.imu_delay_cycles, "STEERING": self.steering_delay_cycles}.get(message_name, 0)


def _wheel_of(message_name: str) -> int | None:
    suffix = message_name.rsplit("_", 1)[-1]
    return WHEELS.index(suffix) if suffix in WHEELS else None


def _unit_factor(unit: str | None) -> float:
    """Conversion from the SI source (rad, rad/s, N, ...) to the DBC unit."""
    return math.degrees(1.0) if unit in ("deg", "deg/s") else 1.0


def signal_source(message_name: str, signal_name: str, sensors: np.ndarray, vehicle: Vehicle,
                  options: SensorOptions, rng: np.random.Generator, sample_t: np.ndarray | None = None) -> np.ndarray:
    """True value plus sensor model for one signal at the sampled plant steps, SI units (``sample_t``: the
    sample times [s], for the gyro drift)."""
    cfg = vehicle.sensors
    w = _wheel_of(message_name)

    def wheel(channel: int) -> np.ndarray:
        if w is None:
            raise DbcContractError(f"{message_name}.{signal_name}: per-wheel signal on a message without a "
                                   f"_FL/_FR/_RL/_RR suffix")
        return sensors[:, channel + w]

    def noise(std) -> np.ndarray:
        return rng.standard_normal(sensors.shape[0]) * std

    if signal_name == "MOTOR_TORQUE":
        v = wheel(S.TORQUE_FL)
        return v + noise(cfg["torque_noise_rel"] * np.abs(v) + cfg["torque_noise_nm"])
    if signal_name == "MOTOR_CURRENT":
        v = wheel(S.TORQUE_FL) / vehicle[VP.MOTOR_KT]
        return v + noise(cfg["current_noise_a"])
    if signal_name == "WHEEL_SPEED":
        return wheel(S.OMEGA_FL) + noise(cfg["wheel_speed_noise_rad_s"])
    if signal_name == "FY":
        v = wheel(S.FY_FL)
        measured = v + noise(cfg["lateral_force_noise_rel"] * np.abs(v) + cfg["lateral_force_noise_n"])
        return measured * (1.0 + options.force_gain_error)
    if signal_name == "FZ":
        v = wheel(S.FZ_FL)
        return v + noise(cfg["vertical_force_noise_rel"] * np.abs(v) + cfg["vertical_force_noise_n"])
    if signal_name == "STEER_WHEEL_ANGLE":  # noise at the road wheel, sent via the steering ratio
        return (sensors[:, S.STEER] + options.steer_offset_rad + noise(cfg["steer_noise_rad"])) \
            * vehicle[VP.STEERING_RATIO]
    if signal_name == "YAW_RATE":
        drift = 0.0 if sample_t is None or not options.gyro_drift_rad_s2 else options.gyro_drift_rad_s2 * sample_t
        return sensors[:, S.YAW_RATE] + options.gyro_bias_rad_s + drift + noise(cfg["gyro_noise_rad_s"])
    if signal_name == "LAT_ACCEL":
        return sensors[:, S.AY] + options.ay_offset_mps2 + noise(cfg["accel_noise_mps2"])
    if signal_name == "LONG_ACCEL":
        return sensors[:, S.AX] + options.ax_offset_mps2 + noise(cfg["accel_noise_mps2"])
    raise DbcContractError(f"{message_name}.{signal_name}: no simulated sensor for this signal")


class Ecu:
    """Sender of one DBC message."""

    def __init__(self, message):
        self.message = message
        self.name = message.name
        self.frame_id = message.frame_id
        cycle = message.cycle_time
        if not cycle:
            raise DbcContractError(f"{message.name} (0x{message.frame_id:X}): no GenMsgCycleTime")
        self.cycle_s = cycle / 1000.0
        names = [s.name for s in message.signals]
        for e2e in E2E_SIGNALS:
            if e2e not in names:
                raise DbcContractError(f"{message.name}: missing E2E signal {e2e}")
        for sig in message.signals:
            if sig.byte_order != "little_endian":
                raise DbcContractError(f"{message.name}.{sig.name}: only Intel (little-endian) signals "
                                       f"are supported")
        if message.length > 8:
            raise DbcContractError(f"{message.name}: length {message.length} > 8 (classic CAN only)")
        self.data_signals = [s for s in message.signals if s.name not in E2E_SIGNALS]
        self.counter = message.get_signal_by_name("COUNTER")
        self.checksum = message.get_signal_by_name("CHECKSUM")
        if self.checksum.start != 0 or self.checksum.length != 8 or self.counter.start != 8 \
                or self.counter.length != 4:
            raise DbcContractError(f"{message.name}: E2E Profile 2 needs CHECKSUM at bits 0..7 and COUNTER at "
                                   f"bits 8..11")

    def signal(self, name: str):
        for s in self.data_signals:
            if s.name == name:
                return s
        raise FaultSpecError(f"{self.name} has no signal {name!r}; signals: "
                             f"{', '.join(s.name for s in self.data_signals)}")

    def frames(self, sensors: np.ndarray, dt: float, duration_s: float, vehicle: Vehicle,
               options: SensorOptions, faults: list[Fault], seed: int) -> list[can.Message]:
        """All frames this ECU sends in [0, duration_s), fault windows applied. Its noise comes from its own
        stream (seed, frame id) and fault randomness from another, so a fault never changes other noise."""
        rng = np.random.default_rng([seed, 1, self.frame_id])
        fault_rng = np.random.default_rng([seed, 2, self.frame_id])
        sample_t, stamps = self._schedule(rng, duration_s, vehicle)
        mine = [f for f in faults if f.applies_to(self.name)]
        windows = {id(f): (sample_t >= f.start_s) & (sample_t < f.end_s) for f in mine}
        steps = self._sample_steps(sample_t, dt, sensors.shape[0], options, mine, windows)
        phys = self._physical_values(sensors[steps], vehicle, options, rng, sample_t)
        self._apply_value_faults(phys, sample_t, mine, windows)
        payload = self._payloads(phys, mine, windows)
        keep, corrupt, dlc = self._transport_faults(sample_t.shape[0], mine, windows, fault_rng)
        out = self._messages(payload, stamps, keep, corrupt, dlc)
        for f in mine:
            if f.kind == "flood":
                out.extend(self._flood(f, out))
        return out

    def _schedule(self, rng: np.random.Generator, duration_s: float, vehicle: Vehicle) -> tuple:
        """(sample times [s], bus timestamps [s]): one sample per cycle from a random phase, each stamped
        latency + jitter [s] later (rounded to 1 us)."""
        phase = rng.uniform(0.0, self.cycle_s)
        sample_t = phase + self.cycle_s * np.arange(int(math.ceil((duration_s - phase) / self.cycle_s)))
        sample_t = sample_t[sample_t < duration_s - 1e-12]
        latency = vehicle.sensors["latency_s"] + rng.uniform(0.0, vehicle.sensors["latency_jitter_s"],
                                                             sample_t.shape[0])
        return sample_t, np.round(sample_t + latency, 6)

    def _sample_steps(self, sample_t: np.ndarray, dt: float, n_steps: int, options: SensorOptions,
                      mine: list[Fault], windows: dict) -> np.ndarray:
        """The plant step [-] (of dt [s], n_steps in all) each sample reads, delay faults and options applied."""
        n = sample_t.shape[0]
        steps = np.minimum((sample_t / dt + 1e-9).astype(np.int64), n_steps - 1)
        # latency beyond the transport: the frame carries the value sampled `cycles` of its own cycles earlier
        delay = np.full(n, options.delay_cycles(self.name), dtype=np.int64)
        for f in mine:
            if f.kind == "delay":
                delay[windows[id(f)]] += int(f.param("cycles"))
        if delay.any():
            steps = np.maximum(steps - np.round(delay * self.cycle_s / dt).astype(np.int64), 0)
        return steps

    def _physical_values(self, sampled: np.ndarray, vehicle: Vehicle, options: SensorOptions,
                         rng: np.random.Generator, sample_t: np.ndarray) -> np.ndarray:
        """float64[n, data signals]: each data signal's sensor reading in its DBC unit."""
        phys = np.empty((sample_t.shape[0], len(self.data_signals)))
        for j, sig in enumerate(self.data_signals):
            phys[:, j] = signal_source(self.name, sig.name, sampled, vehicle, options, rng,
                                       sample_t) * _unit_factor(sig.unit)
        return phys

    def _apply_value_faults(self, phys: np.ndarray, sample_t: np.ndarray, mine: list[Fault],
                            windows: dict) -> None:
        """bias, gain, drift (value per second since start_s) and freeze faults on phys, in place."""
        for f in mine:
            inside = windows[id(f)]
            if f.kind in ("bias", "gain", "drift"):
                j = self.data_signals.index(self.signal(f.param("signal")))
                value = float(f.param("value"))
                if f.kind == "bias":
                    phys[inside, j] += value
                elif f.kind == "gain":
                    phys[inside, j] *= value
                else:  # drift: value per second since start_s
                    phys[inside, j] += value * (sample_t[inside] - f.start_s)
            elif f.kind == "freeze" and inside.any():
                cols = ([self.data_signals.index(self.signal(f.param("signal")))] if f.param("signal")
                        else list(range(len(self.data_signals))))
                first = int(np.argmax(inside))
                held = phys[first, cols] if f.param("value") is None else float(f.param("value"))
                phys[np.ix_(inside, cols)] = held

    def _payloads(self, phys: np.ndarray, mine: list[Fault], windows: dict) -> np.ndarray:
        """uint8[n, DBC length]: the packed frames, the counter (stuck_counter faults applied) in bits 8..11
        and the CRC byte left 0."""
        n = phys.shape[0]
        word = np.zeros(n, dtype=np.uint64)
        for j, sig in enumerate(self.data_signals):
            word |= self._raw(sig, phys[:, j])
        counter = np.arange(n, dtype=np.int64) % 16
        for f in mine:
            if f.kind == "stuck_counter":
                inside = windows[id(f)]
                if inside.any():
                    counter[inside] = counter[int(np.argmax(inside))]
        word |= counter.astype(np.uint64) << np.uint64(8)
        return word.astype("<u8").view(np.uint8).reshape(n, 8)[:, : self.message.length]

    def _transport_faults(self, n: int, mine: list[Fault], windows: dict, fault_rng: np.random.Generator) -> tuple:
        """(keep, corrupt: bool[n], dlc: int64[n] [byte]) of the n frames under the silence, drop, bad_crc and
        wrong_dlc faults."""
        keep = np.ones(n, dtype=bool)
        corrupt = np.zeros(n, dtype=bool)
        dlc = np.full(n, self.message.length, dtype=np.int64)
        for f in mine:
            inside = windows[id(f)]
            if f.kind == "silence":
                keep &= ~inside
            elif f.kind == "drop":
                keep &= ~(inside & (fault_rng.random(n) < float(f.param("p"))))
            elif f.kind == "bad_crc":
                corrupt |= inside
            elif f.kind == "wrong_dlc":
                dlc[inside] = int(f.param("dlc"))
        return keep, corrupt, dlc

    def _messages(self, payload: np.ndarray, stamps: np.ndarray, keep: np.ndarray, corrupt: np.ndarray,
                  dlc: np.ndarray) -> list[can.Message]:
        """The kept frames as can.Messages stamped stamps [s], with their E2E Profile 2 CRC (inverted where
        corrupt), cut to dlc [byte]."""
        data_id = self.frame_id & 0xFF
        out: list[can.Message] = []
        for i in range(payload.shape[0]):
            if not keep[i]:
                continue
            row = bytearray(payload[i].tobytes())
            crc = compute_profile2_crc(bytes(row), data_id)
            row[0] = crc ^ 0xFF if corrupt[i] else crc
            out.append(can.Message(timestamp=float(stamps[i]), arbitration_id=self.frame_id,
                                   is_extended_id=False, data=bytes(row[: dlc[i]])))
        return out

    def _raw(self, sig, values: np.ndarray) -> np.ndarray:
        """Physical values -> raw bit field at the signal's position (DBC scaling, range-clipped)."""
        lo = sig.minimum if sig.minimum is not None else -math.inf
        hi = sig.maximum if sig.maximum is not None else math.inf
        clipped = np.clip(np.nan_to_num(values, nan=0.0), lo, hi)
        raw = np.round((clipped - sig.offset) / sig.scale).astype(np.int64)
        raw_lo, raw_hi = (-(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1) if sig.is_signed \
            else (0, (1 << sig.length) - 1)
        raw = np.clip(raw, raw_lo, raw_hi)
        mask = np.int64((1 << sig.length) - 1) if sig.length < 64 else np.int64(-1)
        return (raw & mask).astype(np.uint64) << np.uint64(sig.start)

    def _flood(self, fault: Fault, sent: list[can.Message]) -> list[can.Message]:
        """Babbling burst: the most recent regular frame repeated at rate_hz inside the window."""
        period = 1.0 / float(fault.param("rate_hz"))
        if not sent:
            return []
        stamps = np.array([m.timestamp for m in sent])
        last_t = stamps[-1]
        t = max(fault.start_s, stamps[0])
        end = min(fault.end_s, last_t + self.cycle_s)
        extra = []
        k = 0
        while t < end:
            idx = int(np.searchsorted(stamps, t, side="right")) - 1
            if idx >= 0:
                src = sent[idx]
                extra.append(can.Message(timestamp=round(t, 6), arbitration_id=src.arbitration_id,
                                         is_extended_id=False, data=src.data))
            k += 1
            t = max(fault.start_s, stamps[0]) + k * period
        return extra


def build_ecus(db) -> list[Ecu]:
    """One ECU per DBC message, ordered by frame id."""
    return [Ecu(m) for m in sorted(db.messages, key=lambda m: m.frame_id)]


def check_faults(ecus: list[Ecu], faults: list[Fault]) -> None:
    """Every fault must name a known ECU (and signal, where it takes one)."""
    by_name = {e.name: e for e in ecus}
    for f in faults:
        matched = [e for e in ecus if f.applies_to(e.name)]
        if not matched:
            raise FaultSpecError(f"fault {f.kind!r}: unknown ECU {f.ecu!r}; known: {', '.join(by_name)}")
        sig = f.params.get("signal")
        if sig:
            for e in matched:
                e.signal(sig)


def all_frames(ecus: list[Ecu], sensors: np.ndarray, dt: float, duration_s: float, vehicle: Vehicle,
               options: SensorOptions, faults: list[Fault], seed: int,
               progress: Callable[[float], None] | None = None) -> list[can.Message]:
    """Frames of every ECU merged in time order (ties by frame id); ``progress(fraction)`` per ECU."""
    check_faults(ecus, faults)
    frames: list[can.Message] = []
    for k, ecu in enumerate(ecus):
        frames.extend(ecu.frames(sensors, dt, duration_s, vehicle, options, faults, seed))
        if progress is not None:
            progress((k + 1) / len(ecus))
    frames.sort(key=lambda m: (m.timestamp, m.arbitration_id))
    return frames
