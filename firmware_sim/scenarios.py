"""Scenario registry: manoeuvres, road changes and the paper's case.

A scenario builds a :class:`Plan` at the plant rate: steering segments (unit shapes whose amplitudes are
calibrated by :mod:`firmware_sim.sim` to hit a lateral-acceleration target), target speed, direct yaw
moment, road tables by travelled distance (friction and stiffness scale, left/right) and a per-wheel tire
stiffness scale over time, and the road's bank and grade by travelled distance. Scenario times are converted
to road distance at the initial speed (or, with a speed profile, at the planned speed).

Speed-profile scenarios (``corner_brake``, ``track``) are keyframe tables (time, speed, lateral specific
force, bank, grade), linear in between, driven by a closed-loop driver (:func:`driven_plan`): feed-forward
steer of the linear bicycle model on the planned path curvature plus yaw-rate feedback.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from .errors import ScenarioError
from .vehicle import VP, Vehicle

KMH = 1.0 / 3.6

#: road surfaces: name -> (friction scale, cornering/slip stiffness scale)
SURFACES = {"dry": (1.0, 1.0), "wet": (0.6, 0.8), "snow": (0.35, 0.6), "ice": (0.15, 0.45),
            "race": (1.3, 1.0)}  # race: high-grip track tarmac (warm tires), same stiffness as dry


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
    yaw_ref: np.ndarray | None = None  # closed-loop driver: yaw-rate reference [rad/s], learned by iteration
    yaw_gain: np.ndarray | None = None  # steady yaw-rate gain per road-wheel angle along the plan [1/s]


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
    geo_s: np.ndarray = field(default_factory=lambda: np.array([0.0, 1.0]))  # [G] distance knots [m]
    geo: np.ndarray = field(default_factory=lambda: np.zeros((2, 2)))  # [G, 2] bank, grade [rad]
    roll_dynamics: bool | None = None  # None: the vehicle file's [chassis] roll_dynamics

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


def _geometry(s_knots, bank_deg, grade_deg):
    """Bank and grade tables [rad] over distance knots [m] (merged where knots coincide)."""
    s_knots = np.asarray(s_knots, float)
    keep = np.concatenate(([True], np.diff(s_knots) > 1e-6))
    geo = np.column_stack([np.radians(np.asarray(bank_deg, float)), np.radians(np.asarray(grade_deg, float))])
    s_knots, geo = s_knots[keep], geo[keep]
    if s_knots.shape[0] == 1:
        s_knots = np.array([s_knots[0], s_knots[0] + 1.0])
        geo = np.vstack([geo, geo])
    return s_knots, geo


#: driver yaw-rate feedback gain [rad of road-wheel angle per rad/s] of the closed-loop driver
DRIVER_YAW_GAIN_S = 0.25


def driven_plan(vehicle: Vehicle, t: np.ndarray, keys: np.ndarray, *, surface: str = "dry",
                roll_dynamics: bool | None = None) -> Plan:
    """A plan from keyframes ``keys`` [K, 5]: time [s], speed [m/s], lateral specific force f_y [m/s^2]
    (what a level accelerometer reads; + left), bank [deg] (+ left side low), grade [deg] (+ uphill); all
    linear between keyframes. The path curvature is (f_y + g cos(grade) sin(bank)) / v^2; the driver steers
    the linear bicycle model's feed-forward (L kappa + K_us f_y) plus DRIVER_YAW_GAIN_S (gamma_ref - gamma)."""
    from .tires import cornering_stiffness
    from .vehicle import GRAVITY
    kt = keys[:, 0]
    v = np.interp(t, kt, keys[:, 1])
    fy = np.interp(t, kt, keys[:, 2])
    bank = np.radians(np.interp(t, kt, keys[:, 3]))
    grade = np.radians(np.interp(t, kt, keys[:, 4]))
    kappa = (fy + GRAVITY * np.cos(grade) * np.sin(bank)) / np.maximum(v, 1.0) ** 2
    fz = vehicle.static_loads_n()
    cf = 2 * cornering_stiffness(vehicle.params, fz[0], 1.0)
    cr = 2 * cornering_stiffness(vehicle.params, fz[2], 1.0)
    m, lf, lr = vehicle[VP.MASS], vehicle[VP.LF], vehicle[VP.LR]
    wheelbase = lf + lr
    understeer = m / wheelbase * (lr / cf - lf / cr)  # [rad per m/s^2]
    steer = wheelbase * kappa + understeer * fy + DRIVER_YAW_GAIN_S * v * kappa
    # road geometry by the planned distance at the keyframes (the speed controller holds the plan closely)
    dt = float(t[1] - t[0])
    s_plan = np.concatenate(([0.0], np.cumsum(v[:-1]) * dt))
    s_keys = np.interp(kt, t, s_plan, right=s_plan[-1] + (kt[-1] - t[-1]) * v[-1])
    gain = v / (wheelbase + understeer * v * v)
    seg = SteerSegment(steer, 0.0, float(t[-1]), amplitude=1.0, yaw_ref=v * kappa, yaw_gain=gain)
    plan = _plan(t, float(keys[0, 1]), [seg], v_target=v, road=((0.0, surface),))
    plan.yaw_feedback_s = DRIVER_YAW_GAIN_S
    plan.geo_s, plan.geo = _geometry(s_keys, keys[:, 3], keys[:, 4])
    plan.roll_dynamics = roll_dynamics
    return plan


def _keyframes(rows, start_speed) -> np.ndarray:
    """(duration from the previous keyframe [s], speed [m/s], f_y, bank, grade) rows -> absolute keyframes."""
    out = [(0.0, start_speed, 0.0, 0.0, 0.0)]
    for dt_row, *rest in rows:
        out.append((out[-1][0] + dt_row, *rest))
    return np.asarray(out, float)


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


def _roll_flag(value) -> bool | None:
    if value in (None, "vehicle"):
        return None
    if isinstance(value, str):
        if value.lower() not in ("true", "false", "on", "off", "1", "0"):
            raise ScenarioError(f"roll_dynamics {value!r}: expected true, false or vehicle")
        return value.lower() in ("true", "on", "1")
    return bool(value)


@register("corner_brake", "brake at decel_mps2 into a corner (trail braking), brake through its entry, hold "
          "ay_target, accelerate out at accel_mps2; closed-loop driver, optional bank", 100.0,
          decel_mps2=6.0, ay_target=7.0, corner_speed_kmh=60.0, accel_mps2=3.0, corner_s=3.0, bank_deg=0.0,
          grade_deg=0.0, direction="left", straight_s=2.0, surface="dry", roll_dynamics=True)
def corner_brake(*, vehicle, speed, dt, duration_s, rng, decel_mps2, ay_target, corner_speed_kmh, accel_mps2,
                 corner_s, bank_deg, grade_deg, direction, straight_s, surface, roll_dynamics):
    if direction not in ("left", "right"):
        raise ScenarioError(f"corner_brake: direction must be 'left' or 'right', got {direction!r}")
    if not 0.5 <= decel_mps2 <= 10.0 or not 0.5 <= accel_mps2 <= 6.0:
        raise ScenarioError("corner_brake: decel_mps2 must be in [0.5, 10], accel_mps2 in [0.5, 6]")
    sign = 1.0 if direction == "left" else -1.0
    v_c = corner_speed_kmh * KMH
    if not 3.0 <= v_c < speed:
        raise ScenarioError(f"corner_brake: corner_speed_kmh {corner_speed_kmh!r} must be below the start speed")
    # braking: the first 70 % of the speed drop at decel on the straight, the rest (trail braking, at
    # decel / 2) while the lateral force builds to 70 % of the target; then the corner at constant speed
    v_trail = v_c + 0.3 * (speed - v_c)
    t_brake = (speed - v_trail) / decel_mps2
    t_trail = (v_trail - v_c) / (0.5 * decel_mps2)
    v_out = min(speed, v_c + accel_mps2 * 4.0)
    b, g = sign * bank_deg, grade_deg
    rows = [(straight_s, speed, 0.0, 0.0, g),
            (t_brake, v_trail, 0.0, 0.5 * b, g),
            (t_trail, v_c, sign * 0.7 * ay_target, b, g),
            (0.5, v_c, sign * ay_target, b, g),
            (corner_s, v_c, sign * ay_target, b, g),
            (1.5, v_c + 1.5 * accel_mps2, sign * 0.4 * ay_target, 0.5 * b, g),  # accelerating out, unwinding
            (1.0, v_c + 2.5 * accel_mps2, 0.0, 0.0, g),
            (max((v_out - v_c - 2.5 * accel_mps2) / accel_mps2, 0.0) + 1.0, v_out, 0.0, 0.0, g)]
    keys = _keyframes(rows, speed)
    t = _timeline(_duration(duration_s, keys[-1, 0]), dt)
    return driven_plan(vehicle, t, keys, surface=surface, roll_dynamics=_roll_flag(roll_dynamics))


#: the ``track`` lap: (duration [s], speed [m/s], f_y [m/s^2], bank [deg], grade [deg]) from the previous
#: keyframe; corners left (+) and right (-) at 8-10.5 m/s^2 on "race" grip, braking zones at 5-7.5 m/s^2
#: with trail braking into the corner, acceleration out at ~3 m/s^2; the last corner's hold closes the lap.
TRACK_LAP = (
    (4.0, 42.0, 0.0, 0.0, 0.0),       # start/finish straight, accelerating from 30 m/s
    (2.0, 43.0, 0.0, 0.0, 2.0),       # a rise
    (2.0, 31.0, 0.0, 0.0, 0.0),       # braking zone, 6 m/s^2
    (1.2, 25.0, 6.0, 1.5, 0.0),       # trail braking into T1 (left, banked)
    (0.8, 24.0, 10.0, 3.0, 0.0),
    (5.0, 24.0, 10.0, 3.0, 0.0),      # T1: long banked left
    (1.2, 27.5, 5.0, 1.5, 0.0),       # exit, accelerating
    (1.0, 30.5, 0.0, 0.0, 0.0),
    (3.5, 41.0, 0.0, 0.0, -1.5),      # straight, downhill
    (2.6, 21.5, 0.0, 0.0, 0.0),       # braking zone, 7.5 m/s^2
    (1.2, 17.5, -5.0, 0.0, 0.0),      # trail braking into T2 (right hairpin)
    (0.6, 17.0, -8.5, 0.0, 0.0),
    (3.5, 17.0, -8.5, 0.0, 0.0),      # T2 hairpin
    (1.5, 21.5, -4.0, 0.0, 0.0),
    (1.0, 24.5, 0.0, 0.0, 0.0),
    (4.5, 38.0, 0.0, 0.0, 0.0),       # straight
    (1.0, 38.0, 5.0, 0.0, 0.0),       # T3: fast left sweeper, flat out
    (4.0, 38.0, 9.0, 0.0, 0.0),
    (1.0, 37.0, 0.0, 0.0, 0.0),
    (1.0, 31.0, 0.0, 0.0, 0.0),       # short braking, 6 m/s^2
    (1.0, 27.0, -7.0, -2.0, 0.0),     # trail braking into T4 (right, banked)
    (0.6, 26.0, -10.5, -4.0, 0.0),
    (3.0, 26.0, -10.5, -4.0, 0.0),    # T4
    (1.2, 29.0, -5.0, -2.0, 0.0),
    (1.0, 32.0, 0.0, 0.0, 0.0),
    (2.0, 38.0, 0.0, 0.0, 0.0),
    (3.0, 21.0, 0.0, 0.0, 0.0),       # braking zone, 5.7 m/s^2
    (1.0, 20.0, 6.0, 0.0, 0.0),       # T5 (left)
    (4.0, 20.0, 9.5, 0.0, 0.0),
    (1.2, 23.5, 4.0, 0.0, 0.0),
    (1.0, 26.5, 0.0, 0.0, 0.0),
    (4.5, 40.0, 0.0, 0.0, 0.0),       # back straight
    (2.4, 30.0, 0.0, 0.0, 0.0),       # braking zone, 4.2 m/s^2
    (1.0, 29.0, 6.0, 1.0, 0.0),       # T6 (left, slightly banked): its hold closes the lap
    (0.5, 29.0, 10.0, 2.0, 0.0),
    (None, 29.0, 10.0, 2.0, 0.0),
    (1.2, 31.0, 5.0, 1.0, 0.0),
    (1.0, 30.0, 0.0, 0.0, 0.0),       # back on the start/finish straight at the start speed
)


def _track_keys(lap=TRACK_LAP, start_speed: float = 30.0) -> np.ndarray:
    """Keyframes of one lap with the open hold (None) set so the planned heading turns exactly 2 pi."""
    from .vehicle import GRAVITY

    def heading(hold):
        keys = _keyframes([(hold if r[0] is None else r[0], *r[1:]) for r in lap], start_speed)
        tt = np.arange(0.0, keys[-1, 0], 0.005)
        v = np.interp(tt, keys[:, 0], keys[:, 1])
        fy = np.interp(tt, keys[:, 0], keys[:, 2])
        bank = np.radians(np.interp(tt, keys[:, 0], keys[:, 3]))
        return float(np.sum((fy + GRAVITY * np.sin(bank)) / v) * 0.005), keys

    h0, _ = heading(0.0)
    h1, _ = heading(1.0)
    hold = (2 * np.pi - h0) / (h1 - h0)
    if not 0.5 <= hold <= 20.0:
        raise ScenarioError(f"track: the lap does not close with a hold of {hold:.2f} s")
    return heading(hold)[1]


@register("track", "closed race-track lap (~75 s): six corners at 8-10.5 m/s^2, two banked, braking zones "
          "at 4-7.5 m/s^2 with trail braking, 17-43 m/s, grades; race grip, closed-loop driver", 108.0,
          surface="race", roll_dynamics=True, laps=1)
def track(*, vehicle, speed, dt, duration_s, rng, surface, roll_dynamics, laps):
    if abs(speed - 30.0) > 1e-9:
        raise ScenarioError("track: the lap starts at 108 km/h (its speed profile is fixed)")
    if int(laps) < 1:
        raise ScenarioError(f"track: laps {laps!r} must be >= 1")
    lap = _track_keys()
    keys = lap.copy()
    for _ in range(int(laps) - 1):  # further laps: the same keyframes shifted in time
        nxt = lap[1:].copy()
        nxt[:, 0] += keys[-1, 0]
        keys = np.vstack([keys, nxt])
    t = _timeline(_duration(duration_s, keys[-1, 0]), dt)
    return driven_plan(vehicle, t, keys, surface=surface, roll_dynamics=_roll_flag(roll_dynamics))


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
