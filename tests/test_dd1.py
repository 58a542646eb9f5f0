"""DD1 kernel: Householder triangularisation, equality with the Kalman filter on a linear model, and
agreement with the plain numpy reference on the paper's 6-state model (31)/(32)."""
import math

import numpy as np
import pytest

from estimator import config
from estimator.kernels.dd1 import dd1_step, triangularise, triangularise_diagonal, triangularise_rank_one
from estimator.kernels.model import LINEAR_MODEL, VEHICLE_MODEL, transition
from estimator.reference.model import lateral_derivatives
from estimator.kernels.slots import Mode, P
from estimator.reference import dd1 as ref


def _buffers(n, m):
    return (np.zeros((n, 2 * n)), np.zeros((m, n)), np.zeros((n, m)), np.zeros(n), np.zeros(n), np.zeros(m))


@pytest.mark.parametrize("rows, cols", [(6, 12), (5, 11), (6, 11), (3, 3)])
def test_triangularise_gives_the_unique_lower_factor(rows, cols):
    rng = np.random.default_rng(1)
    for _ in range(20):
        compound = rng.normal(size=(rows, cols)) * rng.uniform(0.01, 100.0, size=(rows, 1))
        work = compound.copy()
        triangularise(work, rows, cols)
        lower = work[:, :rows]
        assert np.allclose(work[:, rows:], 0.0)
        assert np.allclose(np.triu(lower, 1), 0.0)
        assert np.all(np.diag(lower) >= 0.0)
        np.testing.assert_allclose(lower @ lower.T, compound @ compound.T, rtol=1e-12,
                                   atol=1e-12 * np.abs(compound @ compound.T).max())
        np.testing.assert_allclose(lower, ref.triangularise(compound), rtol=1e-10,
                                   atol=1e-10 * np.abs(lower).max())


@pytest.mark.parametrize("n, zero_tail", [(10, 0), (10, 1), (10, 3), (6, 0), (1, 0)])
def test_triangularise_rank_one_equals_the_full_householder(n, zero_tail):
    """The O(n^2) update of [S 0] + left right^T gives triangularise's factor of the same n x (n + 1) matrix (the
    robust filter's scalar rows (40): right = [-S_yx, S_w], S_yx zero past the last state the row reads)."""
    rng = np.random.default_rng(7)
    for _ in range(50):
        scale = rng.uniform(0.001, 1000.0, size=n)
        lower = np.tril(rng.normal(size=(n, n))) * scale[:, np.newaxis]
        lower[np.diag_indices(n)] = np.abs(lower[np.diag_indices(n)])
        left = rng.normal(size=n) * scale
        right = np.append(rng.normal(size=n), rng.uniform(0.01, 10.0))
        right[n - zero_tail:n] = 0.0
        compound = np.hstack([lower, np.zeros((n, 1))]) + np.outer(left, right)
        want = compound.copy()
        triangularise(want, n, n + 1)
        got = np.hstack([lower, np.zeros((n, 1))])
        triangularise_rank_one(got, n, left, right.copy())
        assert np.all(got[:, n] == 0.0) and np.all(np.triu(got[:, :n], 1) == 0.0)
        assert np.all(np.diag(got) >= 0.0)
        np.testing.assert_allclose(got[:, :n], want[:, :n], rtol=1e-9, atol=1e-12 * np.abs(want).max())
        np.testing.assert_allclose(got[:, :n] @ got[:, :n].T, compound @ compound.T, rtol=1e-12,
                                   atol=1e-12 * np.abs(compound @ compound.T).max())


@pytest.mark.parametrize("n", [10, 6, 1])
def test_triangularise_diagonal_equals_the_full_householder(n):
    """S -> tri([S diag(stds)]) by one structured reflection per row gives triangularise's factor of the n x 2n
    matrix (the robust filter's S_v of (45)); stds <= 0 add nothing."""
    rng = np.random.default_rng(11)
    for _ in range(50):
        scale = rng.uniform(0.001, 1000.0, size=n)
        lower = np.tril(rng.normal(size=(n, n))) * scale[:, np.newaxis]
        lower[np.diag_indices(n)] = np.abs(lower[np.diag_indices(n)])
        stds = rng.uniform(0.0, 2.0, size=n) * scale
        stds[rng.random(n) < 0.3] = 0.0
        if n > 1:
            stds[0] = -1.0
        compound = np.hstack([lower, np.diag(np.maximum(stds, 0.0))])
        want = compound.copy()
        triangularise(want, n, 2 * n)
        got = lower.copy()
        triangularise_diagonal(got, stds, np.zeros((n, n + 1)), n)
        assert np.all(np.triu(got, 1) == 0.0) and np.all(np.diag(got) >= 0.0)
        np.testing.assert_allclose(got, want[:, :n], rtol=1e-9, atol=1e-12 * np.abs(want).max())


@pytest.mark.parametrize("n, m", [(6, 5), (4, 2)])
def test_dd1_equals_kalman_filter_on_a_linear_gaussian_system(n, m):
    """DD1's divided differences are exact for a linear model, so it must reproduce the Kalman filter."""
    rng = np.random.default_rng(7)
    f_matrix = np.linalg.qr(rng.normal(size=(n, n)))[0] * 0.95  # stable, well conditioned
    h_matrix = rng.normal(size=(m, n))
    model_params = np.concatenate([f_matrix.ravel(), h_matrix.ravel()])
    sq = rng.uniform(0.05, 0.5, size=n)
    sr = rng.uniform(0.1, 1.0, size=m)
    x = np.zeros(n)
    s = np.diag(rng.uniform(0.5, 2.0, size=n))
    x_kf, p_kf = x.copy(), s @ s.T
    truth = rng.normal(size=n)
    work = _buffers(n, m)
    for _ in range(300):
        u = rng.normal(size=n) * 0.1
        truth = f_matrix @ truth + u + sq * rng.normal(size=n)
        y = h_matrix @ truth + sr * rng.normal(size=m)
        dd1_step(LINEAR_MODEL, model_params, u, 0.01, y, x, s, sq, sr, *work)
        x_kf, p_kf = ref.kalman_step(x_kf, p_kf, f_matrix, u, h_matrix, np.diag(sq**2), np.diag(sr**2), y)
        scale = max(1.0, np.abs(x_kf).max())
        np.testing.assert_allclose(x, x_kf, rtol=0, atol=1e-9 * scale)
        np.testing.assert_allclose(s @ s.T, p_kf, rtol=0, atol=1e-9 * np.abs(p_kf).max())


def _random_vehicle_inputs(rng):
    speed = rng.uniform(4.0, 45.0)
    steer = rng.uniform(-0.08, 0.08)
    fx = rng.uniform(-1500.0, 1500.0, size=4)
    return speed, steer, fx, rng.uniform(0.004, 0.03)


def test_vehicle_dd1_kernel_equals_numpy_reference_over_1e4_random_steps():
    params = config.default_params(Mode.PAPER)
    rng = np.random.default_rng(3)
    n, m = 6, 5
    sq = np.array([0.01, 0.05, 500.0, 500.0, 2000.0, 2000.0]) * 0.1
    sr = np.array([0.005, 150.0, 150.0, 1000.0, 1000.0])
    x = np.array([0.0, 0.0, 0.0, 0.0, 30000.0, 30000.0])
    s = np.diag([0.05, 0.05, 1500.0, 1500.0, 10000.0, 10000.0])
    x_ref, s_ref = x.copy(), s.copy()
    work = _buffers(n, m)
    scale = np.array([0.01, 0.1, 1000.0, 1000.0, 30000.0, 30000.0])
    worst = 0.0
    for _ in range(10_000):
        speed, steer, fx, dt = _random_vehicle_inputs(rng)
        y = np.array([rng.normal(0, 0.2), rng.normal(0, 3000), rng.normal(0, 3000),
                      rng.uniform(20000, 45000), rng.uniform(20000, 45000)])
        model_inputs = np.concatenate([[speed, steer], fx])
        dd1_step(VEHICLE_MODEL, params, model_inputs, dt, y, x, s, sq, sr, *work)
        f, g, constrain = ref.vehicle_model(params, speed, steer, fx, dt)
        x_ref, s_ref = ref.dd1_step(f, g, x_ref, s_ref, np.diag(sq), np.diag(sr), y, constrain)
        worst = max(worst, np.max(np.abs(x - x_ref) / scale), np.max(np.abs(s - s_ref) / scale[:, None]))
        # both recursions run on their own; they must never separate
        assert worst < 1e-9
    assert np.all(np.isfinite(s))


def test_vehicle_transition_is_an_integral_of_the_corrected_31():
    """The discrete transition, over a short step, moves x by dt * f(x, u) of the corrected (31)."""
    params = config.default_params(Mode.PAPER)
    rng = np.random.default_rng(5)
    for _ in range(50):
        speed, steer, fx, _ = _random_vehicle_inputs(rng)
        u = np.concatenate([[speed, steer], fx])
        x = np.array([rng.normal(0, 0.02), rng.normal(0, 0.2), rng.normal(0, 3000), rng.normal(0, 3000),
                      rng.uniform(2e4, 6e4), rng.uniform(2e4, 6e4)])
        derivative = np.zeros(6)
        lateral_derivatives(params, u, x, derivative)
        dt = 1e-6
        out = np.zeros(6)
        transition(VEHICLE_MODEL, params, u, dt, x, out)
        np.testing.assert_allclose((out - x) / dt, derivative, rtol=1e-4, atol=1e-6 * np.abs(derivative).max())
        # corrected f2, f3, f4 by hand (ERRATA): -l_r x4 / I_z, +2 x5 u1 / tau_f, +2 l_r x2 x6 / (v_x tau_r)
        tau = params[P.RELAXATION_LENGTH] / speed
        mz = params[P.TRACK] / 2 * (fx[3] - fx[2] + (fx[1] - fx[0]) * math.cos(steer))
        f2 = (params[P.LF] * x[2] * math.cos(steer) - params[P.LR] * x[3] + mz) / params[P.YAW_INERTIA]
        f3 = (-2 * x[0] * x[4] - 2 * params[P.LF] * x[1] * x[4] / speed - x[2] + 2 * x[4] * steer) / tau
        f4 = (-2 * x[0] * x[5] + 2 * params[P.LR] * x[1] * x[5] / speed - x[3]) / tau
        np.testing.assert_allclose(derivative[1:4], [f2, f3, f4], rtol=1e-12)


def test_stiffness_sigma_points_never_go_negative():
    """A stiffness sigma point below zero acts as zero stiffness (no sign flip of the tire force)."""
    params = config.default_params(Mode.PAPER)
    u = np.array([20.0, 0.05, 0.0, 0.0, 0.0, 0.0])
    x_negative = np.array([0.01, 0.1, 500.0, 300.0, -20000.0, -5000.0])
    x_zero = x_negative.copy()
    x_zero[4:] = 0.0
    a, b = np.zeros(6), np.zeros(6)
    transition(VEHICLE_MODEL, params, u, 0.01, x_negative, a)
    transition(VEHICLE_MODEL, params, u, 0.01, x_zero, b)
    np.testing.assert_array_equal(a[:4], b[:4])
    # and a filter whose stiffness std dwarfs its mean keeps its estimate inside the bounds
    x = np.array([0.0, 0.0, 0.0, 0.0, 3000.0, 3000.0])
    s = np.diag([0.05, 0.05, 1500.0, 1500.0, 1e5, 1e5])
    work = _buffers(6, 5)
    sq = np.full(6, 1e-3)
    sr = np.array([0.005, 150.0, 150.0, 1000.0, 1000.0])
    dd1_step(VEHICLE_MODEL, params, u, 0.01, np.array([0.1, 2000.0, 1500.0, 1.0, 1.0]), x, s, sq, sr, *work)
    assert params[P.STIFFNESS_MIN] <= x[4] <= params[P.STIFFNESS_MAX]
    assert params[P.STIFFNESS_MIN] <= x[5] <= params[P.STIFFNESS_MAX]
    assert np.all(np.isfinite(s))
