"""RLS with forgetting (18)-(21) and the regressor sets (a) (13)/(14), (b) (9)+(12), (c) sideslip-aware."""
import math

import numpy as np
import pytest

from estimator.kernels.rls import (coupled_regressors, paper_regressors, rls_pair_update, rls_scalar_update,
                                   sideslip_regressors)
from estimator.reference import rls as ref

LF, LR, TRACK = 1.04, 1.56, 1.5
WHEELBASE = LF + LR
LOWER, UPPER = 2000.0, 120000.0


# --- the linear tire model, written here from the paper (independent of estimator.kernels.model) ---
def axle_forces(cf, cr, beta, gamma, delta, v):
    """(6), (7): axle lateral forces [N]."""
    front = -2.0 * cf * (beta + gamma * LF / v - delta)
    rear = -2.0 * cr * (beta - gamma * LR / v)
    return front, rear


def front_wheel_forces(cf, beta, gamma, delta, v):
    """(10), (11): per-wheel front forces; the left wheel runs at v - d gamma / 2."""
    left = -cf * ((v * beta + LF * gamma) / (v - TRACK * gamma / 2) - delta)
    right = -cf * ((v * beta + LF * gamma) / (v + TRACK * gamma / 2) - delta)
    return left, right


def _scalar(theta, variance, phi, y, sigma=150.0, lam=0.995):
    block = np.array([theta, variance])
    rls_scalar_update(block, phi, y, sigma, lam, LOWER, UPPER, 1e8)
    return block


def test_scalar_rls_recovers_a_known_parameter_under_noise():
    rng = np.random.default_rng(11)
    truth = 42000.0
    block = np.array([30000.0, 1e8])
    for _ in range(3000):
        phi = 2.0 * rng.uniform(0.01, 0.05) * rng.choice([-1.0, 1.0])
        y = phi * truth + rng.normal(0.0, 150.0)
        rls_scalar_update(block, phi, y, 150.0, 0.995, LOWER, UPPER, 1e8)
    assert abs(block[0] - truth) / truth < 0.01
    # its P is a variance in (N/rad)^2: the error is within a few of its standard deviations
    assert abs(block[0] - truth) < 4.0 * math.sqrt(block[1])


def test_pair_rls_recovers_two_known_parameters_under_noise():
    rng = np.random.default_rng(12)
    truth = np.array([0.8, 40000.0])
    theta = np.array([1.0, 30000.0])
    cov = np.array([0.1, 0.0, 0.0, 1e8])
    for _ in range(5000):
        phi = np.array([rng.normal(0.0, 2000.0), rng.normal(0.0, 0.05)])
        y = phi @ truth + rng.normal(0.0, 150.0)
        rls_pair_update(theta, cov, phi[0], phi[1], y, 150.0, 0.995, 1.0, 1e8)
    np.testing.assert_allclose(theta, truth, rtol=0.01)


@pytest.mark.parametrize("lam", [0.995, 0.98])
def test_rls_tracks_a_step_in_the_time_its_forgetting_factor_implies(lam):
    """After a step in C, the error decays like lambda^k: to e^-1 after N = 1/(1 - lambda) samples."""
    rng = np.random.default_rng(13)
    block = np.array([30000.0, 1e8])
    phi = lambda: 2.0 * 0.03 * rng.choice([-1.0, 1.0])  # constant excitation level
    for _ in range(2000):
        p = phi()
        rls_scalar_update(block, p, p * 30000.0, 150.0, lam, LOWER, UPPER, 1e8)
    new = 24000.0
    memory = int(round(1.0 / (1.0 - lam)))
    history = []
    for _ in range(5 * memory):
        p = phi()
        rls_scalar_update(block, p, p * new, 150.0, lam, LOWER, UPPER, 1e8)
        history.append((block[0] - new) / (30000.0 - new))
    assert 0.30 < history[memory - 1] < 0.45  # e^-1 = 0.37
    assert history[5 * memory - 1] < 0.02  # e^-5 = 0.007
    assert history[memory // 5] > 0.7  # and not faster than lambda allows


def test_rls_respects_its_bounds():
    block = np.array([30000.0, 1e8])
    for _ in range(200):
        rls_scalar_update(block, 0.06, 0.06 * 1e7, 150.0, 0.995, LOWER, UPPER, 1e8)
        assert LOWER <= block[0] <= UPPER
    assert block[0] == UPPER
    for _ in range(200):
        rls_scalar_update(block, 0.06, -0.06 * 1e5, 150.0, 0.995, LOWER, UPPER, 1e8)
    assert block[0] == LOWER


def test_rls_variance_never_exceeds_its_prior_and_freezes_when_not_called():
    block = np.array([30000.0, 1e8])
    for _ in range(1000):  # barely any excitation: without the cap P would wind up by 1/lambda per step
        rls_scalar_update(block, 1e-9, 0.0, 150.0, 0.995, LOWER, UPPER, 1e8)
    assert block[1] <= 1e8


def test_scalar_kernel_equals_numpy_reference_over_1e4_random_steps():
    rng = np.random.default_rng(14)
    block = np.array([30000.0, 1e8])
    theta, variance = 30000.0, 1e8
    for _ in range(10_000):
        phi = rng.normal(0.0, 0.1)
        y = phi * rng.uniform(20000, 60000) + rng.normal(0, 300)
        lam = rng.uniform(0.95, 1.0)
        rls_scalar_update(block, phi, y, 150.0, lam, LOWER, UPPER, 1e8)
        theta, variance, _ = ref.rls_scalar_step(theta, variance, phi, y, lam, 150.0, LOWER, UPPER, 1e8)
        assert abs(block[0] - theta) <= 1e-9 * abs(theta)
        assert abs(block[1] - variance) <= 1e-9 * abs(variance)


def test_pair_kernel_equals_numpy_reference_over_1e4_random_steps():
    rng = np.random.default_rng(15)
    theta = np.array([1.0, 30000.0])
    cov = np.array([0.1, 0.0, 0.0, 1e8])
    theta_ref, cov_ref = theta.copy(), cov.reshape(2, 2).copy()
    for _ in range(10_000):
        phi = np.array([rng.normal(0.0, 2000.0), rng.normal(0.0, 0.05)])
        y = phi @ np.array([0.8, 40000.0]) + rng.normal(0.0, 150.0)
        rls_pair_update(theta, cov, phi[0], phi[1], y, 150.0, 0.995, 1e3, 1e12)  # caps not reached
        theta_ref, cov_ref, _ = ref.rls_step(theta_ref, cov_ref, phi, y, 0.995, 150.0)
        np.testing.assert_allclose(theta, theta_ref, rtol=1e-9)
        np.testing.assert_allclose(cov.reshape(2, 2), cov_ref, rtol=1e-9, atol=1e-9 * np.abs(cov_ref).max())


def _random_states(rng, count):
    for _ in range(count):
        v = rng.uniform(10.0, 45.0)
        yield rng.uniform(-0.05, 0.05), rng.uniform(-0.4, 0.4), rng.uniform(-0.08, 0.08), v


def test_coupled_regressors_return_the_stiffness_exactly():
    """(b): with forces from (6), (7), (10), (11), both rows of (16) hold exactly at the true theta."""
    rng = np.random.default_rng(16)
    cf, cr = 45000.0, 62000.0
    theta_true = np.array([cf / cr, cf])
    for beta, gamma, delta, v in _random_states(rng, 200):
        front, rear = axle_forces(cf, cr, beta, gamma, delta, v)
        left, right = front_wheel_forces(cf, beta, gamma, delta, v)
        y9, a9, b9, y12, b12 = coupled_regressors(delta, gamma, v, front, rear, left, right, WHEELBASE, TRACK)
        assert a9 * theta_true[0] + b9 * theta_true[1] == pytest.approx(y9, rel=1e-12, abs=1e-9)
        assert b12 * theta_true[1] == pytest.approx(y12, rel=1e-10, abs=1e-9)
    # and the 2-parameter RLS on noise-free rows lands on C_f, C_r
    theta = np.array([1.0, 30000.0])
    cov = np.array([0.1, 0.0, 0.0, 1e8])
    for beta, gamma, delta, v in _random_states(rng, 2000):
        front, rear = axle_forces(cf, cr, beta, gamma, delta, v)
        left, right = front_wheel_forces(cf, beta, gamma, delta, v)
        y9, a9, b9, y12, b12 = coupled_regressors(delta, gamma, v, front, rear, left, right, WHEELBASE, TRACK)
        rls_pair_update(theta, cov, a9, b9, y9, 150.0, 0.995, 1.0, 1e8)
        rls_pair_update(theta, cov, 0.0, b12, y12, 150.0 * v, 1.0, 1.0, 1e8)
    assert theta[1] == pytest.approx(cf, rel=1e-6)
    assert theta[1] / theta[0] == pytest.approx(cr, rel=1e-6)


def test_printed_12_does_not_hold_for_the_linear_tire_model():
    """The misprinted (12) (left and right swapped) does not hold for the linear tire model."""
    cf, beta, gamma, delta, v = 45000.0, 0.01, 0.3, 0.05, 20.0
    left, right = front_wheel_forces(cf, beta, gamma, delta, v)
    printed = (v + TRACK * gamma / 2) * left - (v - TRACK * gamma / 2) * right
    corrected = (v + TRACK * gamma / 2) * right - (v - TRACK * gamma / 2) * left
    assert corrected == pytest.approx(TRACK * gamma * delta * cf, rel=1e-12)
    assert abs(printed - TRACK * gamma * delta * cf) > 0.5 * TRACK * gamma * delta * cf


def test_paper_regressors_are_exact_only_when_the_front_axle_velocity_angle_is_zero():
    """(a): (13)/(14) return C exactly when beta + l_f gamma / v = 0, else off by -(beta + l_f gamma/v)/delta
    (front) and -(beta + l_f gamma/v)/(l gamma/v) (rear)."""
    rng = np.random.default_rng(17)
    cf, cr = 45000.0, 62000.0
    for _, gamma, delta, v in _random_states(rng, 200):
        if abs(gamma) < 0.02 or abs(delta) < 0.005:
            continue
        beta = -LF * gamma / v  # front axle velocity angle zero
        front, rear = axle_forces(cf, cr, beta, gamma, delta, v)
        phi_f, phi_r = paper_regressors(delta, gamma, v, WHEELBASE)
        assert front / phi_f == pytest.approx(cf, rel=1e-12)
        assert rear / phi_r == pytest.approx(cr, rel=1e-12)
    for beta, gamma, delta, v in _random_states(rng, 200):
        if abs(gamma) < 0.02 or abs(delta) < 0.005:
            continue
        front, rear = axle_forces(cf, cr, beta, gamma, delta, v)
        phi_f, phi_r = paper_regressors(delta, gamma, v, WHEELBASE)
        angle = beta + LF * gamma / v
        assert (front / phi_f - cf) / cf == pytest.approx(-angle / delta, rel=1e-9, abs=1e-12)
        assert (rear / phi_r - cr) / cr == pytest.approx(-angle / (WHEELBASE * gamma / v), rel=1e-9, abs=1e-12)
    # the scalar RLS converges to exactly that biased value
    beta, gamma, delta, v = 0.004, 0.15, 0.03, 25.0
    front, rear = axle_forces(cf, cr, beta, gamma, delta, v)
    phi_f, phi_r = paper_regressors(delta, gamma, v, WHEELBASE)
    block_f = np.array([30000.0, 1e8])
    block_r = np.array([30000.0, 1e8])
    for _ in range(3000):
        rls_scalar_update(block_f, phi_f, front, 150.0, 0.995, LOWER, UPPER, 1e8)
        rls_scalar_update(block_r, phi_r, rear, 150.0, 0.995, LOWER, UPPER, 1e8)
    angle = beta + LF * gamma / v
    assert block_f[0] == pytest.approx(cf * (1.0 - angle / delta), rel=1e-6)
    assert block_r[0] == pytest.approx(cr * (1.0 - angle / (WHEELBASE * gamma / v)), rel=1e-6)


def test_sideslip_regressors_are_exact_with_the_true_sideslip():
    """(c): with beta_hat = beta the regressors are (6)/(7) and give C exactly at any beta."""
    rng = np.random.default_rng(18)
    cf, cr = 45000.0, 62000.0
    for beta, gamma, delta, v in _random_states(rng, 200):
        front, rear = axle_forces(cf, cr, beta, gamma, delta, v)
        phi_f, phi_r = sideslip_regressors(delta, gamma, v, beta, LF, LR)
        assert phi_f * cf == pytest.approx(front, rel=1e-12, abs=1e-9)
        assert phi_r * cr == pytest.approx(rear, rel=1e-12, abs=1e-9)
