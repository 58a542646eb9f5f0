"""Plain numpy DD1 filter (Norgaard, Poulsen & Ravn 2000) and the paper's 6-state model (31)/(32).

Readable twin of estimator.kernels.dd1 / model, written from the equations; no numba. Triangularisation
uses numpy's QR (LAPACK) and normalises the factor to a non-negative diagonal, which makes it unique, so
the kernel's Householder result must agree with it.
"""
import math

import numpy as np

from estimator.kernels.slots import P

H = math.sqrt(3.0)
MAX_SUBSTEP = 0.01  # [s] longest integration sub-step of (31), as in the kernel


def triangularise(compound: np.ndarray) -> np.ndarray:
    """Lower-triangular L (rows x rows), diag >= 0, with L L^T = compound compound^T."""
    r = np.linalg.qr(compound.T, mode="r")
    lower = r.T[:, : compound.shape[0]].copy()
    signs = np.where(np.diag(lower) < 0.0, -1.0, 1.0)
    return lower * signs


def dd1_step(f, g, x_hat, s_hat, s_q, s_r, y, constrain=None):
    """One DD1 step: time update through f, measurement update with y through g.

    x_hat[n], s_hat[n, n] (P = S S^T), s_q[n, nq], s_r[m, m] square roots of Q and R.
    Returns (x_hat, s_hat) at the next step.
    """
    n = x_hat.size
    # time update: (42), (44), (45), (43)
    s_xx = np.column_stack([(f(x_hat + H * s_hat[:, j]) - f(x_hat - H * s_hat[:, j])) / (2 * H) for j in range(n)])
    x_bar = f(x_hat)
    s_bar = triangularise(np.hstack([s_xx, s_q]))
    # measurement update: (46), (48) with both points at x_bar (corrected), (47), (49)
    y_bar = g(x_bar)
    s_yx = np.column_stack([(g(x_bar + H * s_bar[:, j]) - g(x_bar - H * s_bar[:, j])) / (2 * H) for j in range(n)])
    s_y = triangularise(np.hstack([s_yx, s_r]))
    p_xy = s_bar @ s_yx.T  # (50)
    gain = p_xy @ np.linalg.inv(s_y @ s_y.T)  # (35)
    x_new = x_bar + gain @ (y - y_bar)  # (34)
    s_new = triangularise(np.hstack([s_bar - gain @ s_yx, gain @ s_r]))  # (40), square-root form
    if constrain is not None:
        x_new = constrain(x_new)
    return x_new, s_new


def vehicle_model(params: np.ndarray, speed: float, steer: float, fx: np.ndarray, dt: float):
    """(f, g, constrain) of the corrected (31)/(32) at one cycle's inputs (29); fx = [F_fl, F_fr, F_rl, F_rr]^x."""
    m, lf, lr, iz, d = (params[P.MASS], params[P.LF], params[P.LR], params[P.YAW_INERTIA], params[P.TRACK])
    v = max(speed, params[P.MIN_SPEED])
    tau = params[P.RELAXATION_LENGTH] / v  # tau_f = tau_r = sigma_y / v_x
    mz = d * (fx[3] - fx[2] + (fx[1] - fx[0]) * math.cos(steer)) / 2.0  # (3) inside f2
    n_sub = max(1, math.ceil(dt / MAX_SUBSTEP - 1e-9))
    h = dt / n_sub
    decay = math.exp(-h / tau)

    def f(x):
        beta, gamma, ff, fr = x[:4]
        cf, cr = max(x[4], 0.0), max(x[5], 0.0)
        for _ in range(n_sub):
            dbeta = -gamma + ff * math.cos(steer) / (m * v) + fr / (m * v)  # f1
            dgamma = (lf * ff * math.cos(steer) - lr * fr + mz) / iz  # f2, corrected -l_r x4
            ff_ss = 2 * cf * (steer - beta - lf * gamma / v)  # f3 target (corrected 2 x5 u1)
            fr_ss = 2 * cr * (lr * gamma / v - beta)  # f4 target (corrected l_r)
            ff = ff_ss + (ff - ff_ss) * decay  # exact first-order lag (23)
            fr = fr_ss + (fr - fr_ss) * decay
            beta, gamma = beta + h * dbeta, gamma + h * dgamma
        return np.array([beta, gamma, ff, fr, x[4], x[5]])

    def g(x):
        return x[1:6].copy()  # (32)

    def constrain(x):
        x = x.copy()
        x[4:6] = np.clip(x[4:6], params[P.STIFFNESS_MIN], params[P.STIFFNESS_MAX])
        return x

    return f, g, constrain


def kalman_step(x, cov, f_matrix, u, h_matrix, q, r, y):
    """Textbook linear Kalman filter step: predict with x' = F x + u, then update with y = H x."""
    x_bar = f_matrix @ x + u
    p_bar = f_matrix @ cov @ f_matrix.T + q
    s = h_matrix @ p_bar @ h_matrix.T + r
    gain = np.linalg.solve(s, h_matrix @ p_bar).T  # P H^T S^-1 (S, P symmetric)
    x_new = x_bar + gain @ (y - h_matrix @ x_bar)
    ikh = np.eye(x.size) - gain @ h_matrix
    p_new = ikh @ p_bar @ ikh.T + gain @ r @ gain.T  # Joseph form
    return x_new, 0.5 * (p_new + p_new.T)
