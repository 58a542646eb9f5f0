"""Scenario registry: manoeuvres, road changes and the paper's case.

A scenario builds a :class:`Plan` at the plant rate: steering segments (unit shapes whose amplitudes are
calibrated by :mod:`firmware_sim.sim` to hit a lateral-acceleration target), target speed, direct yaw
moment, road tables by travelled distance (friction and stiffness scale, left/right) and a per-wheel tire
stiffness scale over time. Scenario times are converted to road distance at the initial speed.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from .errors import ScenarioError
from .vehicle import VP, Vehicle

KMH = 1.0 / 3.6

#: road surfaces: name -> (friction scale, cornering/slip stiffness scale)
SURFACES = {"dry": (1.0, 1.0), "wet": (0.6, 0.8), "snow": (0.35, 0.6), "ice": (0.15, 0.45)}


@dataclass
class SteerSegment:
    """A unit steering shape [rad per unit amplitude] scaled to reach ``target_ay`` [m/s^2], measured as the
    peak |a_y| ("peak") or the mean a_y ("final") inside [t0, t1] [s]. ``amplitude`` fixes it instead."""

    shape: np.ndarray
    t0: float
    t1: float
    target_ay: float | None = None
    metric: str = "peak"
    amplitude: float | None = None


@dataclass
class Plan:
    """Everything the plant needs, at the plant rate ``dt`` [s]."""

    t: np.ndarray
    speed_mps: float
    segments: list[SteerSegment]
    v_target: np.ndarray
    yaw_moment: np.ndarray
    tire_k: np.ndarray  # [n, 4]
    road_s: np.ndarray  # [K] distance knots [m]
    road_mu: np.ndarray  # [K, 2] left, right friction scale
    road_k: np.ndarray  # [K, 2] left, right stiffness scale
    faults: list = field(default_factory=list)
    yaw_feedback_s: float = 0.0  # driver counter-steer on yaw rate [rad per rad/s]; 0 = open loop

    @property
    def dt(self) -> float:
        return float(self.t[1] - self.t[0])


@dataclass(frozen=True)
class Scenario:
    """A registered scenario: name, default parameters, one-line description, builder."""

    name: str
    params: dict
    description: str
    build: Callable[..., Plan]
    default_speed_kmh: float


REGISTRY: dict[str, Scenario] = {}


def register(name: str, description: str, speed_kmh: float, **params):
    def wrap(fn):
        REGISTRY[name] = Scenario(name, dict(params), description, fn, speed_kmh)
        return fn
    return wrap


def build_plan(name: str, vehicle: Vehicle, *, speed_kmh: float | None, dt: float,
               duration_s: float | None, rng: np.random.Generator, **params) -> Plan:
    """Build the named scenario's plan; unknown names or parameters raise :class:`ScenarioError`."""
    if name not in REGISTRY:
        raise ScenarioError(f"unknown scenario {name!r}; known: {', '.join(sorted(REGISTRY))}")
    sc = REGISTRY[name]
    unknown = set(params) - set(sc.params)
    if unknown:
        raise ScenarioError(f"scenario {name!r}: unknown parameter(s) {', '.join(sorted(unknown))}; "
                            f"accepted: {', '.join(sorted(sc.params)) or 'none'}")
    merged = {**sc.params, **params}
    speed = (sc.default_speed_kmh if speed_kmh is None else float(speed_kmh)) * KMH
    if not 1.0 <= speed <= 100.0:
        raise ScenarioError(f"scenario {name!r}: speed {speed / KMH:.1f} km/h outside 3.6..360 km/h")
    return sc.build(vehicle=vehicle, speed=speed, dt=dt, duration_s=duration_s, rng=rng, **merged)


# ---------------------------------------------------------------- helpers

def _timeline(duration: float, dt: float) -> np.ndarray:
    return np.arange(int(round(duration / dt))) * dt


def _plan(t, speed, segments, *, v_target=None, yaw_moment=None, tire_k=None,
          road=((0.0, "dry"),)) -> Plan:
    n = t.shape[0]
    knots, mu, k = [], [], []
    for distance, surface in road:
        left, right = (surface, surface) if isinstance(surface, str) else surface
        for side in (left, right):
            if side not in SURFACES:
                raise ScenarioError(f"unknown road surface {side!r}; known: {', '.join(SURFACES)}")
        knots.append(distance)
        mu.append((SURFACES[left][0], SURFACES[right][0]))
        k.append((SURFACES[left][1], SURFACES[right][1]))
    if len(knots) == 1:  # the interpolator wants two knots
        knots.append(knots[0] + 1.0)
        mu.append(mu[0])
        k.append(k[0])
    return Plan(
        t=t, speed_mps=speed, segments=segments,
        v_target=np.full(n, speed) if v_target is None else v_target,
        yaw_moment=np.zeros(n) if yaw_moment is None else yaw_moment,
        tire_k=np.ones((n, 4)) if tire_k is None else tire_k,
        road_s=np.asarray(knots, float), road_mu=np.asarray(mu, float), road_k=np.asarray(k, float),
    )


def _surface_steps(speed: float, changes: list[tuple[float, str]], ramp_s: float = 0.3):
    """Road knots for surface changes at scenario times [s] (converted to distance at ``speed``)."""
    road = [(0.0, changes[0][1])]
    for t_change, surface in changes[1:]:
        prev = road[-1][1]
        road.append((speed * t_change, prev))
        road.append((speed * (t_change + ramp_s), surface))
    return road


def _sine_period(t, t0, period):
    """One full sine period of unit amplitude starting at t0."""
    phase = (t - t0) / period
    return np.where((phase >= 0) & (phase <= 1), np.sin(2 * np.pi * np.clip(phase, 0, 1)), 0.0)


def _double_lane_change_shape(t, t0, period, hold):
    """ISO 3888-2-like double lane change as open-loop steer: left lane change (one sine period), a
    straight hold, then the mirror-image return (one inverted sine period)."""
    return _sine_period(t, t0, period) - _sine_period(t, t0 + period + hold, period)


def _duration(duration_s, default):
    return float(default if duration_s is None else duration_s)


# ---------------------------------------------------------------- scenarios

@register("lane_change", "double lane change (calibrated open-loop sine steer, ISO 3888-2-like)", 90.0,
          ay_peak=6.0, pre_straight_s=1.0, period_s=2.0, hold_s=0.5, settle_s=1.5, kind="double",
          surface="dry")
def lane_change(*, vehicle, speed, dt, duration_s, rng, ay_peak, pre_straight_s, period_s, hold_s, settle_s,
                kind, surface):
    if kind not in ("double", "single"):
        raise ScenarioError(f"lane_change: kind must be 'double' or 'single', got {kind!r}")
    if not 0.0 < ay_peak <= 12.0:
        raise ScenarioError(f"lane_change: ay_peak {ay_peak!r} m/s^2 outside (0, 12]")
    man = 2 * period_s + hold_s if kind == "double" else period_s
    t = _timeline(_duration(duration_s, pre_straight_s + man + settle_s), dt)
    shape = (_double_lane_change_shape(t, pre_straight_s, period_s, hold_s) if kind == "double"
             else _sine_period(t, pre_straight_s, period_s))
    seg = SteerSegment(shape, pre_straight_s, pre_straight_s + man + 0.5, ay_peak)
    return _plan(t, speed, [seg], road=((0.0, surface),))


@register("step_steer", "ramp to a constant steer (0.2 s) at t = 1 s and hold; steady a_y target", 80.0,
          ay_target=4.0, start_s=1.0, ramp_s=0.2, hold_s=5.0, yaw_moment_nm=0.0)
def step_steer(*, vehicle, speed, dt, duration_s, rng, ay_target, start_s, ramp_s, hold_s, yaw_moment_nm):
    t = _timeline(_duration(duration_s, start_s + ramp_s + hold_s), dt)
    shape = np.clip((t - start_s) / ramp_s, 0.0, 1.0)
    end = t[-1]
    seg = SteerSegment(shape, max(end - 1.0, start_s + ramp_s), end, ay_target, metric="final")
    mz = np.where(t >= start_s, yaw_moment_nm, 0.0)
    return _plan(t, speed, [seg], yaw_moment=mz)


@register("sine_with_dwell", "FMVSS 126-like 0.7 Hz sine with a 0.5 s dwell at the second peak", 80.0,
          ay_peak=6.0, start_s=1.0, frequency_hz=0.7, dwell_s=0.5, settle_s=2.0)
def sine_with_dwell(*, vehicle, speed, dt, duration_s, rng, ay_peak, start_s, frequency_hz, dwell_s, settle_s):
    period = 1.0 / frequency_hz
    man = period + dwell_s
    t = _timeline(_duration(duration_s, start_s + man + settle_s), dt)
    tau = t - start_s
    shape = np.zeros_like(t)
    first = (tau >= 0) & (tau < 0.75 * period)
    shape[first] = np.sin(2 * np.pi * frequency_hz * tau[first])
    dwell = (tau >= 0.75 * period) & (tau < 0.75 * period + dwell_s)
    shape[dwell] = -1.0
    last = (tau >= 0.75 * period + dwell_s) & (tau < man)
    shape[last] = np.sin(2 * np.pi * frequency_hz * (tau[last] - dwell_s))
    seg = SteerSegment(shape, start_s, start_s + man + 0.5, ay_peak)
    return _plan(t, speed, [seg])


@register("slalom", "sine steer through cones (period = 2 x spacing / speed)", 60.0,
          ay_peak=4.0, cone_spacing_m=18.0, cycles=5, start_s=1.0, settle_s=1.5)
def slalom(*, vehicle, speed, dt, duration_s, rng, ay_peak, cone_spacing_m, cycles, start_s, settle_s):
    period = 2.0 * cone_spacing_m / speed
    man = cycles * period
    t = _timeline(_duration(duration_s, start_s + man + settle_s), dt)
    phase = (t - start_s) / period
    shape = np.where((phase >= 0) & (phase <= cycles), np.sin(2 * np.pi * phase), 0.0)
    seg = SteerSegment(shape, start_s, start_s + man + 0.5, ay_peak)
    return _plan(t, speed, [seg])


@register("straight_cruise", "long straight cruise at constant speed (stiffness must not drift)", 100.0,
          minutes=2.0, steer_wander_rad=0.0)
def straight_cruise(*, vehicle, speed, dt, duration_s, rng, minutes, steer_wander_rad):
    t = _timeline(_duration(duration_s, 60.0 * minutes), dt)
    shape = np.zeros_like(t)
    if steer_wander_rad > 0.0:  # slow driver corrections: low-passed (1 s) white noise, scaled to the rms
        raw = rng.standard_normal(t.shape[0])
        alpha = dt / 1.0
        for i in range(1, t.shape[0]):
            shape[i] = shape[i - 1] + alpha * (raw[i] - shape[i - 1])
        shape *= steer_wander_rad / max(float(np.std(shape)), 1e-12)
    return _plan(t, speed, [SteerSegment(shape, 0.0, t[-1], amplitude=1.0)])


@register("constant_radius", "steady cornering on a circle of given radius (steer ramps in over 2 s)", 60.0,
          radius_m=100.0, start_s=1.0, ramp_s=2.0, hold_s=8.0)
def constant_radius(*, vehicle, speed, dt, duration_s, rng, radius_m, start_s, ramp_s, hold_s):
    t = _timeline(_duration(duration_s, start_s + ramp_s + hold_s), dt)
    shape = np.clip((t - start_s) / ramp_s, 0.0, 1.0)
    end = t[-1]
    seg = SteerSegment(shape, end - 2.0, end, speed * speed / radius_m, metric="final")
    return _plan(t, speed, [seg])


@register("road_change", "lane change on dry, straight pause (road turns wet), lane change on wet "
          "[then ice]", 90.0, ay_peak=6.0, ay_peak_wet=4.0, ay_peak_ice=1.2, pre_straight_s=1.0,
          period_s=2.0, hold_s=0.5, pause_s=3.0, settle_s=1.5, sequence="dry,wet")
def road_change(*, vehicle, speed, dt, duration_s, rng, ay_peak, ay_peak_wet, ay_peak_ice, pre_straight_s,
                period_s, hold_s, pause_s, settle_s, sequence):
    surfaces = [s.strip() for s in sequence.split(",")]
    for s in surfaces:
        if s not in SURFACES:
            raise ScenarioError(f"road_change: unknown surface {s!r} in sequence; known: {', '.join(SURFACES)}")
    targets = {"dry": ay_peak, "wet": ay_peak_wet, "ice": ay_peak_ice, "snow": 0.5 * (ay_peak_wet + ay_peak_ice)}
    man = 2 * period_s + hold_s
    starts = [pre_straight_s + k * (man + pause_s) for k in range(len(surfaces))]
    t = _timeline(_duration(duration_s, starts[-1] + man + settle_s), dt)
    segments = [SteerSegment(_double_lane_change_shape(t, t0, period_s, hold_s), t0, t0 + man + 0.5,
                             targets[s]) for t0, s in zip(starts, surfaces)]
    # the surface changes in the middle of each straight pause
    changes = [(0.0, surfaces[0])] + [(t0 - 0.5 * pause_s, s) for t0, s in zip(starts[1:], surfaces[1:])]
    return _plan(t, speed, segments, road=_surface_steps(speed, changes))


@register("mu_split", "straight braking on a mu-split (left dry, right low-mu); driver counter-steers on yaw "
          "rate", 80.0, decel_mps2=3.0, low_surface="ice", start_s=1.0, brake_s=3.0, counter_steer_s=0.3)
def mu_split(*, vehicle, speed, dt, duration_s, rng, decel_mps2, low_surface, start_s, brake_s,
             counter_steer_s):
    t = _timeline(_duration(duration_s, start_s + brake_s + 1.0), dt)
    v_end = max(speed - decel_mps2 * brake_s, 3.0)
    v = np.interp(t, [0.0, start_s, start_s + (speed - v_end) / decel_mps2, t[-1] + 1.0],
                  [speed, speed, v_end, v_end])
    road = _surface_steps(speed, [(0.0, "dry"), (start_s - 0.5, ("dry", low_surface))], ramp_s=0.05)
    plan = _plan(t, speed, [SteerSegment(np.zeros_like(t), 0.0, t[-1], amplitude=0.0)], v_target=v, road=road)
    plan.yaw_feedback_s = float(counter_steer_s)
    return plan


@register("paper_case", "paper's case: 90 km/h lane change, C_f 5600 -> 8000, C_r 18000 -> 8000 N/rad "
          "by tire scaling", 90.0, ay_peak=3.0, cf_start=5600.0, cf_end=8000.0, cr_start=18000.0,
          cr_end=8000.0, pre_straight_s=1.0, period_s=2.5, hold_s=0.5, settle_s=1.5)
def paper_case(*, vehicle, speed, dt, duration_s, rng, ay_peak, cf_start, cf_end, cr_start, cr_end,
               pre_straight_s, period_s, hold_s, settle_s):
    from .tires import cornering_stiffness  # numba kernel, called here on scalars
    man = 2 * period_s + hold_s
    t = _timeline(_duration(duration_s, pre_straight_s + man + settle_s), dt)
    fz = vehicle.static_loads_n()
    kf = cornering_stiffness(vehicle.params, fz[0], 1.0)
    kr = cornering_stiffness(vehicle.params, fz[2], 1.0)
    frac = np.clip((t - pre_straight_s) / man, 0.0, 1.0)  # stiffness drifts linearly over the manoeuvre
    tire_k = np.empty((t.shape[0], 4))
    tire_k[:, 0] = tire_k[:, 1] = (cf_start + frac * (cf_end - cf_start)) / kf
    tire_k[:, 2] = tire_k[:, 3] = (cr_start + frac * (cr_end - cr_start)) / kr
    seg = SteerSegment(_double_lane_change_shape(t, pre_straight_s, period_s, hold_s), pre_straight_s,
                       pre_straight_s + man + 0.5, ay_peak)
    return _plan(t, speed, [seg], tire_k=tire_k)


@register("faulty_lane_change", "90 km/h lane change with a scripted set of ECU faults (see FAULT_SCRIPT)",
          90.0, ay_peak=6.0)
def faulty_lane_change(*, vehicle, speed, dt, duration_s, rng, ay_peak):
    plan = lane_change(vehicle=vehicle, speed=speed, dt=dt, duration_s=duration_s, rng=rng, ay_peak=ay_peak,
                       pre_straight_s=1.0, period_s=2.0, hold_s=0.5, settle_s=1.5, kind="double", surface="dry")
    plan.faults = list(FAULT_SCRIPT)
    return plan


#: the faults of ``faulty_lane_change``: (kind, ECU, start, end, params) in scenario time [s]
FAULT_SCRIPT = (
    ("silence", "IMU", 2.0, 2.3, {}),
    ("bad_crc", "TIRE_FL", 2.5, 2.7, {}),
    ("stuck_counter", "STEERING", 3.0, 3.2, {}),
    ("wrong_dlc", "MOTOR_RR", 3.5, 3.6, {"dlc": 6}),
    ("freeze", "TIRE_RL", 4.0, 4.3, {}),
    ("drop", "TIRE_FR", 4.5, 5.5, {"p": 0.3}),
    ("flood", "MOTOR_FL", 5.0, 5.05, {"rate_hz": 4000.0}),
)


def linear_steer_gain(vehicle: Vehicle, speed: float) -> float:
    """Steady-state a_y per road-wheel angle of the linear bicycle model at static loads [m/s^2/rad]."""
    from .tires import cornering_stiffness
    fz = vehicle.static_loads_n()
    cf = cornering_stiffness(vehicle.params, fz[0], 1.0)
    cr = cornering_stiffness(vehicle.params, fz[2], 1.0)
    m, lf, lr = vehicle[VP.MASS], vehicle[VP.LF], vehicle[VP.LR]
    wheelbase = lf + lr
    understeer = m / wheelbase * (lr / (2 * cf) - lf / (2 * cr))
    return speed * speed / (wheelbase + understeer * speed * speed)


def describe() -> list[tuple[str, str, dict, float]]:
    """(name, description, default params, default speed km/h) for every scenario, sorted by name."""
    return [(s.name, s.description, s.params, s.default_speed_kmh) for s in sorted(REGISTRY.values(),
                                                                                    key=lambda s: s.name)]


__all__ = ["REGISTRY", "Scenario", "Plan", "SteerSegment", "SURFACES", "build_plan", "describe",
           "linear_steer_gain", "KMH"]
