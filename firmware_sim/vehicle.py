"""Vehicle description: TOML file -> :class:`Vehicle` -> the plant's flat float64 parameter array.

The ``[vehicle]`` table uses exactly the estimator's ``[vehicle]`` keys; ``[tire]``, ``[chassis]`` and
``[sensors]`` are simulator-only. Every key is required (no silent defaults), so a vehicle file is complete.
"""
from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from enum import IntEnum, unique
from pathlib import Path

import numpy as np

from .errors import VehicleFileError


@unique
class VP(IntEnum):
    """Slots of the plant parameter array (SI units)."""

    MASS = 0  # [kg]
    LF = 1  # CG to front axle [m]
    LR = 2  # CG to rear axle [m]
    TRACK = 3  # [m]
    CG_HEIGHT = 4  # [m]
    YAW_INERTIA = 5  # [kg m^2]
    WHEEL_RADIUS = 6  # [m]
    WHEEL_INERTIA = 7  # [kg m^2]
    STEERING_RATIO = 8  # steering-wheel / road-wheel angle [-]
    K_PEAK = 9  # peak cornering stiffness over load [N/rad]
    K_PEAK_LOAD = 10  # load at which the cornering stiffness peaks [N]
    LAT_SHAPE = 11  # Pacejka C_y [-]
    LAT_CURV = 12  # Pacejka E_y [-]
    MU = 13  # peak friction at nominal load [-]
    NOMINAL_LOAD = 14  # Fz0 [N]
    MU_LOAD_SENS = 15  # relative mu change per (Fz - Fz0)/Fz0 [-]
    SLIP_STIFF_PER_LOAD = 16  # longitudinal slip stiffness / Fz [-]
    LONG_SHAPE = 17  # Pacejka C_x [-]
    LONG_CURV = 18  # Pacejka E_x [-]
    COMB_LAT_BY_SLIP = 19  # B_y,kappa [-]
    COMB_LONG_BY_ANGLE = 20  # B_x,alpha [1/rad]
    RELAX_LENGTH = 21  # sigma_y [m]
    ROLL_RES = 22  # rolling resistance coefficient [-]
    ROLL_SHARE_FRONT = 23  # front share of the lateral load transfer [-]
    LOAD_TAU = 24  # load-transfer lag [s]
    DRAG_AREA = 25  # C_d A [m^2]
    AIR_DENSITY = 26  # [kg/m^3]
    MOTOR_KT = 27  # [N m / A]
    MOTOR_MAX_TORQUE = 28  # [N m]
    MOTOR_TAU = 29  # [s]
    SPEED_KP = 30  # [1/s]
    SPEED_KI = 31  # [1/s^2]
    ROLL_ON = 32  # 1: 1-DOF roll of the sprung mass (IMU tilted, elastic load transfer); 0: rigid body
    ROLL_STIFFNESS = 33  # total roll stiffness of both axles [N m/rad]
    ROLL_DAMPING = 34  # total roll damping [N m s/rad]
    ROLL_INERTIA = 35  # sprung-mass roll inertia about the roll axis [kg m^2]
    ROLL_AXIS_HEIGHT = 36  # roll-axis height at the CG [m]
    SPRUNG_SHARE = 37  # sprung mass / total mass [-]


N_VP = len(VP)
GRAVITY = 9.81  # [m/s^2]

_TABLES: dict[str, dict[str, VP | None]] = {
    "vehicle": {
        "mass_kg": VP.MASS, "lf_m": VP.LF, "lr_m": VP.LR, "track_m": VP.TRACK, "cg_height_m": VP.CG_HEIGHT,
        "yaw_inertia_kgm2": VP.YAW_INERTIA, "wheel_radius_m": VP.WHEEL_RADIUS,
        "wheel_inertia_kgm2": VP.WHEEL_INERTIA, "steering_ratio": VP.STEERING_RATIO,
    },
    "tire": {
        "cornering_stiffness_peak_n_per_rad": VP.K_PEAK, "cornering_stiffness_peak_load_n": VP.K_PEAK_LOAD,
        "lateral_shape": VP.LAT_SHAPE, "lateral_curvature": VP.LAT_CURV, "friction_coefficient": VP.MU,
        "nominal_load_n": VP.NOMINAL_LOAD, "friction_load_sensitivity": VP.MU_LOAD_SENS,
        "slip_stiffness_per_load": VP.SLIP_STIFF_PER_LOAD, "longitudinal_shape": VP.LONG_SHAPE,
        "longitudinal_curvature": VP.LONG_CURV, "combined_lateral_by_slip": VP.COMB_LAT_BY_SLIP,
        "combined_longitudinal_by_angle": VP.COMB_LONG_BY_ANGLE, "relaxation_length_m": VP.RELAX_LENGTH,
        "rolling_resistance": VP.ROLL_RES,
    },
    "chassis": {
        "roll_stiffness_front_share": VP.ROLL_SHARE_FRONT, "load_transfer_time_constant_s": VP.LOAD_TAU,
        "drag_area_m2": VP.DRAG_AREA, "air_density_kg_m3": VP.AIR_DENSITY,
        "motor_torque_constant_nm_per_a": VP.MOTOR_KT, "motor_max_torque_nm": VP.MOTOR_MAX_TORQUE,
        "motor_time_constant_s": VP.MOTOR_TAU, "speed_kp_per_s": VP.SPEED_KP, "speed_ki_per_s2": VP.SPEED_KI,
        "roll_dynamics": VP.ROLL_ON, "roll_stiffness_nm_per_rad": VP.ROLL_STIFFNESS,
        "roll_damping_nms_per_rad": VP.ROLL_DAMPING, "roll_inertia_kgm2": VP.ROLL_INERTIA,
        "roll_axis_height_m": VP.ROLL_AXIS_HEIGHT, "sprung_mass_share": VP.SPRUNG_SHARE,
    },
    "sensors": dict.fromkeys((
        "gyro_noise_rad_s", "steer_noise_rad", "lateral_force_noise_rel", "lateral_force_noise_n",
        "vertical_force_noise_rel", "vertical_force_noise_n", "wheel_speed_noise_rad_s", "torque_noise_rel",
        "torque_noise_nm", "current_noise_a", "accel_noise_mps2", "latency_s", "latency_jitter_s",
    )),
}
_POSITIVE = {VP.MASS, VP.LF, VP.LR, VP.TRACK, VP.YAW_INERTIA, VP.WHEEL_RADIUS, VP.WHEEL_INERTIA, VP.K_PEAK,
             VP.K_PEAK_LOAD, VP.LAT_SHAPE, VP.MU, VP.NOMINAL_LOAD, VP.SLIP_STIFF_PER_LOAD, VP.LONG_SHAPE,
             VP.RELAX_LENGTH, VP.LOAD_TAU, VP.MOTOR_KT, VP.MOTOR_MAX_TORQUE, VP.MOTOR_TAU, VP.STEERING_RATIO,
             VP.ROLL_STIFFNESS, VP.ROLL_INERTIA, VP.SPRUNG_SHARE}
_BOOLEAN = {VP.ROLL_ON}


@dataclass(frozen=True)
class Vehicle:
    """A loaded vehicle: ``params`` is the plant array (slots :class:`VP`), ``sensors`` the noise table."""

    name: str
    params: np.ndarray
    sensors: dict[str, float]
    source: str

    def __getitem__(self, slot: VP) -> float:
        return float(self.params[slot])

    @property
    def estimator_vehicle(self) -> dict[str, float]:
        """The ``[vehicle]`` table (the estimator's own keys), e.g. for ``config.default_params(**...)``."""
        return {key: float(self.params[slot]) for key, slot in _TABLES["vehicle"].items()}

    @property
    def roll_gradient_deg_per_g(self) -> float:
        """Steady-state roll gradient [deg/g] of the roll model (whether or not it is switched on)."""
        return math.degrees(roll_gradient_rad_per_mps2(self.params)) * GRAVITY

    @property
    def wheelbase_m(self) -> float:
        return self[VP.LF] + self[VP.LR]

    def static_loads_n(self) -> np.ndarray:
        """Static vertical load per wheel FL, FR, RL, RR [N]."""
        m, lf, lr = self[VP.MASS], self[VP.LF], self[VP.LR]
        front = m * GRAVITY * lr / (lf + lr) / 2.0
        rear = m * GRAVITY * lf / (lf + lr) / 2.0
        return np.array([front, front, rear, rear])


def default_vehicle_path(name: str = "default") -> Path:
    """Path of a shipped vehicle file (``default`` or ``heavy``)."""
    return Path(__file__).resolve().parent / "vehicles" / f"{name}.toml"


def load_vehicle(vehicle: str | Path | Vehicle | None = None) -> Vehicle:
    """Load a vehicle: None -> default.toml, a shipped name ("heavy"), a TOML path, or a Vehicle."""
    if isinstance(vehicle, Vehicle):
        return vehicle
    if vehicle is None:
        path = default_vehicle_path()
    elif isinstance(vehicle, str) and not vehicle.endswith(".toml") and default_vehicle_path(vehicle).exists():
        path = default_vehicle_path(vehicle)
    else:
        path = Path(vehicle)
    try:
        with open(path, "rb") as fh:
            doc = tomllib.load(fh)
    except FileNotFoundError:
        raise VehicleFileError(f"vehicle file not found: {path}") from None
    except tomllib.TOMLDecodeError as exc:
        raise VehicleFileError(f"{path}: invalid TOML: {exc}") from exc
    params = np.zeros(N_VP)
    sensors: dict[str, float] = {}
    for table, keys in _TABLES.items():
        section = doc.get(table)
        if not isinstance(section, dict):
            raise VehicleFileError(f"{path}: missing table [{table}]")
        unknown = set(section) - set(keys)
        if unknown:
            raise VehicleFileError(f"{path}: [{table}] unknown key(s): {', '.join(sorted(unknown))}")
        for key, slot in keys.items():
            if key not in section:
                raise VehicleFileError(f"{path}: [{table}] missing key {key!r}")
            value = section[key]
            if slot in _BOOLEAN:
                if not isinstance(value, bool):
                    raise VehicleFileError(f"{path}: [{table}] {key}: expected true or false, got {value!r}")
                params[slot] = float(value)
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
                raise VehicleFileError(f"{path}: [{table}] {key}: expected a finite number, got {value!r}")
            if slot is None:
                if value < 0:
                    raise VehicleFileError(f"{path}: [{table}] {key}: expected >= 0, got {value!r}")
                sensors[key] = float(value)
                continue
            if slot in _POSITIVE and value <= 0:
                raise VehicleFileError(f"{path}: [{table}] {key}: expected > 0, got {value!r}")
            params[slot] = float(value)
    if not 0.0 <= params[VP.ROLL_SHARE_FRONT] <= 1.0:
        raise VehicleFileError(f"{path}: [chassis] roll_stiffness_front_share: expected 0..1, "
                               f"got {params[VP.ROLL_SHARE_FRONT]!r}")
    if not 0.0 < params[VP.SPRUNG_SHARE] <= 1.0:
        raise VehicleFileError(f"{path}: [chassis] sprung_mass_share: expected (0, 1], got "
                               f"{params[VP.SPRUNG_SHARE]!r}")
    if not 0.0 <= params[VP.ROLL_AXIS_HEIGHT] < sprung_cg_height(params):
        raise VehicleFileError(f"{path}: [chassis] roll_axis_height_m: expected 0 <= it < the sprung-mass CG "
                               f"height {sprung_cg_height(params):.3f} m, got {params[VP.ROLL_AXIS_HEIGHT]!r}")
    m_s, arm = params[VP.MASS] * params[VP.SPRUNG_SHARE], sprung_cg_height(params) - params[VP.ROLL_AXIS_HEIGHT]
    if params[VP.ROLL_STIFFNESS] <= m_s * GRAVITY * arm:
        raise VehicleFileError(f"{path}: [chassis] roll_stiffness_nm_per_rad: {params[VP.ROLL_STIFFNESS]!r} "
                               f"does not hold the body up (needs > m_s g e = {m_s * GRAVITY * arm:.0f})")
    return Vehicle(name=path.stem, params=params, sensors=sensors, source=str(path))


def sprung_cg_height(params: np.ndarray) -> float:
    """Height of the sprung mass' CG [m]: the unsprung mass (1 - share) sits at the wheel centres, and the
    whole car's CG is at ``cg_height_m``, so m h = m_s h_s + m_u r."""
    share = params[VP.SPRUNG_SHARE]
    return float((params[VP.CG_HEIGHT] - (1.0 - share) * params[VP.WHEEL_RADIUS]) / share)


def roll_gradient_rad_per_mps2(params: np.ndarray) -> float:
    """Steady-state roll angle per lateral specific force [rad per m/s^2]: m_s e / (K_phi - m_s g e)."""
    m_s = params[VP.MASS] * params[VP.SPRUNG_SHARE]
    arm = sprung_cg_height(params) - params[VP.ROLL_AXIS_HEIGHT]
    return float(m_s * arm / (params[VP.ROLL_STIFFNESS] - m_s * GRAVITY * arm))
