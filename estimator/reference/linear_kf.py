"""The data authors' linear bicycle Kalman filter, as a plain numpy reference (tests and docs only).

The approach of ``BetaStanfordLinear.m`` (MBDS sideslip-angle dataset, Leanza et al. 2021): states
``x = [beta, gamma]`` (sideslip at the CG [rad], yaw rate [rad/s]), a single-track model with LINEAR tires
and FIXED axle cornering stiffness (the authors: C_f = 70,000 and C_r = 120,000 N/rad per axle), inputs the
road-wheel angle delta and the speed v_x, measurements the yaw rate and the lateral acceleration a_y::

    beta'  = -(C_f + C_r)/(m v_x) beta - (1 + (l_f C_f - l_r C_r)/(m v_x^2)) gamma + C_f/(m v_x) delta
    gamma' = -(l_f C_f - l_r C_r)/I_z beta - (l_f^2 C_f + l_r^2 C_r)/(I_z v_x) gamma + l_f C_f/I_z delta
    a_y    = -(C_f + C_r)/m beta - (l_f C_f - l_r C_r)/(m v_x) gamma + C_f/m delta
    gamma_measured = gamma

What differs from the authors' script (on purpose):

* Discretisation: exact zero-order hold (``A_d = exp(A dt)``, ``B_d = int_0^dt exp(A s) ds B``, from one
  matrix exponential of the augmented matrix ``[[A, B], [0, 0]] dt``), with v_x held over the step. The
  script uses forward Euler.
* Noise: plain sensor-level values, fixed a priori (:data:`DEFAULT_NOISE`), not fitted to the truth and not
  taken from the run. Process noise enters, as in the script, through the steering input: the road-wheel
  angle is uncertain by ``steer_rad`` per sample (sensor, backlash, steering compliance), so
  ``Q_d = B_d steer^2 B_d^T``. Measurement noise: the yaw-rate gyro and the lateral accelerometer (including
  body vibration). The script instead takes the measurement noise from high-pass-filtered data and the input
  noise from the high-passed steering angle multiplied by 1000.
* The first state is beta itself (``v_y = v_x tan beta`` if wanted); the filter starts at ``x = 0`` with a
  wide ``P0`` (:data:`P0_DIAG`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

AUTHORS_FRONT_AXLE_STIFFNESS = 70_000.0  # [N/rad] per axle (35k per tire), BetaStanfordLinear.m
AUTHORS_REAR_AXLE_STIFFNESS = 120_000.0  # [N/rad] per axle (60k per tire)
MIN_SPEED_MPS = 1.0  # below this the model is held at this speed (1/v_x terms)
P0_DIAG = (math.radians(5.0) ** 2, math.radians(10.0) ** 2)  # [rad^2, (rad/s)^2] initial covariance


@dataclass(frozen=True)
class LinearKFNoise:
    """Sensor-level noise of the linear KF (1 sigma per 10 ms sample unless stated)."""

    steer_rad: float = math.radians(0.25)  # road-wheel angle input (sensor + backlash + compliance)
    yaw_rate_rad_s: float = math.radians(0.3)  # yaw-rate gyro
    lat_accel_mps2: float = 1.0  # lateral accelerometer, body vibration included


DEFAULT_NOISE = LinearKFNoise()


def _expm(m: np.ndarray) -> np.ndarray:
    """Matrix exponential of a small matrix: scaling and squaring with a Taylor series (plain numpy)."""
    norm = float(np.max(np.sum(np.abs(m), axis=1)))
    squarings = max(0, int(math.ceil(math.log2(norm / 0.25)))) if norm > 0.25 else 0
    a = m / (2.0 ** squarings)
    term = np.eye(m.shape[0])
    out = term.copy()
    for k in range(1, 16):
        term = term @ a / k
        out = out + term
    for _ in range(squarings):
        out = out @ out
    return out


def bicycle_matrices(speed: float, mass: float, lf: float, lr: float, yaw_inertia: float,
                     front_axle_stiffness: float, rear_axle_stiffness: float):
    """Continuous (A, B) of the state and (C, D) of the measurements [a_y, gamma] at speed v_x."""
    v = max(float(speed), MIN_SPEED_MPS)
    cf, cr = front_axle_stiffness, rear_axle_stiffness
    a = np.array([[-(cf + cr) / (mass * v), -1.0 - (lf * cf - lr * cr) / (mass * v * v)],
                  [-(lf * cf - lr * cr) / yaw_inertia, -(lf * lf * cf + lr * lr * cr) / (yaw_inertia * v)]])
    b = np.array([cf / (mass * v), lf * cf / yaw_inertia])
    c = np.array([[-(cf + cr) / mass, -(lf * cf - lr * cr) / (mass * v)],
                  [0.0, 1.0]])
    d = np.array([cf / mass, 0.0])
    return a, b, c, d


def discretise(a: np.ndarray, b: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold (A_d, B_d) from the augmented matrix exponential."""
    n = a.shape[0]
    aug = np.zeros((n + 1, n + 1))
    aug[:n, :n] = a
    aug[:n, n] = b
    e = _expm(aug * dt)
    return e[:n, :n], e[:n, n]


def _vehicle_values(vehicle) -> tuple[float, float, float, float]:
    if isinstance(vehicle, dict):
        return (float(vehicle["mass_kg"]), float(vehicle["lf_m"]), float(vehicle["lr_m"]),
                float(vehicle["yaw_inertia_kgm2"]))
    return float(vehicle.mass_kg), float(vehicle.lf_m), float(vehicle.lr_m), float(vehicle.yaw_inertia_kgm2)


def run_linear_kf(table_columns, vehicle, front_axle_stiffness: float, rear_axle_stiffness: float, *,
                  noise: LinearKFNoise = DEFAULT_NOISE, return_std: bool = False):
    """beta [rad] per row of a table, causally from the first row.

    ``table_columns``: a mapping with ``t_s``, ``delta_rad`` (road-wheel angle), ``vx_mps``,
    ``yaw_rate_rad_s`` and ``ay_mps2`` (SI, one value per row). ``vehicle``: a config ``VehicleConfig``
    (or a dict with ``mass_kg``, ``lf_m``, ``lr_m``, ``yaw_inertia_kgm2``). Stiffness per AXLE [N/rad].
    With ``return_std`` also the filter's 1-sigma of beta [rad] per row.
    """
    t = np.asarray(table_columns["t_s"], dtype=np.float64)
    delta = np.asarray(table_columns["delta_rad"], dtype=np.float64)
    vx = np.asarray(table_columns["vx_mps"], dtype=np.float64)
    y = np.stack([np.asarray(table_columns["ay_mps2"], dtype=np.float64),
                  np.asarray(table_columns["yaw_rate_rad_s"], dtype=np.float64)], axis=1)
    mass, lf, lr, yaw_inertia = _vehicle_values(vehicle)
    r = np.diag([noise.lat_accel_mps2 ** 2, noise.yaw_rate_rad_s ** 2])
    q_steer = noise.steer_rad ** 2
    n = t.shape[0]
    beta = np.zeros(n)
    beta_std = np.zeros(n)
    x = np.zeros(2)
    p = np.diag(P0_DIAG)
    for i in range(n):
        if i > 0:  # predict over [t_{i-1}, t_i] with the inputs held (ZOH)
            a, b, _, _ = bicycle_matrices(vx[i - 1], mass, lf, lr, yaw_inertia,
                                          front_axle_stiffness, rear_axle_stiffness)
            ad, bd = discretise(a, b, float(t[i] - t[i - 1]))
            x = ad @ x + bd * delta[i - 1]
            p = ad @ p @ ad.T + q_steer * np.outer(bd, bd)
        _, _, c, d = bicycle_matrices(vx[i], mass, lf, lr, yaw_inertia, front_axle_stiffness, rear_axle_stiffness)
        s = c @ p @ c.T + r
        gain = np.linalg.solve(s, c @ p).T  # P C^T S^-1 (S, P symmetric)
        x = x + gain @ (y[i] - c @ x - d * delta[i])
        ikc = np.eye(2) - gain @ c
        p = ikc @ p @ ikc.T + gain @ r @ gain.T  # Joseph form
        beta[i] = x[0]
        beta_std[i] = math.sqrt(max(p[0, 0], 0.0))
    return (beta, beta_std) if return_std else beta
