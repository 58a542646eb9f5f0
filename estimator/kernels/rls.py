"""Recursive least squares with forgetting factor (18)-(21), and the regressors of (13)/(14), (9)/(12).

Each RLS works on noise-normalised rows (y / sigma, phi / sigma), so its P is the covariance of theta in
the parameter's own units: P0 is a prior variance, sqrt(P) a standard deviation, and a persisted
(value, variance) restores straight into (theta, P). The update runs only when the caller saw
excitation; otherwise theta and P freeze (no covariance wind-up on straight roads). theta is clamped to
its physical bounds after every update, and P never exceeds its initial value.

Regressor sets:
  (a) paper (17): two scalar RLS, (13) F_f = 2 C_f delta and (14) F_r = 2 l C_r gamma / v_x;
  (b) coupled (16): theta = [C_f/C_r, C_f] on (9) F_f = (C_f/C_r) F_r + 2 C_f (delta - l gamma/v_x) and the
      corrected (12) (v + d gamma/2) F_fr - (v - d gamma/2) F_fl = d gamma delta C_f;
  (c) sideslip-aware hook: F_f = 2 C_f (delta - beta_hat - l_f gamma/v_x), F_r = 2 C_r (l_r gamma/v_x - beta_hat).
"""
from numba import njit


@njit(cache=True)
def rls_scalar_update(block, phi, y, sigma, forgetting, lower, upper, max_variance):
    """One scalar RLS step (18)-(21) on y = phi theta; block = [theta, P]. Returns the prior error e [y units].

    sigma [y units] normalises the row; lower/upper clamp theta; max_variance caps P.
    """
    theta = block[0]
    variance = block[1]
    phi_n = phi / sigma
    error = (y - phi * theta)  # (18)
    denom = forgetting + phi_n * variance * phi_n
    gain = variance * phi_n / denom  # (19)
    variance = (variance - gain * phi_n * variance) / forgetting  # (20)
    theta = theta + gain * error / sigma  # (21)
    block[0] = min(max(theta, lower), upper)
    block[1] = min(variance, max_variance)
    return error


@njit(cache=True)
def rls_pair_update(theta, cov, phi0, phi1, y, sigma, forgetting, max_variance0, max_variance1):
    """One 2-parameter RLS step (18)-(21): theta[2], cov[4] (2x2 row-major), row phi = [phi0, phi1].

    Returns the prior error e. Clamping is left to the caller (the bounds depend on the parameterisation).
    """
    p0 = phi0 / sigma
    p1 = phi1 / sigma
    error = y - (phi0 * theta[0] + phi1 * theta[1])  # (18)
    pp0 = cov[0] * p0 + cov[1] * p1  # P phi
    pp1 = cov[2] * p0 + cov[3] * p1
    denom = forgetting + p0 * pp0 + p1 * pp1
    k0 = pp0 / denom  # (19)
    k1 = pp1 / denom
    c00 = (cov[0] - k0 * pp0) / forgetting  # (20)
    c01 = (cov[1] - k0 * pp1) / forgetting
    c11 = (cov[3] - k1 * pp1) / forgetting
    theta[0] += k0 * error / sigma  # (21)
    theta[1] += k1 * error / sigma
    off = c01  # symmetric by construction; keep it exactly so
    c00 = min(c00, max_variance0)
    c11 = min(c11, max_variance1)
    limit = 0.999 * (c00 * c11) ** 0.5  # keep P positive definite after the caps
    off = min(max(off, -limit), limit)
    cov[0] = c00
    cov[1] = off
    cov[2] = off
    cov[3] = c11
    return error


@njit(cache=True)
def paper_regressors(steer, yaw_rate, speed, wheelbase):
    """(17): regressors of (13) and (14): (phi_front, phi_rear) = (2 delta_f, 2 l gamma / v_x)."""
    return 2.0 * steer, 2.0 * wheelbase * yaw_rate / speed


@njit(cache=True)
def coupled_regressors(steer, yaw_rate, speed, front_force, rear_force, front_left_force,
                       front_right_force, wheelbase, track):
    """(16): the two rows for theta = [C_f/C_r, C_f].

    Returns (y9, phi9_0, phi9_1, y12, phi12_1): (9) y = F_f, phi = [F_r, 2 (delta - l gamma/v_x)];
    (12) corrected, y = (v + d gamma/2) F_fr - (v - d gamma/2) F_fl, phi = [0, d gamma delta].
    """
    y9 = front_force
    phi9_0 = rear_force
    phi9_1 = 2.0 * (steer - wheelbase * yaw_rate / speed)
    # (12) corrected: with y to the left the left wheel is the inner, slower one
    y12 = (speed + 0.5 * track * yaw_rate) * front_right_force - (speed - 0.5 * track * yaw_rate) * front_left_force
    phi12_1 = track * yaw_rate * steer
    return y9, phi9_0, phi9_1, y12, phi12_1


@njit(cache=True)
def sideslip_regressors(steer, yaw_rate, speed, beta_estimate, lf, lr):
    """Hook (c): regressors with a sideslip estimate, the linear tire model (6)/(7) with beta known.

    (phi_front, phi_rear) = (2 (delta - beta_hat - l_f gamma/v_x), 2 (l_r gamma/v_x - beta_hat)).
    """
    return 2.0 * (steer - beta_estimate - lf * yaw_rate / speed), 2.0 * (lr * yaw_rate / speed - beta_estimate)
