"""Top level: scenario -> calibrated plant run -> ECU frames + ground truth; log and CSV writers; live send."""
from __future__ import annotations

import csv
import dataclasses
import math
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable

import can
import numpy as np

from .dbc import load_vehicle_dbc
from .ecus import SensorOptions, all_frames, build_ecus
from .errors import ScenarioError
from .faults import Fault, as_fault
from .plant import N_S, N_TR, TR, initial_controller, initial_state, run_plant
from .scenarios import Plan, build_plan, linear_steer_gain
from .vehicle import VP, Vehicle, load_vehicle

TRUTH_RATE_HZ = 100.0
MAX_STEER_RAD = 0.6
WHEELS = ("fl", "fr", "rl", "rr")

#: truth CSV columns -> (TR slot, factor)
_SCALAR_COLUMNS = {
    "beta_deg": (TR.BETA, math.degrees(1.0)),
    "yaw_rate_deg_s": (TR.YAW_RATE, math.degrees(1.0)),
    "vx_mps": (TR.VX, 1.0),
    "vy_mps": (TR.VY, 1.0),
    "ay_mps2": (TR.AY, 1.0),
    "ax_mps2": (TR.AX, 1.0),
    "steer_rad": (TR.STEER, 1.0),
    "cf_n_per_rad": (TR.CF, 1.0),
    "cr_n_per_rad": (TR.CR, 1.0),
    "yaw_moment_nm": (TR.YAW_MOMENT, 1.0),
    "x_m": (TR.POS_X, 1.0),
    "y_m": (TR.POS_Y, 1.0),
    "heading_rad": (TR.HEADING, 1.0),
    "roll_deg": (TR.ROLL, math.degrees(1.0)),
    "roll_rate_deg_s": (TR.ROLL_RATE, math.degrees(1.0)),
    "bank_deg": (TR.BANK, math.degrees(1.0)),
    "grade_deg": (TR.GRADE, math.degrees(1.0)),
    "ay_imu_mps2": (TR.AY_IMU, 1.0),
    "ay_kin_mps2": (TR.AY_KIN, 1.0),
    "ax_kin_mps2": (TR.AX_KIN, 1.0),
}
_WHEEL_COLUMNS = {  # name pattern -> first TR slot
    "mu_{w}": TR.MU_FL, "fx_{w}_n": TR.FX_FL, "fy_{w}_n": TR.FY_FL, "fz_{w}_n": TR.FZ_FL,
    "alpha_{w}_rad": TR.ALPHA_FL, "kappa_{w}": TR.KAPPA_FL, "omega_{w}_rad_s": TR.OMEGA_FL,
    "torque_{w}_nm": TR.TORQUE_FL,
}
#: the compact column set written by default (and shipped in tests/data)
CORE_COLUMNS = ["t", "beta_deg", "yaw_rate_deg_s", "vx_mps", "vy_mps", "ay_mps2", "steer_rad", "cf_n_per_rad",
                "cr_n_per_rad", "mu"] + [p.format(w=w) for p in ("fx_{w}_n", "fy_{w}_n", "fz_{w}_n",
                                                                  "alpha_{w}_rad") for w in WHEELS]


@dataclass
class SimResult:
    """Frames on the bus (time-ordered, timestamps from t = 0) and 100 Hz ground truth (SI, named columns)."""

    frames: list[can.Message]
    truth: dict[str, np.ndarray]
    scenario: str
    seed: int
    vehicle: Vehicle
    duration_s: float
    steer_amplitudes_rad: list[float] = field(default_factory=list)

    def __repr__(self) -> str:
        return (f"SimResult({self.scenario!r}, seed={self.seed}, {self.duration_s:.2f} s, "
                f"{len(self.frames)} frames, vehicle={self.vehicle.name!r})")


def truth_dict(rows: np.ndarray) -> dict[str, np.ndarray]:
    """Named truth columns from the plant's truth matrix."""
    out: dict[str, np.ndarray] = {"t": np.round(rows[:, TR.T], 9)}
    for name, (slot, factor) in _SCALAR_COLUMNS.items():
        out[name] = rows[:, slot] * factor
    out["mu"] = rows[:, TR.MU_FL:TR.MU_FL + 4].mean(axis=1)
    for pattern, first in _WHEEL_COLUMNS.items():
        for k, w in enumerate(WHEELS):
            out[pattern.format(w=w)] = rows[:, first + k]
    return out


class _PlantRun:
    """One plant integration over a plan with a given steering signal, optionally in chunks."""

    def __init__(self, vehicle: Vehicle, plan: Plan, steer: np.ndarray, truth_every: int, record: bool):
        self.vp = vehicle.params
        self.plan = plan
        self.steer = steer
        self.truth_every = truth_every
        self.record = record
        n = steer.shape[0]
        self.n = n
        self.x = initial_state(self.vp, plan.speed_mps)
        self.ctrl = initial_controller(self.vp, plan.speed_mps)
        self.accel_ff = np.gradient(plan.v_target, plan.dt) if n > 1 else np.zeros(n)
        self.sensors = np.zeros((n if record else 1, N_S))
        self.truth = np.zeros(((n - 1) // truth_every + 1, N_TR))
        self.done = 0

    def advance(self, steps: int) -> None:
        i0, i1 = self.done, min(self.done + steps, self.n)
        p = self.plan
        run_plant(self.vp, p.dt, self.x, self.ctrl, i0, self.steer[i0:i1], p.v_target[i0:i1],
                  self.accel_ff[i0:i1], p.yaw_moment[i0:i1], p.tire_k[i0:i1], p.road_s, p.road_mu, p.road_k,
                  p.geo_s, p.geo, p.yaw_feedback_s, self.truth_every, self.record, self.sensors, self.truth)
        self.done = i1


def _measure(truth: np.ndarray, t0: float, t1: float, metric: str) -> float:
    t = truth[:, TR.T]
    inside = (t >= t0) & (t <= t1)
    ay = truth[inside, TR.AY]
    if ay.size == 0:
        return 0.0
    return float(np.max(np.abs(ay))) if metric == "peak" else float(abs(np.mean(ay)))


def calibrate_steering(vehicle: Vehicle, plan: Plan, truth_every: int, iterations: int = 5) -> list[float]:
    """Amplitude of each steering segment so the plant reaches its lateral-acceleration target (secant-free
    proportional iteration, a few prefix runs of the plant per segment)."""
    amplitudes: list[float] = []
    steer = np.zeros_like(plan.t)
    gain = linear_steer_gain(vehicle, plan.speed_mps)
    for seg in plan.segments:
        if seg.yaw_ref is not None:
            seg.shape = learn_driver_steer(vehicle, plan, seg, steer, truth_every)
            amp = 1.0
        elif seg.amplitude is not None:
            amp = seg.amplitude
        elif seg.t0 >= plan.t[-1]:  # the run ends before this segment starts
            amp = 0.0
        else:
            amp = min(seg.target_ay / gain, MAX_STEER_RAD)
            last_step = min(int(seg.t1 / plan.dt) + 1, plan.t.shape[0])
            for _ in range(iterations):
                trial = steer + amp * seg.shape
                run = _PlantRun(vehicle, plan, trial, truth_every, record=False)
                run.advance(last_step)
                got = _measure(run.truth[: last_step // truth_every], seg.t0, seg.t1, seg.metric)
                ratio = seg.target_ay / got if got > 1e-6 else 3.0
                if abs(ratio - 1.0) < 0.005:
                    break
                amp = min(amp * min(max(ratio, 0.33), 3.0), MAX_STEER_RAD)
        steer = steer + amp * seg.shape
        amplitudes.append(float(amp))
    return amplitudes


def learn_driver_steer(vehicle: Vehicle, plan: Plan, seg, base: np.ndarray, truth_every: int,
                       iterations: int = 3, lead_s: float = 0.1, rate: float = 0.7) -> np.ndarray:
    """The closed-loop driver's feed-forward steer refined by iterative learning: each pass runs the plant and
    adds ``rate`` x (yaw-rate error ``lead_s`` ahead) / steady yaw gain, smoothed over 0.2 s, so the car
    follows the planned yaw rate (the lateral acceleration targets) also where the tires are nonlinear."""
    shape = seg.shape.copy()
    dt = plan.dt
    lead = int(round(lead_s / dt))
    width = max(int(round(0.2 / dt)), 1)
    kernel = np.ones(width) / width
    for _ in range(iterations):
        run = _PlantRun(vehicle, plan, base + shape, truth_every, record=False)
        run.advance(run.n)
        yaw = np.interp(plan.t, run.truth[:, TR.T], run.truth[:, TR.YAW_RATE])
        error = seg.yaw_ref - yaw
        error = np.concatenate((error[lead:], np.full(lead, error[-1])))
        shape += rate * np.convolve(error / np.maximum(seg.yaw_gain, 0.5), kernel, mode="same")
    return shape


def simulate(scenario: str, *, speed_kmh: float | None = None, seed: int = 0,
             vehicle: str | Path | Vehicle | None = None, duration_s: float | None = None,
             faults: Iterable = (), plant_hz: float = 1000.0, gyro_bias_rad_s: float = 0.0,
             force_gain_error: float = 0.0, progress: Callable[[float], None] | None = None,
             sensor: dict | SensorOptions | None = None, roll_dynamics: bool | None = None,
             **params) -> SimResult:
    """Run a scenario: calibrated plant at ``plant_hz`` (>= 1 kHz, RK4), ECU frames and 100 Hz truth.

    ``faults``: Fault objects, spec strings (see :mod:`firmware_sim.faults`) or dicts; ``gyro_bias_rad_s``
    and ``force_gain_error`` (relative, on all four hubs) are sensor faults for the whole run; ``params`` are
    the scenario's own parameters (see ``firmware-sim list``). ``sensor``: further whole-run sensor errors,
    :class:`~firmware_sim.ecus.SensorOptions` fields (a_y / a_x / steering offsets, gyro drift, IMU and
    steering latency in cycles). ``roll_dynamics``: True/False overrides the scenario's and the vehicle
    file's switch. Same arguments -> identical frames.
    """
    if plant_hz < 1000.0:
        raise ScenarioError(f"plant_hz {plant_hz!r}: the plant runs at >= 1 kHz")
    truth_every = int(round(plant_hz / TRUTH_RATE_HZ))
    if abs(truth_every * TRUTH_RATE_HZ - plant_hz) > 1e-6:
        raise ScenarioError(f"plant_hz {plant_hz!r} must be a multiple of {TRUTH_RATE_HZ:g} Hz")
    veh = load_vehicle(vehicle)
    rng = np.random.default_rng([seed, 0])  # scenario randomness; each ECU has its own stream
    dt = 1.0 / plant_hz
    plan = build_plan(scenario, veh, speed_kmh=speed_kmh, dt=dt, duration_s=duration_s, rng=rng, **params)
    roll = roll_dynamics if roll_dynamics is not None else plan.roll_dynamics
    if roll is not None and bool(roll) != (veh[VP.ROLL_ON] > 0.5):
        p = veh.params.copy()
        p[VP.ROLL_ON] = float(bool(roll))
        veh = dataclasses.replace(veh, params=p)
    fault_list: list[Fault] = [f if isinstance(f, Fault) else Fault(*f) for f in plan.faults]
    fault_list += [as_fault(f) for f in faults]
    amplitudes = calibrate_steering(veh, plan, truth_every)
    steer = np.zeros_like(plan.t)
    for amp, seg in zip(amplitudes, plan.segments):
        steer += amp * seg.shape
    run = _PlantRun(veh, plan, steer, truth_every, record=True)
    chunk = max(int(plant_hz), 1)
    plant_share = 0.3  # of the wall time, roughly: the rest is building frames
    while run.done < run.n:
        run.advance(chunk)
        if progress is not None:
            progress(plant_share * run.done / run.n)
    duration = run.n * dt
    ecus = build_ecus(load_vehicle_dbc())
    options = sensor_options(sensor, gyro_bias_rad_s=gyro_bias_rad_s, force_gain_error=force_gain_error)
    frames = all_frames(ecus, run.sensors, dt, duration, veh, options, fault_list, seed,
                        None if progress is None else lambda f: progress(plant_share + (1 - plant_share) * f))
    return SimResult(frames=frames, truth=truth_dict(run.truth), scenario=scenario, seed=seed, vehicle=veh,
                     duration_s=duration, steer_amplitudes_rad=amplitudes)


def sensor_options(sensor: dict | SensorOptions | None = None, **extra) -> SensorOptions:
    """SensorOptions from a dict of its fields (unknown keys are a ScenarioError), plus ``extra`` non-zero
    fields (the legacy gyro_bias_rad_s / force_gain_error arguments) added on top."""
    if isinstance(sensor, SensorOptions):
        base = dataclasses.asdict(sensor)
    else:
        base = dict(sensor or {})
        known = {f.name for f in dataclasses.fields(SensorOptions)}
        unknown = set(base) - known
        if unknown:
            raise ScenarioError(f"sensor setting(s) {', '.join(sorted(unknown))} unknown; known: "
                                f"{', '.join(sorted(known))}")
    for key, value in extra.items():
        if value:
            base[key] = base.get(key, 0.0) + value
    try:
        return SensorOptions(**{k: float(v) if k not in ("imu_delay_cycles", "steering_delay_cycles") else int(v)
                                for k, v in base.items()})
    except (TypeError, ValueError) as exc:
        raise ScenarioError(f"sensor settings {base!r}: {exc}") from None


def write_log(path: str | Path, frames: Iterable[can.Message], channel: str = "vcan0") -> None:
    """Write frames as a candump ``-L`` log (python-can CanutilsLogWriter)."""
    with can.CanutilsLogWriter(str(path), channel=channel) as writer:
        for msg in frames:
            writer.on_message_received(msg)


def write_truth_csv(path: str | Path, truth: dict[str, np.ndarray], columns: list[str] | None = None) -> None:
    """Truth as CSV (``columns`` defaults to :data:`CORE_COLUMNS`; pass ``list(truth)`` for all)."""
    cols = CORE_COLUMNS if columns is None else columns
    missing = [c for c in cols if c not in truth]
    if missing:
        raise KeyError(f"truth has no column(s) {', '.join(missing)}")
    data = np.column_stack([truth[c] for c in cols])
    formats = [_column_format(c) for c in cols]
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(cols)
        for row in data:
            w.writerow([fmt % v for fmt, v in zip(formats, row)])


def _column_format(name: str) -> str:
    """Compact fixed resolution per unit, well below the sensor noise: 0.1 N, 1 N/rad, 1e-6 rad, ..."""
    if name == "t":
        return "%.3f"
    if name.endswith("_n") or name.endswith("_nm") or name.endswith("_m"):
        return "%.1f"
    if name.endswith("_n_per_rad"):
        return "%.0f"
    if name.endswith("_rad") or name.startswith("kappa"):
        return "%.6f"
    return "%.5f"


def read_truth_csv(path: str | Path) -> dict[str, np.ndarray]:
    """Read a truth CSV back into named float arrays."""
    with open(path, newline="") as fh:
        reader = csv.reader(fh)
        header = next(reader)
        rows = np.array([[float(v) for v in r] for r in reader], dtype=float)
    return {name: rows[:, j] for j, name in enumerate(header)}


def run_live(bus: can.BusABC, result: SimResult | str, realtime: bool = True,
             stop: threading.Event | Callable[[], bool] | None = None, **simulate_kwargs) -> int:
    """Send the frames on a python-can bus at their timestamps (``realtime``) or as fast as possible.

    ``result`` is a SimResult or a scenario name (simulated first with ``simulate_kwargs``). ``stop`` (an
    Event or a callable) ends the run early. Returns the number of frames sent.
    """
    if isinstance(result, str):
        result = simulate(result, **simulate_kwargs)

    def stopped() -> bool:
        if stop is None:
            return False
        return stop.is_set() if isinstance(stop, threading.Event) else bool(stop())

    start = time.monotonic()
    sent = 0
    for msg in result.frames:
        if stopped():
            break
        if realtime:
            delay = start + msg.timestamp - time.monotonic()
            if delay > 0:
                if isinstance(stop, threading.Event):
                    if stop.wait(delay):
                        break
                else:
                    time.sleep(delay)
        bus.send(msg)
        sent += 1
    return sent
