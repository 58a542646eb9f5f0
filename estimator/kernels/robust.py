"""Beyond-the-paper default estimator (Mode.ROBUST): one joint square-root DD1 filter for beta, C_f and C_r.

Design, chosen by measurement (firmware_sim, real CAN frames through the daemon's code path, default and
heavy car, 60-150 km/h; tests/test_accuracy.py holds the thresholds):

* Which way to use DD1. The issue allows (a) extending the paper's observer (27)-(32) with the stiffnesses
  and a gyro bias as states, or (b) feeding DD1's beta into the beta-aware RLS of rls.py hook (c),
  ``F_f = 2 C_f (delta - beta_hat - l_f gamma/v_x)``. Measured for (b), lane change a_y 6: with the TRUE
  beta the linear RLS is still -11 .. -16 % (the tires are no longer linear at a_y 6 and least squares
  weights the large slips most); with the paper DD1's beta it inherits the paper's bias (-40 % at 60 km/h,
  +67/+88 % at 150 km/h), because beta and C then feed each other's bias through a loop no filter models.
  So (a): ONE DD1 filter (Norgaard, Poulsen & Ravn 2000; square-root form, h = sqrt(3), Householder
  triangularisation, no LAPACK) carries beta, the stiffnesses, the gyro bias and two tire-shape
  coefficients; their correlations live in its covariance, and the measured lateral forces inform all of
  them at once.
* State (the observer (27) rearranged: the relaxation (23) acts on the slip angle, as in a relaxation-length
  tire, and the force is the tire curve of the lagged slip):

      x = [beta, gamma, alpha_f_lag, alpha_r_lag, ln C_f0, ln C_r0, gyro_bias, s, q]

  - beta follows the kinematics of (1)/(4) with the IMU's lateral acceleration,
    d(beta)/dt = a_y / v_x - gamma - beta a_x / v_x: no stiffness in it, so a wrong C cannot pull beta, and
    a force-sensor gain error only scales C (measured, +2 % gain: beta RMS 0.09-0.15 deg when the summed
    forces drove beta, 0.03-0.05 deg with a_y);
  - gamma follows (2)/(5) with the yaw moment of the measured forces and M_z of (3); the gyro is a
    measurement of gamma + b. Carrying gamma keeps the gyro noise out of the slip angles, where it acts as
    errors-in-variables and biases C low (measured on the exact linear model: -1.4 % -> -0.7 % on C_r);
  - alpha_f_lag, alpha_r_lag follow (23) with tau = sigma_y / v_x (exact ZOH) from the kinematic slips of
    (6)/(7), alpha_f = delta - atan(beta + l_f gamma / v_x), alpha_r = -atan(beta - l_r gamma / v_x);
  - ln C_f0, ln C_r0: the random walk replacing (30), relative (the same tuning fits any car) and positive;
  - b: the gyro bias, a slow random walk (0.003 rad/s is learnt on the straight before the manoeuvre);
  - s: the cubic term of the tire curve, F_axle = 2 C alpha (1 - s w^2), w = 2 C alpha / F_z,axle, the
    second Taylor term of any odd saturating curve (the magic formula gives s ~ 0.22 / mu^2 for every
    shape factor, so C stays the slope at alpha = 0, the truth's definition);
  - q: the load sensitivity of the axle's mean stiffness, C = C_0 (1 - q r^2) with r the measured lateral
    load-transfer ratio (F_z,l - F_z,r) / F_z,axle, the second-order term of any concave C(F_z).
  Without s and q the same filter was -9 .. -13 % on C and never recovered to 10 % on the wet road; with
  s alone the heavy car's C_f mean |e| was 5.2-5.9 %; with both, at most 4.2 % (5 seeds, both cars).
  Measurements (32): y = [gamma_meas, F_fl + F_fr, F_rl + F_rr] (wheel-frame axle sums: the sum is exactly
  2 x the mean of the two tires' stiffness x alpha, the truth's convention), g(x) = [gamma + b, F_f(x), F_r(x)].
* Stiffness and tire-shape updates are gated on excitation (|delta| > P.GATE_STEER or |gamma| >
  P.GATE_YAW_RATE, and |a_y| > P.GATE_LAT_ACCEL: with slow steering wander at a_y ~0.5 m/s^2 the slip angles
  drown in steering and timing noise and beta is not observable in quasi-steady cornering, which pulled C
  down 10-20 %; 1 m/s^2 stops that and still learns on ice at a_y 1.2), on a sideslip rate
  |a_y / v_x - gamma| above the gyro noise (in quasi-steady cornering that rate is the difference of two
  large, slightly miscalibrated numbers, beta and C are not separable and slid together: 60 km/h on a
  100 m circle after a lane change, C -11 % and beta RMS 0.20 deg without this gate, -4 % and 0.06 deg with
  it; a cold start on the circle then keeps C invalid at its prior) and on the axle's force sensors being
  valid: outside it their gain rows are zeroed (the
  update is in Joseph form, so the covariance stays exact for the gated gain) and the values hold; their
  variance keeps growing by the random walk (the road may change while driving straight), which is what
  makes the dry -> wet recovery fast (0.2-0.35 s after steering resumes). Without excitation r = 0, so the
  published C = C_0 holds exactly.
* Near the friction limit the cubic is not enough: the force noise of an axle is inflated by
  (1 + (u / P.ROBUST_FRICTION_UTILISATION)^4), u = max |F_y| / (mu F_z) of its tires (25). Its relative
  part uses the PREDICTED force (weights from the noisy measurement itself bias C low).
* Uncertainty is the filter's own: CF_STD = C sqrt(var ln C_0 + q terms), BETA_STD = sqrt(P_beta).
  CF_VALID needs CF_STD / CF < P.VALID_STIFFNESS_REL_STD, excitation within P.VALID_EXCITATION_HOLD and valid
  force sensors; BETA_VALID needs BETA_STD < P.VALID_BETA_STD. Below P.MIN_SPEED (or without the IMU or
  steering) everything holds and is invalid.
* Cost: one cycle_step in robust mode measured 1.05x the paper mode (3.4 vs 3.3 us in run_batch).

Params: the sensor noise the kinematics integrate is modelled, not tuned: P.DD1_R_YAW_RATE is the gyro noise
std [rad/s]; P.ROBUST_R_STEER the road-wheel steering-angle noise std [rad] including
the frame-timing jitter against the force frames (config key robust_r_steer_rad), P.ROBUST_R_LAT_ACCEL the IMU
lateral-acceleration noise std [m/s^2] (robust_r_lat_accel_mps2), P.ROBUST_TIRE_CURVATURE_INIT the initial
tire-curve curvature s [-] (robust_tire_curvature_init), P.ROBUST_TIRE_SHAPE_STD the std [-] and random walk
[1/sqrt(s)] of the tire-shape coefficients s and q (robust_tire_shape_std).
State region (state[ROBUST_STATE_OFFSET:][...]): the _ST_* offsets below; the _W_* block is scratch.
"""
import math

from numba import njit

from estimator.kernels.slots import IN, OUT, P, ROBUST_STATE_OFFSET, ROBUST_STATE_SIZE

_STEER_NOISE_SLOT = P.ROBUST_R_STEER  # [rad]
_LAT_ACCEL_NOISE_SLOT = P.ROBUST_R_LAT_ACCEL  # [m/s^2]
_CURVATURE_INIT_SLOT = P.ROBUST_TIRE_CURVATURE_INIT  # [-]
_SHAPE_STD_SLOT = P.ROBUST_TIRE_SHAPE_STD  # [-] and [1/sqrt(s)]

N_X = 9  # filter states
N_Y = 3  # measurements (gyro, front and rear axle lateral force)
X_BETA = 0  # [rad] sideslip at the CG
X_YAW_RATE = 1  # [rad/s]
X_ALPHA_F = 2  # [rad] lagged front slip angle (23)
X_ALPHA_R = 3  # [rad] lagged rear slip angle (23)
X_LN_CF = 4  # [-] ln(C_f,0 / (1 N/rad)), the stiffness at equal left/right loads
X_LN_CR = 5  # [-] ln(C_r,0 / (1 N/rad))
X_GYRO_BIAS = 6  # [rad/s] yaw-rate sensor bias
X_CURVATURE = 7  # [-] s of the tire curve F = 2 C alpha (1 - s (2 C alpha / F_z,axle)^2), both axles
X_LOAD_SENSITIVITY = 8  # [-] q of C = C_0 (1 - q r^2), r = (F_z,l - F_z,r) / F_z,axle, both axles
Y_GYRO = 0
Y_FRONT = 1
Y_REAR = 2

DIVIDED_DIFFERENCE_STEP = math.sqrt(3.0)  # h of (44)/(48); sqrt(3) is optimal for Gaussian priors
INVALID_FORCE_STD = 1.0e6  # [N] measurement std given to an axle whose force sensors are invalid
CURVATURE_MAX = 2.0  # [-] upper clamp of s (s = 0.22 / mu^2 reaches it at mu 0.33)
LOAD_SENSITIVITY_MAX = 0.9  # [-] upper clamp of q (C stays positive for any load transfer)
AXLE_LOAD_FLOOR = 500.0  # [N] the axle load used in the tire curve never goes below this
TIRE_LOAD_FLOOR = 100.0  # [N] a tire with less load counts as fully used (wheel lift)
TRANSIENT_GYRO_NOISE_FACTOR = 1.0  # [-] stiffness learns while |a_y / v_x - gamma| > this x gyro noise

# --- layout of the robust state region (relative to ROBUST_STATE_OFFSET) ---
_ST_X = 0  # [N_X] state estimate
_ST_S = _ST_X + N_X  # [N_X*N_X] lower-triangular square root of P, row-major
_ST_INITIALISED = _ST_S + N_X * N_X  # [-] 1.0 once reset has run
_ST_HAVE_PREV = _ST_INITIALISED + 1  # [-] 1.0 when the previous-cycle inputs below are usable
_ST_PREV_VX = _ST_HAVE_PREV + 1  # [m/s]
_ST_PREV_DELTA = _ST_PREV_VX + 1  # [rad] road-wheel angle
_ST_PREV_YAW_ACCEL = _ST_PREV_DELTA + 1  # [rad/s^2] yaw moment of the forces / I_z
_ST_PREV_LAT_ACCEL = _ST_PREV_YAW_ACCEL + 1  # [m/s^2] IMU lateral acceleration
_ST_PREV_LONG_ACCEL = _ST_PREV_LAT_ACCEL + 1  # [m/s^2]
_ST_SINCE_EXCITATION = _ST_PREV_LONG_ACCEL + 1  # [s] time since the last excited cycle
_ST_FZ_FRONT = _ST_SINCE_EXCITATION + 1  # [N] axle vertical load of this cycle (for g(x))
_ST_FZ_REAR = _ST_FZ_FRONT + 1  # [N]
_ST_R2_FRONT = _ST_FZ_REAR + 1  # [-] squared lateral load-transfer ratio of this cycle
_ST_R2_REAR = _ST_R2_FRONT + 1  # [-]
_ST_END = _ST_R2_REAR + 1
# scratch (contents do not matter between cycles)
_W_A = _ST_END  # [N_X * (N_X + N_Y)] matrix to triangularise (K in its last N_Y columns)
_W_SYX = _W_A + N_X * (N_X + N_Y)  # [N_Y * N_X] divided differences of g (48)
_W_FP = _W_SYX  # [N_X] f at +h, then f(x_hat) (time update only: shares _W_SYX)
_W_FM = _W_SYX + N_X  # [N_X] f at -h (time update only)
_W_V = _W_SYX  # [N_X + N_Y] Householder / Givens vector (after _W_SYX is consumed)
_W_XP = _W_SYX + N_Y * N_X  # [N_X] perturbed state
_W_END = _W_XP + N_X
assert _W_END <= ROBUST_STATE_SIZE
assert N_X + N_Y <= N_Y * N_X


@njit(cache=True)
def _triangularise(buf, a0, rows, cols, v0):
    """Householder: make the rows x cols matrix buf[a0:] (row-major) lower-triangular in place.

    Orthogonal column operations keep A A^T, so afterwards A[:, :rows] is a square root S with S S^T = A A^T
    (the triangularisation of (43)/(47)); the diagonal is made non-negative. v0 is a scratch vector [cols].
    """
    for i in range(rows):
        norm2 = 0.0
        for j in range(i, cols):
            value = buf[a0 + i * cols + j]
            norm2 += value * value
        norm = math.sqrt(norm2)
        if norm == 0.0:
            continue
        first = buf[a0 + i * cols + i]
        alpha = -norm if first >= 0.0 else norm
        vnorm2 = 0.0
        for j in range(i, cols):
            vj = buf[a0 + i * cols + j]
            if j == i:
                vj -= alpha
            buf[v0 + j] = vj
            vnorm2 += vj * vj
        if vnorm2 > 0.0:
            for r in range(i, rows):
                dot = 0.0
                for j in range(i, cols):
                    dot += buf[a0 + r * cols + j] * buf[v0 + j]
                scale = 2.0 * dot / vnorm2
                for j in range(i, cols):
                    buf[a0 + r * cols + j] -= scale * buf[v0 + j]
        if buf[a0 + i * cols + i] < 0.0:
            for r in range(i, rows):
                buf[a0 + r * cols + i] = -buf[a0 + r * cols + i]
        for j in range(i + 1, cols):
            buf[a0 + i * cols + j] = 0.0


@njit(cache=True)
def _transition(params, buf, x0, out0, vx, delta, yaw_accel, lat_accel, long_accel, dt):
    """x_{k+1} = f(x_k, u_k): the discretised model (33) of the state described in the module docstring.

    u are the inputs at the middle of the step; beta and gamma take a midpoint (Euler on midpoint inputs) step.
    """
    beta = buf[x0 + X_BETA]
    yaw_rate = buf[x0 + X_YAW_RATE]
    # kinematics of (1)/(4): a_y from the IMU, gamma from the yaw moment of the measured forces
    beta_rate = lat_accel / vx - yaw_rate - beta * long_accel / vx
    # slip angles of (6)/(7) (front axle velocity angle beta + l_f gamma / v_x), at the step's midpoint
    beta_mid = beta + 0.5 * dt * beta_rate
    yaw_mid = yaw_rate + 0.5 * dt * yaw_accel
    alpha_front = delta - math.atan(beta_mid + params[P.LF] * yaw_mid / vx)
    alpha_rear = -math.atan(beta_mid - params[P.LR] * yaw_mid / vx)
    # relaxation (23) with tau = sigma_y / v_x, discretised exactly (zero-order hold)
    lag_gain = 1.0 - math.exp(-dt * vx / params[P.RELAXATION_LENGTH])
    buf[out0 + X_BETA] = beta + dt * (lat_accel / vx - yaw_mid - beta * long_accel / vx)
    buf[out0 + X_YAW_RATE] = yaw_rate + dt * yaw_accel  # (2)/(5) with the measured forces
    buf[out0 + X_ALPHA_F] = buf[x0 + X_ALPHA_F] + lag_gain * (alpha_front - buf[x0 + X_ALPHA_F])
    buf[out0 + X_ALPHA_R] = buf[x0 + X_ALPHA_R] + lag_gain * (alpha_rear - buf[x0 + X_ALPHA_R])
    for i in range(X_LN_CF, N_X):  # random walks (30): stiffness, gyro bias, tire-shape coefficients
        buf[out0 + i] = buf[x0 + i]


@njit(cache=True)
def _axle_stiffness(log_stiffness, load_sensitivity, load_transfer2):
    """Mean per-tire stiffness of an axle [N/rad] at its current left/right load split.

    A concave C(F_z) loses stiffness on the axle average as the load moves to one side:
    C = C_0 (1 - q r^2), the second-order term of any smooth C(F_z) (r = load-transfer ratio).
    """
    return math.exp(log_stiffness) * (1.0 - load_sensitivity * load_transfer2)


@njit(cache=True)
def _tire_curve(stiffness, slip, curvature, axle_load):
    """Axle lateral force [N]: the linear (6)/(7), 2 C alpha, bent by the cubic term of a smooth tire curve.

    F = 2 C alpha (1 - s w^2), w = 2 C alpha / F_z,axle: the first two Taylor terms of any odd saturating
    curve (the magic formula gives s ~ 0.22 / mu^2 for every shape factor); C stays the slope at alpha = 0.
    """
    linear = 2.0 * stiffness * slip
    w = linear / axle_load
    return linear * (1.0 - curvature * w * w)


@njit(cache=True)
def _observation(state, x0):
    """g(x) of (32): the gyro and the tire model on the lagged slip angles [rad/s, N, N]."""
    r0 = ROBUST_STATE_OFFSET
    gyro = state[x0 + X_YAW_RATE] + state[x0 + X_GYRO_BIAS]
    curvature = state[x0 + X_CURVATURE]
    sensitivity = state[x0 + X_LOAD_SENSITIVITY]
    front_c = _axle_stiffness(state[x0 + X_LN_CF], sensitivity, state[r0 + _ST_R2_FRONT])
    rear_c = _axle_stiffness(state[x0 + X_LN_CR], sensitivity, state[r0 + _ST_R2_REAR])
    front = _tire_curve(front_c, state[x0 + X_ALPHA_F], curvature, state[r0 + _ST_FZ_FRONT])
    rear = _tire_curve(rear_c, state[x0 + X_ALPHA_R], curvature, state[r0 + _ST_FZ_REAR])
    return gyro, front, rear


@njit(cache=True)
def _set_diagonal_sqrt(state, stds):
    base = ROBUST_STATE_OFFSET + _ST_S
    for i in range(N_X):
        for j in range(N_X):
            state[base + i * N_X + j] = 0.0
        state[base + i * N_X + i] = stds[i]


@njit(cache=True)
def robust_reset(params, state):
    """Cold-start the robust filter's region of ``state`` (beta 0, C_f = C_r = P.STIFFNESS_INIT)."""
    r0 = ROBUST_STATE_OFFSET
    for i in range(ROBUST_STATE_SIZE):
        state[r0 + i] = 0.0
    log_init = math.log(params[P.STIFFNESS_INIT])
    state[r0 + _ST_X + X_LN_CF] = log_init
    state[r0 + _ST_X + X_LN_CR] = log_init
    state[r0 + _ST_X + X_CURVATURE] = params[_CURVATURE_INIT_SLOT]
    beta_std = params[P.DD1_P0_BETA]
    stiffness_std = params[P.ROBUST_P0_STIFFNESS_REL]
    shape_std = params[_SHAPE_STD_SLOT]
    stds = (beta_std, 10.0 * params[P.DD1_R_YAW_RATE], beta_std, beta_std, stiffness_std, stiffness_std,
            params[P.ROBUST_P0_GYRO_BIAS], shape_std, shape_std)
    _set_diagonal_sqrt(state, stds)
    state[r0 + _ST_INITIALISED] = 1.0
    state[r0 + _ST_SINCE_EXCITATION] = 1.0e9
    state[r0 + _ST_FZ_FRONT] = AXLE_LOAD_FLOOR
    state[r0 + _ST_FZ_REAR] = AXLE_LOAD_FLOOR


@njit(cache=True)
def _covariance(state, i, j):
    """P[i, j] from the lower-triangular square root."""
    s0 = ROBUST_STATE_OFFSET + _ST_S
    total = 0.0
    for k in range(min(i, j) + 1):
        total += state[s0 + i * N_X + k] * state[s0 + j * N_X + k]
    return total


@njit(cache=True)
def _variance(state, i):
    return _covariance(state, i, i)


@njit(cache=True)
def _axle_output(state, log_index, load_transfer2):
    """Published stiffness [N/rad] of an axle and its relative std (first order in ln C_0 and q)."""
    x0 = ROBUST_STATE_OFFSET + _ST_X
    sensitivity = state[x0 + X_LOAD_SENSITIVITY]
    value = _axle_stiffness(state[x0 + log_index], sensitivity, load_transfer2)
    dq = -load_transfer2 / (1.0 - sensitivity * load_transfer2)  # d ln C / d q
    rel_var = _variance(state, log_index) + 2.0 * dq * _covariance(state, log_index, X_LOAD_SENSITIVITY) + \
        dq * dq * _variance(state, X_LOAD_SENSITIVITY)
    return value, math.sqrt(max(rel_var, 0.0))


@njit(cache=True)
def _write_outputs(params, state, outputs, front_ok, rear_ok, moving):
    """CF, CR, their std and validity; BETA_RAW, BETA_STD, BETA_VALID from the filter state."""
    r0 = ROBUST_STATE_OFFSET
    front, front_rel_std = _axle_output(state, X_LN_CF, state[r0 + _ST_R2_FRONT])
    rear, rear_rel_std = _axle_output(state, X_LN_CR, state[r0 + _ST_R2_REAR])
    beta_std = math.sqrt(_variance(state, X_BETA))
    outputs[OUT.CF] = front
    outputs[OUT.CR] = rear
    outputs[OUT.CF_STD] = front * front_rel_std
    outputs[OUT.CR_STD] = rear * rear_rel_std
    excited = state[r0 + _ST_SINCE_EXCITATION] <= params[P.VALID_EXCITATION_HOLD]
    rel_limit = params[P.VALID_STIFFNESS_REL_STD]
    outputs[OUT.CF_VALID] = 1.0 if (moving and excited and front_ok and front_rel_std < rel_limit) else 0.0
    outputs[OUT.CR_VALID] = 1.0 if (moving and excited and rear_ok and rear_rel_std < rel_limit) else 0.0
    outputs[OUT.BETA_RAW] = state[r0 + _ST_X + X_BETA]
    outputs[OUT.BETA_STD] = beta_std
    outputs[OUT.BETA_VALID] = 1.0 if (moving and beta_std < params[P.VALID_BETA_STD]) else 0.0


@njit(cache=True)
def _load_transfer2(left, right):
    """Squared lateral load-transfer ratio ((F_z,l - F_z,r) / (F_z,l + F_z,r))^2 of an axle [-]."""
    left = max(left, 0.0)
    right = max(right, 0.0)
    total = max(left + right, AXLE_LOAD_FLOOR)
    ratio = min((left - right) / total, 1.0)
    return ratio * ratio


@njit(cache=True)
def robust_update(params, inputs, state, outputs):
    """One cycle of the joint DD1 filter (outputs VX, STEER_ANGLE, FX_*, YAW_MOMENT already filled).

    Time update (42)-(45) from the previous cycle's inputs, then the measurement update (34)-(40), (46)-(50)
    with this cycle's gyro and axle lateral forces. Writes CF, CR, CF_STD, CR_STD, CF_VALID, CR_VALID,
    BETA_RAW, BETA_STD, BETA_VALID.
    """
    r0 = ROBUST_STATE_OFFSET
    if state[r0 + _ST_INITIALISED] != 1.0:
        robust_reset(params, state)
    nominal_dt = params[P.DT]
    dt = min(max(inputs[IN.DT], 0.1 * nominal_dt), 10.0 * nominal_dt)
    vx = outputs[OUT.VX]
    delta = outputs[OUT.STEER_ANGLE]
    gyro = inputs[IN.YAW_RATE]
    imu_ok = inputs[IN.IMU_OK] == 1.0 and inputs[IN.STEERING_OK] == 1.0
    front_ok = inputs[IN.TIRE_FL_OK] == 1.0 and inputs[IN.TIRE_FR_OK] == 1.0
    rear_ok = inputs[IN.TIRE_RL_OK] == 1.0 and inputs[IN.TIRE_RR_OK] == 1.0
    moving = vx >= params[P.MIN_SPEED] and imu_ok and math.isfinite(vx)
    if not moving:
        # hold: no prediction, no update, everything invalid; restart the kinematics when moving again
        state[r0 + _ST_HAVE_PREV] = 0.0
        state[r0 + _ST_SINCE_EXCITATION] += dt
        _write_outputs(params, state, outputs, front_ok, rear_ok, False)
        return

    fy_front = inputs[IN.FY_FL] + inputs[IN.FY_FR]  # wheel frame
    fy_rear = inputs[IN.FY_RL] + inputs[IN.FY_RR]
    fx_front = outputs[OUT.FX_FL] + outputs[OUT.FX_FR]
    # excitation gate (ERRATA: real excitation, not the paper's 0.001 dead zone); gamma of the last cycle
    # and a lateral acceleration that makes the slip angles large against the steering and timing noise
    excited = (abs(delta) > params[P.GATE_STEER] or abs(state[r0 + _ST_X + X_YAW_RATE]) > params[P.GATE_YAW_RATE]) \
        and abs(inputs[IN.LAT_ACCEL]) > params[P.GATE_LAT_ACCEL]
    # without excitation there is no load transfer to speak of: r = 0, so the published C (= C_0) holds
    # exactly, vertical-force noise included
    if front_ok:
        state[r0 + _ST_FZ_FRONT] = max(inputs[IN.FZ_FL] + inputs[IN.FZ_FR], AXLE_LOAD_FLOOR)
        state[r0 + _ST_R2_FRONT] = _load_transfer2(inputs[IN.FZ_FL], inputs[IN.FZ_FR]) if excited else 0.0
    if rear_ok:
        state[r0 + _ST_FZ_REAR] = max(inputs[IN.FZ_RL] + inputs[IN.FZ_RR], AXLE_LOAD_FLOOR)
        state[r0 + _ST_R2_REAR] = _load_transfer2(inputs[IN.FZ_RL], inputs[IN.FZ_RR]) if excited else 0.0
    front_body = fy_front * math.cos(delta) + fx_front * math.sin(delta)  # front axle force on the body, y
    # (1) with the IMU's a_y: a force-sensor gain error then scales C only, instead of tilting beta
    lat_accel = inputs[IN.LAT_ACCEL]
    if front_ok and rear_ok:
        yaw_accel = (params[P.LF] * front_body - params[P.LR] * fy_rear + outputs[OUT.YAW_MOMENT]) / \
            params[P.YAW_INERTIA]  # (2)
    else:
        yaw_accel = 0.0  # the gyro alone carries gamma (see the yaw-rate process noise)

    if state[r0 + _ST_HAVE_PREV] == 1.0:
        # inputs at the midpoint of the step (mean of the previous and this cycle): second-order accurate
        _time_update(params, state, 0.5 * (state[r0 + _ST_PREV_VX] + vx),
                     0.5 * (state[r0 + _ST_PREV_DELTA] + delta),
                     0.5 * (state[r0 + _ST_PREV_YAW_ACCEL] + yaw_accel),
                     0.5 * (state[r0 + _ST_PREV_LAT_ACCEL] + lat_accel),
                     0.5 * (state[r0 + _ST_PREV_LONG_ACCEL] + inputs[IN.LONG_ACCEL]), dt, front_ok and rear_ok)
        if excited:
            state[r0 + _ST_SINCE_EXCITATION] = 0.0
        else:
            state[r0 + _ST_SINCE_EXCITATION] += dt
        # beta is known apart from C only while the kinematics move it: in quasi-steady cornering
        # a_y / v_x - gamma is the difference of two large, slightly miscalibrated numbers, beta and C slide
        # together, so C learns only while the sideslip rate clearly exceeds the gyro noise
        sideslip_rate = 0.5 * (state[r0 + _ST_PREV_LAT_ACCEL] + lat_accel) / vx - state[r0 + _ST_X + X_YAW_RATE]
        transient = abs(sideslip_rate) > TRANSIENT_GYRO_NOISE_FACTOR * params[P.DD1_R_YAW_RATE]
        learn = excited and transient
        _measurement_update(params, inputs, outputs, state, gyro, fy_front, fy_rear, front_ok, rear_ok,
                            learn and front_ok, learn and rear_ok)
    else:
        state[r0 + _ST_X + X_YAW_RATE] = gyro - state[r0 + _ST_X + X_GYRO_BIAS]
    state[r0 + _ST_HAVE_PREV] = 1.0
    state[r0 + _ST_PREV_VX] = vx
    state[r0 + _ST_PREV_DELTA] = delta
    state[r0 + _ST_PREV_YAW_ACCEL] = yaw_accel
    state[r0 + _ST_PREV_LAT_ACCEL] = lat_accel
    state[r0 + _ST_PREV_LONG_ACCEL] = inputs[IN.LONG_ACCEL]
    _write_outputs(params, state, outputs, front_ok, rear_ok, True)


@njit(cache=True)
def _time_update(params, state, vx, delta, yaw_accel, lat_accel, long_accel, dt, forces_ok):
    """DD1 a priori step (42)-(45): x_bar = f(x_hat, u), S_bar = tria([S_xx_hat, S_v])."""
    r0 = ROBUST_STATE_OFFSET
    x0 = r0 + _ST_X
    s0 = r0 + _ST_S
    a0 = r0 + _W_A
    xp = r0 + _W_XP
    fp = r0 + _W_FP
    fm = r0 + _W_FM
    h = DIVIDED_DIFFERENCE_STEP
    cols = N_X  # S_xx_hat is N_X x N_X; the diagonal S_v is added by rank-one updates below
    for j in range(N_X):  # (44): column j from the j-th column of S_x
        for i in range(N_X):
            state[xp + i] = state[x0 + i] + h * state[s0 + i * N_X + j]
        _transition(params, state, xp, fp, vx, delta, yaw_accel, lat_accel, long_accel, dt)
        for i in range(N_X):
            state[xp + i] = state[x0 + i] - h * state[s0 + i * N_X + j]
        _transition(params, state, xp, fm, vx, delta, yaw_accel, lat_accel, long_accel, dt)
        for i in range(N_X):
            state[a0 + i * cols + j] = (state[fp + i] - state[fm + i]) / (2.0 * h)
    _transition(params, state, x0, fp, vx, delta, yaw_accel, lat_accel, long_accel, dt)  # (42)
    for i in range(N_X):
        state[x0 + i] = state[fp + i]
    _triangularise(state, a0, N_X, cols, r0 + _W_V)
    for i in range(N_X):
        for j in range(N_X):
            state[s0 + i * N_X + j] = state[a0 + i * cols + j] if j <= i else 0.0
    # (45): additive process noise, S_v diagonal: the beta model-error density plus the sensor noise that the
    # kinematics integrate (IMU a_y for beta, four tires of force noise for gamma) and that the steering
    # puts into the front slip; then the random walks.
    sqrt_dt = math.sqrt(dt)
    mass = params[P.MASS]
    axle_force_noise = math.sqrt(2.0) * params[P.ROBUST_R_FORCE_ABS] + \
        params[P.ROBUST_R_FORCE_REL] * abs(lat_accel) * mass * 0.5  # [N] per axle
    beta_rate_noise = params[_LAT_ACCEL_NOISE_SLOT] / vx  # the IMU a_y integrated by (1)
    beta_std = math.sqrt(params[P.ROBUST_Q_BETA] ** 2 * dt + (dt * beta_rate_noise) ** 2)
    if forces_ok:
        yaw_accel_noise = math.sqrt(params[P.LF] ** 2 + params[P.LR] ** 2) * axle_force_noise / \
            params[P.YAW_INERTIA]
        yaw_std = dt * yaw_accel_noise
    else:  # no yaw moment known: gamma is a random walk the gyro measures
        yaw_std = params[P.DD1_Q_YAW_RATE] * sqrt_dt
    lag_gain = 1.0 - math.exp(-dt * vx / params[P.RELAXATION_LENGTH])
    stiffness_walk = params[P.ROBUST_Q_STIFFNESS_REL] * sqrt_dt
    stiffness_cap2 = params[P.ROBUST_P0_STIFFNESS_REL] ** 2
    shape_std = params[_SHAPE_STD_SLOT]
    _add_process_noise(state, X_BETA, beta_std)
    _add_process_noise(state, X_YAW_RATE, yaw_std)
    _add_process_noise(state, X_ALPHA_F, lag_gain * params[_STEER_NOISE_SLOT])
    # the random walks stop at their initial std (a continuous cap: the variance settles on it)
    _add_process_noise(state, X_LN_CF, _capped_walk(state, X_LN_CF, stiffness_walk, stiffness_cap2))
    _add_process_noise(state, X_LN_CR, _capped_walk(state, X_LN_CR, stiffness_walk, stiffness_cap2))
    _add_process_noise(state, X_GYRO_BIAS, params[P.ROBUST_Q_GYRO_BIAS] * sqrt_dt)
    for i in (X_CURVATURE, X_LOAD_SENSITIVITY):  # the tire shape may change with the road
        _add_process_noise(state, i, _capped_walk(state, i, shape_std * sqrt_dt, shape_std * shape_std))


@njit(cache=True)
def _capped_walk(state, index, step_std, cap_variance):
    """Random-walk std of one step, reduced so that the variance never exceeds cap_variance."""
    room = cap_variance - _variance(state, index)
    return math.sqrt(min(step_std * step_std, room)) if room > 0.0 else 0.0


@njit(cache=True)
def _add_process_noise(state, index, std):
    """S S^T + std^2 e_i e_i^T by Givens rotations on the lower-triangular S (the S_v block of (43))."""
    if std <= 0.0:
        return
    s0 = ROBUST_STATE_OFFSET + _ST_S
    x = ROBUST_STATE_OFFSET + _W_V  # the appended column std * e_index, rotated into S column by column
    for i in range(N_X):
        state[x + i] = std if i == index else 0.0
    for k in range(index, N_X):
        diag = state[s0 + k * N_X + k]
        radius = math.sqrt(diag * diag + state[x + k] * state[x + k])
        if radius == 0.0:
            continue
        c = diag / radius
        sn = state[x + k] / radius
        state[s0 + k * N_X + k] = radius
        for i in range(k + 1, N_X):
            sik = state[s0 + i * N_X + k]
            state[s0 + i * N_X + k] = c * sik + sn * state[x + i]
            state[x + i] = -sn * sik + c * state[x + i]


@njit(cache=True)
def _axle_force_std(params, inputs, outputs, predicted, fl, fr, zl, zr, xl, xr):
    """Measurement std of one axle's summed force [N], inflated near the friction limit (25).

    The utilisation is the friction circle's, sqrt(F_x^2 + F_y^2) / (mu F_z), per tire (F_x from the observer
    (22)): under braking or traction the lateral curve is no longer the pure-slip one. The relative part
    scales with the PREDICTED force: weights from the noisy measurement itself would favour the samples whose
    noise happened to shrink |F| and bias C low.
    """
    tire_std = params[P.ROBUST_R_FORCE_REL] * 0.5 * abs(predicted) + params[P.ROBUST_R_FORCE_ABS]
    mu = params[P.FRICTION_COEFFICIENT]
    use_l = math.hypot(inputs[fl], outputs[xl]) / (mu * max(inputs[zl], TIRE_LOAD_FLOOR))
    use_r = math.hypot(inputs[fr], outputs[xr]) / (mu * max(inputs[zr], TIRE_LOAD_FLOOR))
    ratio = max(use_l, use_r) / params[P.ROBUST_FRICTION_UTILISATION]
    inflation = 1.0 + ratio ** 4
    return math.sqrt(2.0) * tire_std * inflation


@njit(cache=True)
def _measurement_update(params, inputs, outputs, state, gyro, fy_front, fy_rear, front_ok, rear_ok,
                        update_front_stiffness, update_rear_stiffness):
    """DD1 measurement step (46)-(50), (34), (35), (40) in square-root Joseph form with gated gain rows."""
    r0 = ROBUST_STATE_OFFSET
    x0 = r0 + _ST_X
    s0 = r0 + _ST_S
    a0 = r0 + _W_A
    syx = r0 + _W_SYX
    xp = r0 + _W_XP
    cols = N_X + N_Y  # A = [S_bar - K S_yx, K S_w]; K is kept in its last N_Y columns until then
    h = DIVIDED_DIFFERENCE_STEP
    predicted_gyro, predicted_front, predicted_rear = _observation(state, x0)  # (46)
    std_gyro = params[P.DD1_R_YAW_RATE]
    std_front = _axle_force_std(params, inputs, outputs, predicted_front, IN.FY_FL, IN.FY_FR, IN.FZ_FL, IN.FZ_FR,
                                OUT.FX_FL, OUT.FX_FR) if front_ok else INVALID_FORCE_STD
    std_rear = _axle_force_std(params, inputs, outputs, predicted_rear, IN.FY_RL, IN.FY_RR, IN.FZ_RL, IN.FZ_RR,
                               OUT.FX_RL, OUT.FX_RR) if rear_ok else INVALID_FORCE_STD
    nu_gyro = gyro - predicted_gyro
    nu_front = fy_front - predicted_front if front_ok else 0.0
    nu_rear = fy_rear - predicted_rear if rear_ok else 0.0
    for j in range(N_X):  # (48), both evaluations at the a priori x_bar (erratum of (48))
        for i in range(N_X):
            state[xp + i] = state[x0 + i] + h * state[s0 + i * N_X + j]
        gyro_p, front_p, rear_p = _observation(state, xp)
        for i in range(N_X):
            state[xp + i] = state[x0 + i] - h * state[s0 + i * N_X + j]
        gyro_m, front_m, rear_m = _observation(state, xp)
        state[syx + Y_GYRO * N_X + j] = (gyro_p - gyro_m) / (2.0 * h)
        state[syx + Y_FRONT * N_X + j] = (front_p - front_m) / (2.0 * h)
        state[syx + Y_REAR * N_X + j] = (rear_p - rear_m) / (2.0 * h)
    # (47): P_y = S_yx S_yx^T + S_w S_w^T (3 x 3 symmetric, inverted in closed form by cofactors)
    p00 = std_gyro * std_gyro
    p11 = std_front * std_front
    p22 = std_rear * std_rear
    p01 = 0.0
    p02 = 0.0
    p12 = 0.0
    for j in range(N_X):
        a = state[syx + j]
        b = state[syx + N_X + j]
        c = state[syx + 2 * N_X + j]
        p00 += a * a
        p11 += b * b
        p22 += c * c
        p01 += a * b
        p02 += a * c
        p12 += b * c
    c00 = p11 * p22 - p12 * p12
    c01 = p02 * p12 - p01 * p22
    c02 = p01 * p12 - p02 * p11
    det = p00 * c00 + p01 * c01 + p02 * c02
    i00 = c00 / det
    i01 = c01 / det
    i02 = c02 / det
    i11 = (p00 * p22 - p02 * p02) / det
    i12 = (p01 * p02 - p00 * p12) / det
    i22 = (p00 * p11 - p01 * p01) / det
    # (50) P_xy = S_x S_yx^T, then (35) K = P_xy P_y^-1, into the last N_Y columns of A
    for i in range(N_X):
        pxy0 = 0.0
        pxy1 = 0.0
        pxy2 = 0.0
        for j in range(i + 1):
            sij = state[s0 + i * N_X + j]
            pxy0 += sij * state[syx + j]
            pxy1 += sij * state[syx + N_X + j]
            pxy2 += sij * state[syx + 2 * N_X + j]
        state[a0 + i * cols + N_X + Y_GYRO] = pxy0 * i00 + pxy1 * i01 + pxy2 * i02
        state[a0 + i * cols + N_X + Y_FRONT] = pxy0 * i01 + pxy1 * i11 + pxy2 * i12
        state[a0 + i * cols + N_X + Y_REAR] = pxy0 * i02 + pxy1 * i12 + pxy2 * i22
    # excitation gate: without it the stiffness (and tire-shape) rows of K are zero, the values hold
    for m in range(N_Y):
        if not update_front_stiffness:
            state[a0 + X_LN_CF * cols + N_X + m] = 0.0
        if not update_rear_stiffness:
            state[a0 + X_LN_CR * cols + N_X + m] = 0.0
        if not (update_front_stiffness and update_rear_stiffness):
            state[a0 + X_CURVATURE * cols + N_X + m] = 0.0
            state[a0 + X_LOAD_SENSITIVITY * cols + N_X + m] = 0.0
    # (34)
    for i in range(N_X):
        k = a0 + i * cols + N_X
        state[x0 + i] += state[k + Y_GYRO] * nu_gyro + state[k + Y_FRONT] * nu_front + state[k + Y_REAR] * nu_rear
    log_min = math.log(params[P.STIFFNESS_MIN])
    log_max = math.log(params[P.STIFFNESS_MAX])
    state[x0 + X_LN_CF] = min(max(state[x0 + X_LN_CF], log_min), log_max)
    state[x0 + X_LN_CR] = min(max(state[x0 + X_LN_CR], log_min), log_max)
    state[x0 + X_CURVATURE] = min(max(state[x0 + X_CURVATURE], 0.0), CURVATURE_MAX)
    state[x0 + X_LOAD_SENSITIVITY] = min(max(state[x0 + X_LOAD_SENSITIVITY], 0.0), LOAD_SENSITIVITY_MAX)
    # (40) in square-root Joseph form: S_hat = tria([S_bar - K S_yx, K S_w]) (valid for the gated K too)
    for i in range(N_X):
        k = a0 + i * cols + N_X
        for j in range(N_X):
            state[a0 + i * cols + j] = state[s0 + i * N_X + j] - state[k + Y_GYRO] * state[syx + j] - \
                state[k + Y_FRONT] * state[syx + N_X + j] - state[k + Y_REAR] * state[syx + 2 * N_X + j]
        state[k + Y_GYRO] *= std_gyro
        state[k + Y_FRONT] *= std_front
        state[k + Y_REAR] *= std_rear
    _triangularise(state, a0, N_X, cols, r0 + _W_V)
    for i in range(N_X):
        for j in range(N_X):
            state[s0 + i * N_X + j] = state[a0 + i * cols + j] if j <= i else 0.0


@njit(cache=True)
def robust_restore(params, state, front_stiffness, rear_stiffness, front_variance, rear_variance):
    """Use a persisted C_f, C_r [N/rad] with variances [(N/rad)^2] as the prior (cross-correlations cleared).

    The values are taken as the equal-load stiffness C_0. Non-finite values keep the current estimate;
    stiffness is clamped to [STIFFNESS_MIN, STIFFNESS_MAX], its relative std to ROBUST_P0_STIFFNESS_REL.
    """
    r0 = ROBUST_STATE_OFFSET
    if state[r0 + _ST_INITIALISED] != 1.0:
        robust_reset(params, state)
    low = params[P.STIFFNESS_MIN]
    high = params[P.STIFFNESS_MAX]
    cap = params[P.ROBUST_P0_STIFFNESS_REL]
    front = math.exp(state[r0 + _ST_X + X_LN_CF])
    rear = math.exp(state[r0 + _ST_X + X_LN_CR])
    front_rel = math.sqrt(_variance(state, X_LN_CF))
    rear_rel = math.sqrt(_variance(state, X_LN_CR))
    if math.isfinite(front_stiffness) and math.isfinite(front_variance) and front_variance >= 0.0:
        front = min(max(front_stiffness, low), high)
        front_rel = min(math.sqrt(front_variance) / front, cap)
    if math.isfinite(rear_stiffness) and math.isfinite(rear_variance) and rear_variance >= 0.0:
        rear = min(max(rear_stiffness, low), high)
        rear_rel = min(math.sqrt(rear_variance) / rear, cap)
    stds = (math.sqrt(_variance(state, X_BETA)), math.sqrt(_variance(state, X_YAW_RATE)),
            math.sqrt(_variance(state, X_ALPHA_F)), math.sqrt(_variance(state, X_ALPHA_R)), front_rel, rear_rel,
            math.sqrt(_variance(state, X_GYRO_BIAS)), math.sqrt(_variance(state, X_CURVATURE)),
            math.sqrt(_variance(state, X_LOAD_SENSITIVITY)))
    _set_diagonal_sqrt(state, stds)
    state[r0 + _ST_X + X_LN_CF] = math.log(front)
    state[r0 + _ST_X + X_LN_CR] = math.log(rear)
