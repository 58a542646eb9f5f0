"""The cycle step: preprocessing, guards, holding, batch equivalence, robustness under random inputs,
and accuracy of the coupled mode against a linear single-track simulation with known C_f, C_r, beta."""
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from estimator import config
from estimator.kernels import state_layout as L
from estimator.kernels import model, robust, step
from estimator.kernels.observers import friction_circle_clamp
from estimator.kernels.slots import IN, N_INPUTS, N_OUTPUTS, OUT, ROBUST_STATE_OFFSET, Mode, P

DT = 0.01


def simulate_single_track(params, cf, cr, speed, seconds, steer_amplitude=0.03, steer_hz=0.5, seed=0,
                          noise=True):
    """Linear single-track car with first-order tire lag (23), the (10)/(11) left/right split, as inputs rows.

    Returns (inputs[n, N_INPUTS], true beta[n]). Written here from the paper's equations (4), (5), (6),
    (7), (23); independent of estimator.kernels.model.
    """
    rng = np.random.default_rng(seed)
    m, lf, lr, iz, d, r = (params[P.MASS], params[P.LF], params[P.LR], params[P.YAW_INERTIA], params[P.TRACK],
                           params[P.WHEEL_RADIUS])
    tau = params[P.RELAXATION_LENGTH] / speed
    n = int(round(seconds / DT))
    rows = np.zeros((n, N_INPUTS))
    beta_true = np.zeros(n)
    beta = gamma = ff = fr = 0.0
    sub = 20
    h = DT / sub
    for k in range(n):
        t = k * DT
        delta = steer_amplitude * math.sin(2 * math.pi * steer_hz * t) if t > 1.0 else 0.0
        for _ in range(sub):
            ff_ss = -2 * cf * (beta + gamma * lf / speed - delta)  # (6)
            fr_ss = -2 * cr * (beta - gamma * lr / speed)  # (7)
            dbeta = (ff * math.cos(delta) + fr) / (m * speed) - gamma  # (4)
            dgamma = (lf * ff * math.cos(delta) - lr * fr) / iz  # (5)
            ff += h * (ff_ss - ff) / tau  # (23)
            fr += h * (fr_ss - fr) / tau
            beta += h * dbeta
            gamma += h * dgamma
        # (12) corrected holds: (v + d g/2) F_fr - (v - d g/2) F_fl = d g delta C_f, F_fl + F_fr = F_f
        right = (d * gamma * delta * cf + (speed - d * gamma / 2) * ff) / (2 * speed)
        left = ff - right
        row = rows[k]
        row[IN.DT] = DT
        row[IN.WHEEL_SPEED_FL:IN.WHEEL_SPEED_RR + 1] = speed / r
        row[IN.FY_FL], row[IN.FY_FR] = left, right
        row[IN.FY_RL] = row[IN.FY_RR] = fr / 2
        row[IN.FZ_FL:IN.FZ_RR + 1] = m * 9.81 / 4
        row[IN.STEER_WHEEL_ANGLE] = delta * params[P.STEERING_RATIO]
        row[IN.YAW_RATE] = gamma
        row[IN.LAT_ACCEL] = (ff * math.cos(delta) + fr) / m
        row[IN.MOTOR_FL_OK:IN.TORQUE_OK_RR + 1] = 1.0
        beta_true[k] = beta
    if noise:
        rows[:, IN.FY_FL:IN.FY_RR + 1] += rng.normal(0.0, 30.0, size=(n, 4))
        rows[:, IN.YAW_RATE] += rng.normal(0.0, 0.002, size=n)
        rows[:, IN.STEER_WHEEL_ANGLE] += rng.normal(0.0, 0.002, size=n)
    return rows, beta_true


def _run(params, rows, state=None):
    state = step.new_state(params) if state is None else state
    out = np.zeros((rows.shape[0], N_OUTPUTS))
    step.run_batch(params, rows, state, out)
    return out, state


def test_coupled_mode_recovers_stiffness_and_sideslip_of_a_linear_car():
    """(9) ignores the tire lag (23), which with a single-frequency steer biases C by a few percent."""
    params = config.default_params(Mode.COUPLED)
    cf, cr = 42000.0, 55000.0
    rows, beta = simulate_single_track(params, cf, cr, 25.0, 8.0)
    out, _ = _run(params, rows)
    late = slice(500, None)
    assert np.all(out[late, OUT.CF_VALID] == 1.0) and np.all(out[late, OUT.CR_VALID] == 1.0)
    assert np.abs(out[late, OUT.CF] / cf - 1).max() < 0.04
    assert np.abs(out[late, OUT.CR] / cr - 1).max() < 0.07
    assert np.all(out[late, OUT.BETA_VALID] == 1.0)
    error_deg = np.degrees(out[late, OUT.BETA] - beta[late])
    assert np.sqrt(np.mean(error_deg**2)) < 0.05
    assert np.abs(error_deg).max() < 0.1
    assert np.all(out[late, OUT.CONVERGED] == 1.0)


def test_preprocessing_speed_steer_force_and_yaw_moment():
    params = config.default_params(Mode.PAPER)
    state = step.new_state(params)
    row = np.zeros(N_INPUTS)
    row[IN.DT] = DT
    row[IN.MOTOR_FL_OK:IN.TORQUE_OK_RR + 1] = 1.0
    row[IN.MOTOR_RR_OK] = 0.0  # its wheel speed is ignored
    row[IN.WHEEL_SPEED_FL:IN.WHEEL_SPEED_RR + 1] = [60.0, 62.0, 61.0, 500.0]
    row[IN.STEER_WHEEL_ANGLE] = 0.8
    row[IN.MOTOR_TORQUE_FL:IN.MOTOR_TORQUE_RR + 1] = [90.0, 150.0, 60.0, 0.0]
    row[IN.TORQUE_OK_RR] = 0.0  # torque out of range: current * k_t instead
    row[IN.MOTOR_CURRENT_RR] = 100.0
    row[IN.FZ_FL:IN.FZ_RR + 1] = 4000.0
    out = np.zeros(N_OUTPUTS)
    for _ in range(50):  # constant wheel speeds: the observer settles on T / r
        step.cycle_step(params, row, state, out)
    r = params[P.WHEEL_RADIUS]
    assert out[OUT.VX] == pytest.approx(r * (60.0 + 62.0 + 61.0) / 3, rel=1e-12)
    delta = 0.8 / params[P.STEERING_RATIO]
    assert out[OUT.STEER_ANGLE] == pytest.approx(delta, rel=1e-12)
    fx = np.array([90.0, 150.0, 60.0, 100.0 * params[P.MOTOR_TORQUE_CONSTANT]]) / r
    np.testing.assert_allclose(out[OUT.FX_FL:OUT.FX_RR + 1], fx, rtol=1e-9)
    d = params[P.TRACK]
    assert out[OUT.YAW_MOMENT] == pytest.approx(d / 2 * (fx[3] - fx[2]) + d / 2 * (fx[1] - fx[0]) * math.cos(delta),
                                               rel=1e-9)
    row[IN.FY_FL] = 0.9 * 4000.0  # the friction circle (25) with mu = 1 leaves sqrt(1 - 0.81) mu F_z
    row[IN.MOTOR_TORQUE_FL] = 3000.0 * r  # asks for 3000 N
    for _ in range(50):
        step.cycle_step(params, row, state, out)
    assert out[OUT.FX_FL] == pytest.approx(math.sqrt(4000.0**2 - 3600.0**2), rel=1e-12)


def test_without_hub_data_the_friction_circle_comes_from_the_planar_motion():
    """(25) hub-free: F_z from the static load and the load transfer, F_y at the car's utilisation a_y / g; stale
    hub forces of a timed-out tire are not used."""
    params = config.default_params(Mode.PAPER)
    m, lf, lr, h, d, g, r = (params[P.MASS], params[P.LF], params[P.LR], params[P.CG_HEIGHT], params[P.TRACK],
                             params[P.GRAVITY], params[P.WHEEL_RADIUS])
    state = step.new_state(params)
    row = np.zeros(N_INPUTS)
    row[IN.DT] = DT
    row[IN.MOTOR_FL_OK:IN.TORQUE_OK_RR + 1] = 1.0
    row[IN.TIRE_FL_OK:IN.TIRE_RR_OK + 1] = 0.0  # no fresh hub frame
    row[IN.FY_FL:IN.FY_RR + 1] = 5000.0  # stale hub values: would leave no room at all
    row[IN.FZ_FL:IN.FZ_RR + 1] = 5000.0
    row[IN.WHEEL_SPEED_FL:IN.WHEEL_SPEED_RR + 1] = 60.0
    lat_accel = 0.6 * g  # turning left: the right tires gain load
    row[IN.LAT_ACCEL] = lat_accel
    row[IN.MOTOR_TORQUE_FL:IN.MOTOR_TORQUE_RR + 1] = 20000.0 * r  # asks for far more than any tire has
    out = np.zeros(N_OUTPUTS)
    for _ in range(50):
        step.cycle_step(params, row, state, out)
    lateral_transfer = {"front": m * lat_accel * h / d * lr / (lf + lr), "rear": m * lat_accel * h / d * lf / (lf + lr)}
    static = {"front": m * g * lr / (lf + lr) / 2, "rear": m * g * lf / (lf + lr) / 2}
    for slot, axle, side in ((OUT.FX_FL, "front", -1), (OUT.FX_FR, "front", 1), (OUT.FX_RL, "rear", -1),
                             (OUT.FX_RR, "rear", 1)):
        load = static[axle] + side * lateral_transfer[axle]
        mu = params[P.FRICTION_COEFFICIENT]
        assert out[slot] == pytest.approx(load * math.sqrt(mu ** 2 - 0.6 ** 2), rel=1e-9), slot


def test_rigid_body_tire_forces_carry_the_weight_and_the_lateral_force():
    """The hub-free tire forces of (25): sum F_z = m g, sum F_y = m a_y, the pitch balance m a_x h about the CG, a
    left turn loads both right tires; a tire the transfer lifts has no load, and (25) takes its F_x away."""
    params = config.default_params(Mode.ROBUST)
    m, g = params[P.MASS], params[P.GRAVITY]
    rng = np.random.default_rng(3)
    for lat_accel, long_accel in rng.uniform(-4.0, 4.0, size=(20, 2)):
        forces = [model.rigid_body_tire_forces(params, w, lat_accel, long_accel) for w in range(4)]
        assert sum(f[1] for f in forces) == pytest.approx(m * g, rel=1e-12)
        assert sum(f[0] for f in forces) == pytest.approx(m * lat_accel, rel=1e-12)
        front, rear = forces[0][1] + forces[1][1], forces[2][1] + forces[3][1]
        moment = params[P.LF] * front - params[P.LR] * rear  # about the CG: the pitch balance m a_x h
        assert moment == pytest.approx(-m * long_accel * params[P.CG_HEIGHT], abs=1e-6)
        assert (forces[1][1] > forces[0][1]) == (lat_accel > 0.0)  # a left turn loads the right tires
        assert (forces[3][1] > forces[2][1]) == (lat_accel > 0.0)
    lifted = model.rigid_body_tire_forces(params, 2, 1.5 * g, -1.1 * g)  # rear left: braking hard, turning left
    assert lifted[1] == 0.0
    assert friction_circle_clamp(5000.0, lifted[0], lifted[1], params[P.FRICTION_COEFFICIENT]) == 0.0


@pytest.mark.parametrize("mode", [Mode.PAPER, Mode.COUPLED])
def test_at_zero_speed_the_step_holds_and_flags_invalid(mode):
    params = config.default_params(mode)
    rows, _ = simulate_single_track(params, 42000.0, 55000.0, 25.0, 5.0)
    out, state = _run(params, rows)
    assert out[-1, OUT.CF_VALID] == 1.0
    before = out[-1].copy()
    x_before = state[L.DD1_X:L.DD1_X + L.NX].copy()
    stopped = rows[-200:].copy()
    stopped[:, IN.WHEEL_SPEED_FL:IN.WHEEL_SPEED_RR + 1] = 0.0
    out_stopped, state = _run(params, stopped, state)
    for slot in (OUT.CF, OUT.CR, OUT.BETA, OUT.BETA_RAW):
        assert np.all(out_stopped[:, slot] == before[slot])
    for slot in (OUT.CF_VALID, OUT.CR_VALID, OUT.BETA_VALID, OUT.CONVERGED):
        assert np.all(out_stopped[:, slot] == 0.0)
    np.testing.assert_array_equal(state[L.DD1_X:L.DD1_X + L.NX], x_before)
    assert np.all(out_stopped[:, OUT.VX] == 0.0)


def test_stiffness_freezes_without_excitation():
    """Straight driving with noisy sensors: the RLS state and the published C do not move at all."""
    params = config.default_params(Mode.PAPER)
    rows, _ = simulate_single_track(params, 42000.0, 55000.0, 25.0, 5.0)
    out, state = _run(params, rows)
    rls_before = state[L.RLS_FRONT:L.RLS_COUPLED + 6].copy()
    straight, _ = simulate_single_track(params, 42000.0, 55000.0, 25.0, 5.0, steer_amplitude=0.0, seed=3)
    out_straight, state = _run(params, straight, state)
    np.testing.assert_array_equal(state[L.RLS_FRONT:L.RLS_COUPLED + 6], rls_before)
    assert np.all(out_straight[:, OUT.CF] == out[-1, OUT.CF])
    hold_cycles = int(params[P.VALID_EXCITATION_HOLD] / DT)
    assert np.all(out_straight[hold_cycles + 5:, OUT.CF_VALID] == 0.0)  # no recent excitation -> invalid


def test_run_batch_equals_cycle_step_bit_for_bit():
    params = config.default_params(Mode.PAPER)
    rows, _ = simulate_single_track(params, 42000.0, 55000.0, 20.0, 3.0)
    out_batch, state_batch = _run(params, rows)
    state = step.new_state(params)
    out = np.zeros((rows.shape[0], N_OUTPUTS))
    for k in range(rows.shape[0]):
        step.cycle_step(params, rows[k], state, out[k])
    np.testing.assert_array_equal(out, out_batch)
    np.testing.assert_array_equal(state, state_batch)


def test_the_step_allocates_nothing():
    """NRT allocations of run_batch do not depend on the number of steps (only the argument boxing)."""
    from numba.core.runtime import _nrt_python, rtsys

    params = config.default_params(Mode.PAPER)
    rows, _ = simulate_single_track(params, 42000.0, 55000.0, 20.0, 20.0, noise=False)
    state = step.new_state(params)
    out = np.zeros((rows.shape[0], N_OUTPUTS))
    step.run_batch(params, rows[:10], state, out[:10])  # compiled before counting
    enabled = _nrt_python.memsys_stats_enabled()
    _nrt_python.memsys_enable_stats()
    try:
        counts = []
        for n in (10, rows.shape[0]):
            before = rtsys.get_allocation_stats()
            step.run_batch(params, rows[:n], state, out[:n])
            after = rtsys.get_allocation_stats()
            counts.append(after.alloc - before.alloc)
    finally:
        if not enabled:
            _nrt_python.memsys_disable_stats()
    assert counts[0] == counts[1] <= 4  # the four array arguments, whatever the number of steps


def test_a_non_finite_state_is_reset_and_counted():
    params = config.default_params(Mode.PAPER)
    rows, _ = simulate_single_track(params, 42000.0, 55000.0, 25.0, 3.0)
    out, state = _run(params, rows)
    state[L.DD1_S + 7] = np.nan
    out2, state = _run(params, rows[-10:], state)
    assert out2[0, OUT.RESETS] == 1.0 and out2[-1, OUT.RESETS] == 1.0
    assert np.all(np.isfinite(out2)) and np.all(np.isfinite(state))
    state[L.OBSERVER + 3] = np.inf  # a force observer memory
    out3, state = _run(params, rows[-10:], state)
    assert out3[-1, OUT.RESETS] == 2.0
    assert np.all(np.isfinite(out3)) and np.all(np.isfinite(state))


def test_a_non_finite_input_holds_the_outputs():
    params = config.default_params(Mode.PAPER)
    rows, _ = simulate_single_track(params, 42000.0, 55000.0, 25.0, 3.0)
    out, state = _run(params, rows)
    bad = rows[-5:].copy()
    bad[:, IN.FY_FL] = np.nan
    bad[2, IN.DT] = np.inf
    out_bad, state = _run(params, bad, state)
    assert np.all(np.isfinite(out_bad)) and np.all(np.isfinite(state))
    for slot in (OUT.CF, OUT.CR, OUT.BETA, OUT.VX):
        assert np.all(out_bad[:, slot] == out[-1, slot])
    assert np.all(out_bad[:, OUT.CONVERGED] == 0.0)


def test_restore_prior_sets_rls_dd1_and_the_held_outputs():
    params = config.default_params(Mode.PAPER)
    state = step.new_state(params)
    step.restore_prior(params, state, 45000.0, 52000.0, 4.0e6, 9.0e6)
    assert state[L.RLS_FRONT] == 45000.0 and state[L.RLS_FRONT + 1] == 4.0e6
    assert state[L.RLS_REAR] == 52000.0 and state[L.RLS_REAR + 1] == 9.0e6
    assert state[L.DD1_X + 4] == 45000.0 and state[L.DD1_X + 5] == 52000.0
    s = state[L.DD1_S:L.DD1_S + 36].reshape(6, 6)
    p = s @ s.T
    assert p[4, 4] == pytest.approx(4.0e6) and p[5, 5] == pytest.approx(9.0e6)
    assert np.all(np.diag(s) > 0.0)
    # the held outputs: with no valid input at all, the published C_f, C_r are the restored ones, flagged invalid
    held = state.copy()
    inputs = np.zeros(N_INPUTS)
    inputs[IN.DT] = DT
    outputs = np.zeros(N_OUTPUTS)
    for _ in range(3):
        step.cycle_step(params, inputs, held, outputs)
        assert (outputs[OUT.CF], outputs[OUT.CR]) == (45000.0, 52000.0)
        assert outputs[OUT.CF_STD] == pytest.approx(2000.0) and outputs[OUT.CR_STD] == pytest.approx(3000.0)
        assert outputs[OUT.CF_VALID] == 0.0 and outputs[OUT.CR_VALID] == 0.0
    step.restore_prior(params, state, 1e9, -5.0, np.nan, -1.0)  # clamped to the bounds, prior variance
    assert state[L.RLS_FRONT] == params[P.STIFFNESS_MAX] and state[L.RLS_REAR] == params[P.STIFFNESS_MIN]
    assert state[L.RLS_FRONT + 1] == params[P.RLS_P0]


def _random_rows(rng, n, scale):
    rows = np.empty((n, N_INPUTS))
    rows[:, IN.DT] = rng.uniform(0.0, 0.2, n)
    rows[:, IN.MOTOR_TORQUE_FL:IN.MOTOR_TORQUE_RR + 1] = rng.uniform(-800, 800, (n, 4)) * scale
    rows[:, IN.MOTOR_CURRENT_FL:IN.MOTOR_CURRENT_RR + 1] = rng.uniform(-500, 500, (n, 4)) * scale
    rows[:, IN.WHEEL_SPEED_FL:IN.WHEEL_SPEED_RR + 1] = rng.uniform(-10, 200, (n, 4))
    rows[:, IN.FY_FL:IN.FY_RR + 1] = rng.uniform(-12000, 12000, (n, 4)) * scale
    rows[:, IN.FZ_FL:IN.FZ_RR + 1] = rng.uniform(-100, 12000, (n, 4))
    rows[:, IN.STEER_WHEEL_ANGLE] = rng.uniform(-9, 9, n) * scale
    rows[:, IN.YAW_RATE] = rng.uniform(-3, 3, n) * scale
    rows[:, IN.LAT_ACCEL] = rng.uniform(-20, 20, n) * scale
    rows[:, IN.LONG_ACCEL] = rng.uniform(-20, 20, n)
    rows[:, IN.MOTOR_FL_OK:] = (rng.uniform(size=(n, N_INPUTS - IN.MOTOR_FL_OK)) > 0.05).astype(float)
    return rows


def _sqrt_covariance(state, mode):
    """The filter's lower-triangular covariance square root: the paper DD1's or the robust filter's."""
    if mode == Mode.ROBUST:
        start, n = ROBUST_STATE_OFFSET + robust._ST_S, robust.N_X
    else:
        start, n = L.DD1_S, L.NX
    return state[start:start + n * n].reshape(n, n)


@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1), scale=st.floats(0.01, 1.0),
       mode=st.sampled_from([Mode.PAPER, Mode.COUPLED, Mode.ROBUST]))
def test_random_bounded_inputs_for_1e5_steps_keep_everything_finite_and_p_positive_definite(seed, scale, mode):
    rng = np.random.default_rng(seed)
    params = config.default_params(mode)
    state = step.new_state(params)
    out = np.zeros((10_000, N_OUTPUTS))
    for _ in range(10):
        rows = _random_rows(rng, 10_000, scale)
        step.run_batch(params, rows, state, out)
        assert np.all(np.isfinite(out))
        assert np.all(np.isfinite(state))
        s = _sqrt_covariance(state, mode)
        assert np.all(np.diag(s) > 0.0)  # lower-triangular factor with positive diagonal: P = S S^T is PD
        assert np.all(np.triu(s, 1) == 0.0)
        p = s @ s.T
        np.testing.assert_array_equal(p, p.T)
        scale_p = 1.0 / np.sqrt(np.diag(p))
        np.linalg.cholesky(p * np.outer(scale_p, scale_p))  # the correlation matrix is numerically PD too
        assert out[-1, OUT.RESETS] == 0.0
        assert np.all(out[:, OUT.CF] >= params[P.STIFFNESS_MIN]) and np.all(out[:, OUT.CF] <= params[P.STIFFNESS_MAX])


def test_a_motor_that_comes_back_restarts_its_observer_without_a_kick():
    """Wheel speed jumping from a timed-out (held 0) value to 90 rad/s is not read as a huge acceleration."""
    params = config.default_params(Mode.PAPER)
    state = step.new_state(params)
    row = np.zeros(N_INPUTS)
    row[IN.DT] = DT
    row[IN.FZ_FL:IN.FZ_RR + 1] = 4000.0
    row[IN.TORQUE_OK_FL:IN.TORQUE_OK_RR + 1] = 1.0
    out = np.zeros(N_OUTPUTS)
    for _ in range(5):  # no motor message yet
        step.cycle_step(params, row, state, out)
    row[IN.MOTOR_FL_OK:IN.MOTOR_RR_OK + 1] = 1.0
    row[IN.WHEEL_SPEED_FL:IN.WHEEL_SPEED_RR + 1] = 90.0
    row[IN.MOTOR_TORQUE_FL:IN.MOTOR_TORQUE_RR + 1] = 60.0
    for _ in range(3):
        step.cycle_step(params, row, state, out)
        np.testing.assert_allclose(out[OUT.FX_FL:OUT.FX_RR + 1], 60.0 / params[P.WHEEL_RADIUS], rtol=1e-9)


@pytest.mark.parametrize("mode", [Mode.PAPER, Mode.COUPLED, Mode.ROBUST])
def test_beta_is_the_lowpass_51_of_beta_raw_and_holds_while_invalid(mode):
    """An invalid beta holds; robust's BETA_RAW is its own best estimate while the filter runs on a lateral-force
    source, so its BETA is the low-pass of it then, valid or not (and it holds while the IMU is out)."""
    params = config.default_params(mode)
    rows, _ = simulate_single_track(params, 42000.0, 55000.0, 25.0, 6.0)
    rows[300:320, IN.IMU_OK] = 0.0  # a gyro timeout in the middle
    out, _ = _run(params, rows)
    assert np.all(np.isfinite(out))
    time_constant = params[P.BETA_LPF_TIME_CONSTANT]
    valid = out[:, OUT.BETA_VALID] == 1.0
    assert valid.sum() > 200
    for k in range(1, rows.shape[0]):
        robust_runs = mode == Mode.ROBUST and out[k, OUT.FRONT_SOURCE] + out[k, OUT.REAR_SOURCE] > 0.0
        if valid[k] or robust_runs:
            expected = (DT * out[k, OUT.BETA_RAW] + time_constant * out[k - 1, OUT.BETA]) / (time_constant + DT)
            assert out[k, OUT.BETA] == pytest.approx(expected, rel=1e-12, abs=1e-15)
        else:
            assert out[k, OUT.BETA] == out[k - 1, OUT.BETA]
    assert np.all(out[:, OUT.CONVERGED] == out[:, OUT.CF_VALID] * out[:, OUT.CR_VALID] * out[:, OUT.BETA_VALID])
    if mode != Mode.ROBUST:
        assert np.all(out[300:320, OUT.BETA_VALID] == 0.0)
