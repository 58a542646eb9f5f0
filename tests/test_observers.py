"""Longitudinal force observer (22), friction circle (25) and low-pass (51)."""
import math

import numpy as np
import pytest

from estimator.kernels.observers import (force_observer_prime, force_observer_step, friction_circle_clamp,
                                         lowpass51)

RADIUS, INERTIA, CUTOFF, DT = 0.30, 1.2, 60.0, 0.01


def _wheel(fx, omega, omega_dot):
    """Motor torque that makes a wheel of the given motion carry tire force fx: I_w omega' = T - r F_x."""
    return RADIUS * fx + INERTIA * omega_dot


def _run_observer(t, torque, omega):
    memory = np.zeros(8)
    force_observer_prime(memory, 1, torque[0], omega[0], CUTOFF, DT)
    return np.array([force_observer_step(memory, 1, torque[k], omega[k], RADIUS, INERTIA, CUTOFF, DT)
                     for k in range(t.size)])


def test_observer_recovers_a_force_step_with_the_lag_of_its_cutoff():
    """A step in F_x under a constantly accelerating wheel: the estimate is F_x through w_d/(s + w_d)."""
    t = np.arange(0.0, 1.0, DT)
    alpha = 15.0  # [rad/s^2] the wheel's acceleration, a ramp in omega
    omega = 60.0 + alpha * t
    fx = np.where(t >= 0.3, 1200.0, 200.0)
    estimate = _run_observer(t, _wheel(fx, omega, alpha), omega)
    # before the step: exactly the force, the wheel's inertia term fully compensated (a ZOH would not)
    assert np.abs(estimate[(t > 0.2) & (t < 0.3)] - 200.0).max() < 1e-3
    # after it: the first-order lag of cut-off w_d (time constant 1/w_d = 16.7 ms)
    after = t >= 0.3
    lagged = 200.0 + 1000.0 * (1.0 - np.exp(-CUTOFF * (t[after] - 0.3 + DT / 2)))
    assert np.abs(estimate[after] - lagged).max() < 0.05 * 1000.0
    k63 = np.argmax(estimate[after] >= 200.0 + 0.632 * 1000.0)
    assert abs(k63 * DT - 1.0 / CUTOFF) <= DT
    assert abs(estimate[-1] - 1200.0) < 1e-6


def test_observer_follows_a_slow_sine_with_the_phase_lag_of_its_cutoff():
    t = np.arange(0.0, 4.0, DT)
    f_hz = 2.0
    w = 2 * math.pi * f_hz
    omega = 80.0 + 3.0 * np.sin(2 * math.pi * 0.7 * t)
    omega_dot = 3.0 * 2 * math.pi * 0.7 * np.cos(2 * math.pi * 0.7 * t)
    fx = 800.0 * np.sin(w * t)
    estimate = _run_observer(t, _wheel(fx, omega, omega_dot), omega)
    gain = CUTOFF / math.hypot(CUTOFF, w)
    phase = math.atan2(w, CUTOFF)
    expected = 800.0 * gain * np.sin(w * t - phase)
    settled = t > 1.0
    assert np.abs(estimate[settled] - expected[settled]).max() < 0.02 * 800.0


def test_observer_cold_start_has_no_derivative_kick():
    t = np.arange(0.0, 0.2, DT)
    omega = np.full(t.size, 90.0)
    estimate = _run_observer(t, _wheel(np.full(t.size, 300.0), omega, 0.0), omega)
    np.testing.assert_allclose(estimate, 300.0, atol=1e-9)


def test_friction_circle_limits_the_resultant_and_keeps_the_sign():
    rng = np.random.default_rng(21)
    mu = 0.9
    for _ in range(2000):
        fz = rng.uniform(500.0, 8000.0)
        fy = rng.uniform(-1.2, 1.2) * mu * fz
        fx = rng.uniform(-1.5, 1.5) * mu * fz
        clamped = friction_circle_clamp(fx, fy, fz, mu)
        if abs(fy) >= mu * fz:
            assert clamped == 0.0
            continue
        assert clamped**2 + fy**2 <= (mu * fz) ** 2 * (1 + 1e-12)
        assert clamped * fx >= 0.0
        if fx**2 + fy**2 <= (mu * fz) ** 2:
            assert clamped == fx
        else:
            assert clamped**2 + fy**2 == pytest.approx((mu * fz) ** 2, rel=1e-12)
    for unloaded in (0.0, -50.0):  # a lifted tire (a hub reading no load): no friction, so no F_x
        assert friction_circle_clamp(1234.0, 100.0, unloaded, mu) == 0.0
        assert friction_circle_clamp(-1234.0, 0.0, unloaded, mu) == 0.0


def test_lowpass51_step_response_and_dc_gain():
    time_constant, sample = 0.03, 0.01
    y = 0.0
    for k in range(1, 200):
        y = lowpass51(y, 1.0, time_constant, sample)
        assert y == pytest.approx(1.0 - (time_constant / (time_constant + sample)) ** k, rel=1e-12)
    assert y == pytest.approx(1.0, abs=1e-12)
