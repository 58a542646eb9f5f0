"""Plain numpy RLS with forgetting factor, (18)-(21) as printed, on noise-normalised rows; no numba."""
import numpy as np


def rls_step(theta, cov, phi, y, forgetting, sigma=1.0):
    """One RLS step on y = phi^T theta (+ noise of std sigma). Returns (theta, cov, prior error)."""
    phi = np.asarray(phi, dtype=float) / sigma
    y_n = y / sigma
    error = y_n - phi @ theta  # (18)
    gain = cov @ phi / (forgetting + phi @ cov @ phi)  # (19)
    cov = (cov - np.outer(cov @ phi, phi @ cov) / (forgetting + phi @ cov @ phi)) / forgetting  # (20)
    theta = theta + gain * error  # (21)
    return theta, cov, error * sigma


def rls_scalar_step(theta, variance, phi, y, forgetting, sigma, lower, upper, max_variance):
    """The kernel's scalar variant: rls_step with theta clamped to [lower, upper] and P capped."""
    t, c, e = rls_step(np.array([theta]), np.array([[variance]]), [phi], y, forgetting, sigma)
    return float(np.clip(t[0], lower, upper)), float(min(c[0, 0], max_variance)), e
