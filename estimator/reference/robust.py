"""Plain numpy twin of kernels/robust.py (the joint DD1 filter of Mode.ROBUST), for the cross-check test.

Written from the equations with matrices and numpy's QR, not from the kernel's loops: the divided
differences (44)/(48), the a priori step (42)/(43), the gain (35)/(47)/(50), the update (34) and the
square-root Joseph form of (40), on the state of the kernel's docstring.
"""
from __future__ import annotations

import math

import numpy as np

from estimator.kernels.slots import IN, OUT, P

H = math.sqrt(3.0)  # interval length h of (44)/(48)
BETA, GAMMA, ALPHA_F, ALPHA_R, LN_CF, LN_CR, BIAS, CURVATURE, LOAD_SENS = range(9)
N = 9
AXLE_LOAD_FLOOR = 500.0
TIRE_LOAD_FLOOR = 100.0
INVALID_FORCE_STD = 1.0e6
CURVATURE_MAX = 2.0
LOAD_SENSITIVITY_MAX = 0.9


def tria(a: np.ndarray) -> np.ndarray:
    """Lower-triangular S with S S^T = A A^T and a non-negative diagonal (QR of A^T)."""
    r = np.linalg.qr(a.T, mode="r")[: a.shape[0], :]
    s = r.T.copy()
    signs = np.where(np.diag(s) < 0.0, -1.0, 1.0)
    return s * signs[np.newaxis, :]


class RobustReference:
    """State x [9], square root S [9, 9] and the few remembered inputs of the robust filter."""

    def __init__(self, params: np.ndarray):
        self.p = np.asarray(params, dtype=np.float64)
        p = self.p
        self.x = np.zeros(N)
        self.x[LN_CF] = self.x[LN_CR] = math.log(p[P.STIFFNESS_INIT])
        self.x[CURVATURE] = p[P.ROBUST_TIRE_CURVATURE_INIT]
        beta0 = p[P.DD1_P0_BETA]
        stiff0 = p[P.ROBUST_P0_STIFFNESS_REL]
        shape0 = p[P.ROBUST_TIRE_SHAPE_STD]
        self.s = np.diag([beta0, 10.0 * p[P.DD1_R_YAW_RATE], beta0, beta0, stiff0, stiff0,
                          p[P.ROBUST_P0_GYRO_BIAS], shape0, shape0])
        self.prev: tuple | None = None
        self.since_excitation = 1.0e9
        self.axle_load = np.array([AXLE_LOAD_FLOOR, AXLE_LOAD_FLOOR])
        self.transfer2 = np.zeros(2)

    # ---- model
    def f(self, x, u, dt):
        """(33) with midpoint inputs u = (v_x, delta, yaw accel, a_y, a_x)."""
        p = self.p
        vx, delta, yaw_accel, ay, ax = u
        beta_rate = ay / vx - x[GAMMA] - x[BETA] * ax / vx
        beta_mid = x[BETA] + 0.5 * dt * beta_rate
        gamma_mid = x[GAMMA] + 0.5 * dt * yaw_accel
        alpha_f = delta - math.atan(beta_mid + p[P.LF] * gamma_mid / vx)  # (6)
        alpha_r = -math.atan(beta_mid - p[P.LR] * gamma_mid / vx)  # (7)
        lag = 1.0 - math.exp(-dt * vx / p[P.RELAXATION_LENGTH])  # (23), tau = sigma / v_x
        out = x.copy()
        out[BETA] = x[BETA] + dt * (ay / vx - gamma_mid - x[BETA] * ax / vx)
        out[GAMMA] = x[GAMMA] + dt * yaw_accel
        out[ALPHA_F] = x[ALPHA_F] + lag * (alpha_f - x[ALPHA_F])
        out[ALPHA_R] = x[ALPHA_R] + lag * (alpha_r - x[ALPHA_R])
        return out

    def g(self, x):
        """(32): gyro, front and rear axle force through the bent, load-sensitive tire curve."""
        forces = []
        for log_c, alpha, axle in ((LN_CF, ALPHA_F, 0), (LN_CR, ALPHA_R, 1)):
            c = math.exp(x[log_c]) * (1.0 - x[LOAD_SENS] * self.transfer2[axle])
            linear = 2.0 * c * x[alpha]
            w = linear / self.axle_load[axle]
            forces.append(linear * (1.0 - x[CURVATURE] * w * w))
        return np.array([x[GAMMA] + x[BIAS], forces[0], forces[1]])

    # ---- one cycle
    def update(self, inputs: np.ndarray, outputs: np.ndarray) -> np.ndarray:
        """One cycle; outputs carries VX, STEER_ANGLE, FX_*, YAW_MOMENT and gets the robust slots."""
        p = self.p
        out = outputs.copy()
        dt = min(max(inputs[IN.DT], 0.1 * p[P.DT]), 10.0 * p[P.DT])
        vx, delta, gyro = out[OUT.VX], out[OUT.STEER_ANGLE], inputs[IN.YAW_RATE]
        front_ok = inputs[IN.TIRE_FL_OK] == 1.0 and inputs[IN.TIRE_FR_OK] == 1.0
        rear_ok = inputs[IN.TIRE_RL_OK] == 1.0 and inputs[IN.TIRE_RR_OK] == 1.0
        moving = (vx >= p[P.MIN_SPEED] and inputs[IN.IMU_OK] == 1.0 and inputs[IN.STEERING_OK] == 1.0)
        if not moving:
            self.prev = None
            self.since_excitation += dt
            return self._outputs(out, front_ok, rear_ok, False)
        fy = np.array([inputs[IN.FY_FL] + inputs[IN.FY_FR], inputs[IN.FY_RL] + inputs[IN.FY_RR]])
        excited = ((abs(delta) > p[P.GATE_STEER] or abs(self.x[GAMMA]) > p[P.GATE_YAW_RATE])
                   and abs(inputs[IN.LAT_ACCEL]) > p[P.GATE_LAT_ACCEL])
        for axle, ok, (left, right) in ((0, front_ok, (IN.FZ_FL, IN.FZ_FR)), (1, rear_ok, (IN.FZ_RL, IN.FZ_RR))):
            if ok:
                zl, zr = max(inputs[left], 0.0), max(inputs[right], 0.0)
                self.axle_load[axle] = max(inputs[left] + inputs[right], AXLE_LOAD_FLOOR)
                ratio = min((zl - zr) / max(zl + zr, AXLE_LOAD_FLOOR), 1.0)
                self.transfer2[axle] = ratio * ratio if excited else 0.0
        front_body = fy[0] * math.cos(delta) + (out[OUT.FX_FL] + out[OUT.FX_FR]) * math.sin(delta)
        yaw_accel = ((p[P.LF] * front_body - p[P.LR] * fy[1] + out[OUT.YAW_MOMENT]) / p[P.YAW_INERTIA]
                     if front_ok and rear_ok else 0.0)
        now = (vx, delta, yaw_accel, inputs[IN.LAT_ACCEL], inputs[IN.LONG_ACCEL])
        if self.prev is not None:
            mid = tuple(0.5 * (a + b) for a, b in zip(self.prev, now))
            self._predict(mid, dt, front_ok and rear_ok)
            self.since_excitation = 0.0 if excited else self.since_excitation + dt
            # C learns only while the kinematics move beta: |a_y / v_x - gamma| > 1 x gyro noise
            learn = excited and abs(mid[3] / vx - self.x[GAMMA]) > 1.0 * p[P.DD1_R_YAW_RATE]
            self._correct(inputs, out, gyro, fy, front_ok, rear_ok, learn and front_ok, learn and rear_ok)
        else:
            self.x[GAMMA] = gyro - self.x[BIAS]
        self.prev = now
        return self._outputs(out, front_ok, rear_ok, True)

    def _predict(self, u, dt, forces_ok):
        p = self.p
        sxx = np.column_stack([(self.f(self.x + H * self.s[:, j], u, dt) - self.f(self.x - H * self.s[:, j], u, dt))
                               / (2.0 * H) for j in range(N)])  # (44)
        self.x = self.f(self.x, u, dt)  # (42)
        prior_var = np.sum(sxx ** 2, axis=1)
        vx, ay = u[0], u[3]
        mass = p[P.MASS]
        axle_noise = math.sqrt(2.0) * p[P.ROBUST_R_FORCE_ABS] + p[P.ROBUST_R_FORCE_REL] * abs(ay) * mass * 0.5
        q = np.zeros(N)
        q[BETA] = math.sqrt(p[P.ROBUST_Q_BETA] ** 2 * dt + (dt * p[P.ROBUST_R_LAT_ACCEL] / vx) ** 2)
        q[GAMMA] = (dt * math.hypot(p[P.LF], p[P.LR]) * axle_noise / p[P.YAW_INERTIA] if forces_ok
                    else p[P.DD1_Q_YAW_RATE] * math.sqrt(dt))
        q[ALPHA_F] = (1.0 - math.exp(-dt * vx / p[P.RELAXATION_LENGTH])) * p[P.ROBUST_R_STEER]
        walk = {LN_CF: (p[P.ROBUST_Q_STIFFNESS_REL], p[P.ROBUST_P0_STIFFNESS_REL]),
                LN_CR: (p[P.ROBUST_Q_STIFFNESS_REL], p[P.ROBUST_P0_STIFFNESS_REL]),
                CURVATURE: (p[P.ROBUST_TIRE_SHAPE_STD], p[P.ROBUST_TIRE_SHAPE_STD]),
                LOAD_SENS: (p[P.ROBUST_TIRE_SHAPE_STD], p[P.ROBUST_TIRE_SHAPE_STD])}
        for i, (density, cap) in walk.items():  # random walks that stop at their initial std
            q[i] = math.sqrt(min(density ** 2 * dt, max(cap ** 2 - prior_var[i], 0.0)))
        q[BIAS] = p[P.ROBUST_Q_GYRO_BIAS] * math.sqrt(dt)
        self.s = tria(np.hstack([sxx, np.diag(q)]))  # (43), (45)

    def _force_std(self, inputs, outputs, predicted, names):
        p = self.p
        fl, fr, zl, zr, xl, xr = names
        tire = p[P.ROBUST_R_FORCE_REL] * 0.5 * abs(predicted) + p[P.ROBUST_R_FORCE_ABS]
        use = max(math.hypot(inputs[fl], outputs[xl]) / (p[P.FRICTION_COEFFICIENT] * max(inputs[zl], TIRE_LOAD_FLOOR)),
                  math.hypot(inputs[fr], outputs[xr]) / (p[P.FRICTION_COEFFICIENT] * max(inputs[zr], TIRE_LOAD_FLOOR)))
        return math.sqrt(2.0) * tire * (1.0 + (use / p[P.ROBUST_FRICTION_UTILISATION]) ** 4)

    def _correct(self, inputs, outputs, gyro, fy, front_ok, rear_ok, gate_front, gate_rear):
        p = self.p
        y_bar = self.g(self.x)  # (46)
        std = np.array([
            p[P.DD1_R_YAW_RATE],
            self._force_std(inputs, outputs, y_bar[1], (IN.FY_FL, IN.FY_FR, IN.FZ_FL, IN.FZ_FR, OUT.FX_FL, OUT.FX_FR))
            if front_ok
            else INVALID_FORCE_STD,
            self._force_std(inputs, outputs, y_bar[2], (IN.FY_RL, IN.FY_RR, IN.FZ_RL, IN.FZ_RR, OUT.FX_RL, OUT.FX_RR))
            if rear_ok
            else INVALID_FORCE_STD])
        nu = np.array([gyro - y_bar[0], fy[0] - y_bar[1] if front_ok else 0.0, fy[1] - y_bar[2] if rear_ok else 0.0])
        syx = np.column_stack([(self.g(self.x + H * self.s[:, j]) - self.g(self.x - H * self.s[:, j])) / (2.0 * H)
                               for j in range(N)])  # (48)
        py = syx @ syx.T + np.diag(std ** 2)  # (47)
        pxy = self.s @ syx.T  # (50)
        k = pxy @ np.linalg.inv(py)  # (35)
        if not gate_front:
            k[LN_CF] = 0.0
        if not gate_rear:
            k[LN_CR] = 0.0
        if not (gate_front and gate_rear):
            k[CURVATURE] = 0.0
            k[LOAD_SENS] = 0.0
        self.x = self.x + k @ nu  # (34)
        self.x[LN_CF] = min(max(self.x[LN_CF], math.log(p[P.STIFFNESS_MIN])), math.log(p[P.STIFFNESS_MAX]))
        self.x[LN_CR] = min(max(self.x[LN_CR], math.log(p[P.STIFFNESS_MIN])), math.log(p[P.STIFFNESS_MAX]))
        self.x[CURVATURE] = min(max(self.x[CURVATURE], 0.0), CURVATURE_MAX)
        self.x[LOAD_SENS] = min(max(self.x[LOAD_SENS], 0.0), LOAD_SENSITIVITY_MAX)
        self.s = tria(np.hstack([self.s - k @ syx, k * std[np.newaxis, :]]))  # (40), Joseph form

    def covariance(self) -> np.ndarray:
        return self.s @ self.s.T

    def _outputs(self, out, front_ok, rear_ok, moving):
        p = self.p
        cov = self.covariance()
        for axle, log_c, c_slot, std_slot, valid_slot, ok in ((0, LN_CF, OUT.CF, OUT.CF_STD, OUT.CF_VALID, front_ok),
                                                              (1, LN_CR, OUT.CR, OUT.CR_STD, OUT.CR_VALID, rear_ok)):
            r2 = self.transfer2[axle]
            value = math.exp(self.x[log_c]) * (1.0 - self.x[LOAD_SENS] * r2)
            grad = np.zeros(N)
            grad[log_c] = 1.0
            grad[LOAD_SENS] = -r2 / (1.0 - self.x[LOAD_SENS] * r2)
            rel_std = math.sqrt(max(grad @ cov @ grad, 0.0))
            out[c_slot] = value
            out[std_slot] = value * rel_std
            out[valid_slot] = float(moving and ok and self.since_excitation <= p[P.VALID_EXCITATION_HOLD]
                                    and rel_std < p[P.VALID_STIFFNESS_REL_STD])
        out[OUT.BETA_RAW] = self.x[BETA]
        out[OUT.BETA_STD] = math.sqrt(cov[BETA, BETA])
        out[OUT.BETA_VALID] = float(moving and out[OUT.BETA_STD] < p[P.VALID_BETA_STD])
        return out
