"""Fault check of the load-sensing hubs, every cycle and every mode: writes outputs[OUT.HUB_FAULTS].

Bit w of the mask (wheel w in FL, FR, RL, RR order) is set while that tire's hub is flagged. The robust
filter (kernels/robust.py, run after this) takes an axle with a flagged tire to its hub-free model. The
checks need no sensor beyond the hubs, the IMU, the steering angle and the motors:

* silent: TIRE_x_OK is 0 after the tire sent valid frames since the reset (a car that never sent TIRE_*
  frames has no hubs and gets no bits);
* stuck: a live tire's F_y bit-identical for P.HUB_CHECK_STUCK while its partner's F_y changes;
* force balance, per axle: the rigid-body inversion of the planar dynamics (1)/(2) from the IMU,
      F_f cos(delta) + F_x,f sin(delta) + F_r = m a_y
      l_f (F_f cos(delta) + F_x,f sin(delta)) - l_r F_r + M_z = I_z d(gamma)/dt
  gives each axle's lateral force. The residual r = hub sum - inversion goes through two first-order
  low-pass stages (time constant P.HUB_CHECK_TIME_CONSTANT each: one stage keeps too much of the
  differentiated gyro's noise), as do the hub forces it is compared with. Two errors of a healthy car are
  learned and taken out of it (memory LEARN_WINDOW, only while every hub is live and none is flagged): per
  axle, a weighted least squares of the residual on [hub sum, its rate] gives
    - the axle's apparent gain. A gain common to all four hubs (or a mass error, a passenger) shows on both
      axles alike, a gain on ONE tire on its own axle only: the common gain kappa is the two axles' weighted
      mean while they agree within 3 std (at the first corner the rear, which follows the front's yaw, is
      not yet known), else the smaller one if they agree in sign, else 0; within +-the relative tolerance;
    - the sampling skew (lag): the ECUs sample up to one period apart (each its own phase), so an axle's
      residual carries lag x d(axle force)/dt; within +-one period.
  The corrected residual r' = r - kappa F_axle - lag dF_axle/dt flags the axle when
      |r'| > max(hypot(noise, max(SKEW_UNCERTAINTY dt, 3 std(lag)) |dF_axle/dt|),
                 min(force tolerance, relative tolerance x min_w |F_w (1 - kappa) - r'|))
  F_w (1 - kappa) - r' is the force tire w would carry were its partner exact, so a gain error beyond the
  relative tolerance on either tire, and an offset beyond the force tolerance at any load, both cross it.
  The noise is BALANCE_NOISE_SIGMAS stds of the two-stage residual from the sensors' own noise (measured:
  the gyro from its second differences, the rest from the first differences of the gyro-free residual; at
  least the configured noise), and never below P.HUB_CHECK_BALANCE_NOISE;
* partner difference in straight driving, for that axle: while the balance gives the axle less than the
  force tolerance, and its force changes too little to leave it within 2 tau, the tires carry almost no
  lateral force and no load transfer, so a low-passed |F_l - F_r| beyond the force tolerance is an offset.
  (The axle's force, not a_y, tells straight: as a_y crosses zero in a lane change the rear axle still
  carries the yaw moment, 1.8 kN, split 40/60 by load.)

A flagged tire is cleared only after every check, the axle's balance included, has passed for
P.HUB_CHECK_HOLD without a break; cycles in which the balance cannot be formed (IMU, steering or a
tire frame missing) neither break nor extend that time.
"""
import math

from numba import njit

from estimator.kernels import state_layout as L
from estimator.kernels.slots import IN, OUT, P

_IN_FY = int(IN.FY_FL)
_IN_TIRE_OK = int(IN.TIRE_FL_OK)
NOISE_WINDOW = 2.0  # [s] time constant of the measured noise variances
LEARN_WINDOW = 10.0  # [s] memory of the axles' apparent gains and sampling skews
BALANCE_NOISE_SIGMAS = 5.0  # [-] a residual within this many stds of the sensors' noise is the balance's own
SKEW_UNCERTAINTY = 0.3  # [periods] the sampling skew left after the learned one, as a residual's lag


@njit(cache=True)
def _axle_balance_residual(params, inputs, outputs, axle, yaw_accel):
    """Hub-force sum of an axle minus the rigid-body inversion's axle force [N] (wheel frame for the front).

    Solving the two balances of the module docstring for the axle forces (L = l_f + l_r):
        F_f cos(delta) + F_x,f sin(delta) = (l_r m a_y + I_z gamma' - M_z) / L
        F_r = (l_f m a_y - I_z gamma' + M_z) / L
    """
    lf = params[P.LF]
    lr = params[P.LR]
    wheelbase = lf + lr
    mass_accel = params[P.MASS] * inputs[IN.LAT_ACCEL]
    yaw_term = params[P.YAW_INERTIA] * yaw_accel - outputs[OUT.YAW_MOMENT]
    hub_sum = inputs[_IN_FY + 2 * axle] + inputs[_IN_FY + 2 * axle + 1]
    if axle == 0:
        delta = outputs[OUT.STEER_ANGLE]
        body_force = (lr * mass_accel + yaw_term) / wheelbase
        longitudinal = (outputs[OUT.FX_FL] + outputs[OUT.FX_FR]) * math.sin(delta)
        return hub_sum - (body_force - longitudinal) / math.cos(delta)
    return hub_sum - (lf * mass_accel - yaw_term) / wheelbase


@njit(cache=True)
def _two_stage_gains(smoothing):
    """Variance gains [-] of the two-stage low-pass (pole b = 1 - a) for white noise and for its first
    difference: sum h_k^2 = a^4 (1 + b^2) / (1 - b^2)^3 and sum (h_k - h_k-1)^2 = 2 a^6 / (1 - b^2)^3."""
    b2 = (1.0 - smoothing) ** 2
    denominator = (1.0 - b2) ** 3
    return smoothing ** 4 * (1.0 + b2) / denominator, 2.0 * smoothing ** 6 / denominator


@njit(cache=True)
def _balance_noise(params, state, axle, dt, white_gain, difference_gain):
    """BALANCE_NOISE_SIGMAS x the std [N] of an axle's two-stage residual from the sensors' own noise.

    The gyro enters through its first difference, weighted I_z / (L dt); everything else (the hubs, a_y)
    is white. Each variance is the measured one, at least the configured (gyro DD1_R_YAW_RATE, a_y
    ROBUST_R_LAT_ACCEL through m l / L on the larger lever).
    """
    wheelbase = params[P.LF] + params[P.LR]
    gyro_var = max(state[L.HUB_GYRO_NOISE], params[P.DD1_R_YAW_RATE] ** 2)
    lever = max(params[P.LF], params[P.LR])
    white_var = max(state[L.HUB_RAW_NOISE + 3 * axle + 2],
                    (params[P.MASS] * lever / wheelbase * params[P.ROBUST_R_LAT_ACCEL]) ** 2)
    yaw_weight = params[P.YAW_INERTIA] / (wheelbase * dt)
    return BALANCE_NOISE_SIGMAS * math.sqrt(white_gain * white_var + difference_gain * yaw_weight ** 2 * gyro_var)


@njit(cache=True)
def _learned_gain_and_lag(params, state, axle, dt, rate, learning, learn_memory, correlation, white_gain,
                          difference_gain):
    """(gain, its variance, lag [s], its std [s], noise floor [N]) of an axle: the weighted least squares of its
    two-stage residual on [hub sum, its rate], the sums updated while ``learning``."""
    relative_tolerance = params[P.HUB_CHECK_RELATIVE_TOLERANCE]
    s = L.HUB_LEARN + 5 * axle
    floor = max(params[P.HUB_CHECK_BALANCE_NOISE], _balance_noise(params, state, axle, dt, white_gain, difference_gain))
    weight = (BALANCE_NOISE_SIGMAS / floor) ** 2 / correlation  # 1 / the residual's noise variance
    hub_sum = state[L.HUB_FORCE2 + 2 * axle] + state[L.HUB_FORCE2 + 2 * axle + 1]
    if learning:
        residual = state[L.HUB_RESIDUAL2 + axle]
        for i, value in enumerate((hub_sum * hub_sum, hub_sum * rate, rate * rate, residual * hub_sum,
                                   residual * rate)):
            state[s + i] += weight * value - learn_memory * state[s + i]
    # priors: gain 0 with std the relative tolerance, lag 0 with std half a period
    a11 = state[s] + relative_tolerance ** -2
    a12 = state[s + 1]
    a22 = state[s + 2] + (0.5 * dt) ** -2
    determinant = a11 * a22 - a12 * a12
    gain = (a22 * state[s + 3] - a12 * state[s + 4]) / determinant
    lag = min(max((a11 * state[s + 4] - a12 * state[s + 3]) / determinant, -dt), dt)
    return gain, a22 / determinant, lag, math.sqrt(a11 / determinant), floor


@njit(cache=True)
def _common_gain(front_gain, front_variance, rear_gain, rear_variance, relative_tolerance):
    """The gain common to all four hubs [-], within +-relative_tolerance.

    A gain common to all four hubs (or a mass error, a passenger) shows on both axles alike, a gain on one
    tire on its axle only. While the two axles' gains agree within 3 std they are one common gain (their
    weighted mean: at the first corner the rear, which follows the front's yaw, has not been seen yet);
    once they differ, the common part is the smaller one when they agree in sign, else none.
    """
    difference = front_gain - rear_gain
    if difference * difference <= 9.0 * (front_variance + rear_variance):
        kappa = (front_gain / front_variance + rear_gain / rear_variance) / \
            (1.0 / front_variance + 1.0 / rear_variance)
    elif front_gain * rear_gain > 0.0:
        kappa = min(abs(front_gain), abs(rear_gain)) * (1.0 if front_gain > 0.0 else -1.0)
    else:
        kappa = 0.0
    return min(max(kappa, -relative_tolerance), relative_tolerance)


@njit(cache=True)
def _yaw_acceleration(inputs, state, dt, noise_memory):
    """(balance possible, gamma' [rad/s^2]) from the gyro's first difference (its noise is low-passed with the
    residual); updates the gyro's history and its noise variance from the second differences."""
    gyro = inputs[IN.YAW_RATE]
    reference_ok = inputs[IN.IMU_OK] > 0.5 and inputs[IN.STEERING_OK] > 0.5
    samples = state[L.HUB_GYRO_SAMPLES]
    balance_possible = reference_ok and samples > 0.5
    yaw_accel = (gyro - state[L.HUB_PREV_GYRO]) / dt if balance_possible else 0.0
    if reference_ok and samples > 1.5:  # white gyro noise: var(second difference) = 6 sigma^2
        second = gyro - 2.0 * state[L.HUB_PREV_GYRO] + state[L.HUB_PREV_GYRO2]
        state[L.HUB_GYRO_NOISE] += noise_memory * (second * second / 6.0 - state[L.HUB_GYRO_NOISE])
    state[L.HUB_PREV_GYRO2] = state[L.HUB_PREV_GYRO]
    state[L.HUB_PREV_GYRO] = gyro
    state[L.HUB_GYRO_SAMPLES] = min(samples + 1.0, 2.0) if reference_ok else 0.0
    return balance_possible, yaw_accel


@njit(cache=True)
def _update_unchanged_times(params, inputs, state, dt):
    """(front, rear) unstuck: per axle, whether a tire whose F_y had been unchanged for P.HUB_CHECK_STUCK [s]
    moved again this cycle; updates each tire's unchanged time [s], last valid F_y and ever-valid mark."""
    stuck_time = params[P.HUB_CHECK_STUCK]
    front_unstuck = False
    rear_unstuck = False
    for w in range(L.N_WHEELS):
        force = inputs[_IN_FY + w]
        if inputs[_IN_TIRE_OK + w] > 0.5:
            if state[L.HUB_EVER_VALID + w] > 0.5 and force == state[L.HUB_PREV_FY + w]:
                state[L.HUB_UNCHANGED_TIME + w] += dt
            else:
                if state[L.HUB_UNCHANGED_TIME + w] >= stuck_time:
                    if w < 2:
                        front_unstuck = True
                    else:
                        rear_unstuck = True
                state[L.HUB_UNCHANGED_TIME + w] = 0.0
            state[L.HUB_EVER_VALID + w] = 1.0
            state[L.HUB_PREV_FY + w] = force
        else:
            state[L.HUB_UNCHANGED_TIME + w] = 0.0
    return front_unstuck, rear_unstuck


@njit(cache=True)
def _axle_live(inputs, axle):
    """Whether both tires of the axle (0 front, 1 rear) sent a valid frame this cycle."""
    left_ok = inputs[_IN_TIRE_OK + 2 * axle]
    right_ok = inputs[_IN_TIRE_OK + 2 * axle + 1]
    return left_ok > 0.5 and right_ok > 0.5


@njit(cache=True)
def _all_hubs_healthy(inputs, state):
    """Whether every hub is live and no tire is flagged (the condition for learning the gains and skews)."""
    any_flagged = False
    for w in range(L.N_WHEELS):
        any_flagged = any_flagged or state[L.HUB_FLAGGED + w] > 0.5
    all_live = True
    for w in range(L.N_WHEELS):
        all_live = all_live and inputs[_IN_TIRE_OK + w] > 0.5
    return all_live and not any_flagged


@njit(cache=True)
def _low_pass_hub_forces(inputs, state, axle, dt, smoothing):
    """Both low-pass stages of the axle's live tire forces [N]; returns the rate [N/s] of their second-stage sum."""
    rate = 0.0
    for w in (2 * axle, 2 * axle + 1):
        if inputs[_IN_TIRE_OK + w] > 0.5:
            first = state[L.HUB_FORCE + w] + smoothing * (inputs[_IN_FY + w] - state[L.HUB_FORCE + w])
            second = state[L.HUB_FORCE2 + w] + smoothing * (first - state[L.HUB_FORCE2 + w])
            rate += (second - state[L.HUB_FORCE2 + w]) / dt
            state[L.HUB_FORCE + w] = first
            state[L.HUB_FORCE2 + w] = second
    return rate


@njit(cache=True)
def _low_pass_residual(inputs, state, axle, raw, gyro_free, smoothing, noise_memory):
    """Both low-pass stages of the axle's balance residual [N] and its partner difference [N], and the noise
    variance [N^2] of its gyro-free residual from the first differences."""
    noise = L.HUB_RAW_NOISE + 3 * axle  # [have previous, previous gyro-free residual, its variance]
    if state[noise] > 0.5:
        step = gyro_free - state[noise + 1]
        state[noise + 2] += noise_memory * (0.5 * step * step - state[noise + 2])
    state[noise] = 1.0
    state[noise + 1] = gyro_free
    state[L.HUB_RESIDUAL + axle] += smoothing * (raw - state[L.HUB_RESIDUAL + axle])
    state[L.HUB_RESIDUAL2 + axle] += smoothing * (state[L.HUB_RESIDUAL + axle]
                                                  - state[L.HUB_RESIDUAL2 + axle])
    state[L.HUB_PARTNER_DIFF + axle] += smoothing * (
        inputs[_IN_FY + 2 * axle] - inputs[_IN_FY + 2 * axle + 1] - state[L.HUB_PARTNER_DIFF + axle])


@njit(cache=True)
def _reset_residual(state, axle):
    """Restarts the axle's residual, partner difference and noise measurement (while it is not balanced)."""
    state[L.HUB_RAW_NOISE + 3 * axle] = 0.0
    state[L.HUB_RESIDUAL + axle] = 0.0
    state[L.HUB_RESIDUAL2 + axle] = 0.0
    state[L.HUB_PARTNER_DIFF + axle] = 0.0


@njit(cache=True)
def _axle_fails(params, state, axle, dt, rate, kappa, lag, lag_std, floor):
    """Whether a balanced axle fails its force balance, or in straight driving its partner difference.

    rate [N/s] of the axle's hub sum, kappa [-] the common gain, lag [s] and lag_std [s] the learned sampling
    skew, floor [N] the balance's noise floor (_learned_gain_and_lag).
    """
    tau = params[P.HUB_CHECK_TIME_CONSTANT]
    force_tolerance = params[P.HUB_CHECK_FORCE_TOLERANCE]
    relative_tolerance = params[P.HUB_CHECK_RELATIVE_TOLERANCE]
    left = 2 * axle
    right = left + 1
    hub_sum = state[L.HUB_FORCE2 + left] + state[L.HUB_FORCE2 + right]
    without_common = state[L.HUB_RESIDUAL2 + axle] - kappa * hub_sum
    residual = without_common - lag * rate
    balance_force = hub_sum - residual  # the inversion's
    # straight: the axle's force is small and stays so over the partner difference's memory (as the force
    # of a lane change's axle sweeps through zero the tires still differ by their load transfer)
    straight = abs(balance_force) + 2.0 * tau * abs(rate) <= force_tolerance
    implied = min(abs((1.0 - kappa) * state[L.HUB_FORCE2 + left] - residual),
                  abs((1.0 - kappa) * state[L.HUB_FORCE2 + right] - residual))
    skew = max(SKEW_UNCERTAINTY * dt, 3.0 * lag_std) * rate  # what the learned lag may have missed
    threshold = max(math.hypot(floor, skew),
                    min(force_tolerance, relative_tolerance * implied))
    partner_difference = abs(state[L.HUB_PARTNER_DIFF + axle])
    # The balance sees only the axle sum: a residual r is explained as well by an offset r on either tire
    # as by a gain F_w / (F_w - r) on either, so it flags both. Nor can the partner comparison pick one:
    # load-sensitive tires at the same slip do not share F_y / F_z (the lightly loaded inner tire's is
    # up to 47 % higher at a_y 6 m/s^2 on the default car), so F_y / F_z differs far beyond 10 % when healthy.
    return abs(residual) > threshold or (straight and partner_difference > force_tolerance)


@njit(cache=True)
def _flag_axle_tires(params, inputs, state, axle, dt, balanced, axle_fails):
    """Flags the axle's tires that are silent, stuck or on a failing axle, and clears a flag after
    P.HUB_CHECK_HOLD [s] of balanced passes; returns the axle's bits of the fault mask."""
    stuck_time = params[P.HUB_CHECK_STUCK]
    left = 2 * axle
    right = left + 1
    mask = 0
    for side in range(2):
        w = left + side
        partner = right - side
        live = inputs[_IN_TIRE_OK + w] > 0.5
        silent = not live and state[L.HUB_EVER_VALID + w] > 0.5
        stuck = (live and state[L.HUB_UNCHANGED_TIME + w] >= stuck_time
                 and inputs[_IN_TIRE_OK + partner] > 0.5 and state[L.HUB_UNCHANGED_TIME + partner] < stuck_time)
        if silent or stuck or axle_fails:
            state[L.HUB_FLAGGED + w] = 1.0
            state[L.HUB_PASS_TIME + w] = 0.0
        elif balanced:
            state[L.HUB_PASS_TIME + w] += dt
            if state[L.HUB_PASS_TIME + w] >= params[P.HUB_CHECK_HOLD]:
                state[L.HUB_FLAGGED + w] = 0.0
        if state[L.HUB_FLAGGED + w] > 0.5:
            mask |= 1 << w
    return mask


@njit(cache=True)
def hub_check(params, inputs, state, outputs):
    """One cycle of the hub fault check (outputs VX, STEER_ANGLE, FX_*, YAW_MOMENT already filled)."""
    nominal_dt = params[P.DT]
    dt = min(max(inputs[IN.DT], 0.1 * nominal_dt), 10.0 * nominal_dt)
    tau = params[P.HUB_CHECK_TIME_CONSTANT]
    smoothing = min(dt / tau, 1.0)  # gain of each first-order stage
    noise_memory = min(dt / NOISE_WINDOW, 1.0)
    learn_memory = min(dt / LEARN_WINDOW, 1.0)
    # the two-stage residual's samples are correlated over ~2 tau: one sample carries dt / (2 tau) of the
    # information a white one would
    correlation = 2.0 * tau / dt

    balance_possible, yaw_accel = _yaw_acceleration(inputs, state, dt, noise_memory)
    front_unstuck, rear_unstuck = _update_unchanged_times(params, inputs, state, dt)

    # --- both stages of each axle's residual and of each tire's force; the force rates [N/s]. Restart the
    # residual as the balance comes back or a stuck tire moves again: the memories of the frozen value, or of
    # a time without balance, would judge the new data
    front_balanced = _axle_live(inputs, 0) and balance_possible and not front_unstuck
    rear_balanced = _axle_live(inputs, 1) and balance_possible and not rear_unstuck
    front_rate = _low_pass_hub_forces(inputs, state, 0, dt, smoothing)
    rear_rate = _low_pass_hub_forces(inputs, state, 1, dt, smoothing)
    cos_delta = math.cos(outputs[OUT.STEER_ANGLE])
    for axle in range(2):
        axle_balanced = front_balanced if axle == 0 else rear_balanced
        if axle_balanced:
            raw = _axle_balance_residual(params, inputs, outputs, axle, yaw_accel)
            # the residual without its gyro term: white sensor noise only, measured from first differences
            gyro_free = raw + (params[P.YAW_INERTIA] * yaw_accel / (params[P.LF] + params[P.LR])
                               * (1.0 / cos_delta if axle == 0 else -1.0))
            _low_pass_residual(inputs, state, axle, raw, gyro_free, smoothing, noise_memory)
        else:
            _reset_residual(state, axle)

    # --- per axle, the weighted least squares of the residual on [hub sum, its rate]: the axle's apparent gain
    # and sampling skew, learned while every hub is live and no tire is flagged
    white_gain, difference_gain = _two_stage_gains(smoothing)
    learning = front_balanced and rear_balanced and _all_hubs_healthy(inputs, state)
    front_gain, front_variance, front_lag, front_lag_std, front_floor = _learned_gain_and_lag(
        params, state, 0, dt, front_rate, learning, learn_memory, correlation, white_gain, difference_gain)
    rear_gain, rear_variance, rear_lag, rear_lag_std, rear_floor = _learned_gain_and_lag(
        params, state, 1, dt, rear_rate, learning, learn_memory, correlation, white_gain, difference_gain)
    kappa = _common_gain(front_gain, front_variance, rear_gain, rear_variance,
                         params[P.HUB_CHECK_RELATIVE_TOLERANCE])

    front_fails = front_balanced and _axle_fails(params, state, 0, dt, front_rate, kappa, front_lag,
                                                 front_lag_std, front_floor)
    mask = _flag_axle_tires(params, inputs, state, 0, dt, front_balanced, front_fails)
    rear_fails = rear_balanced and _axle_fails(params, state, 1, dt, rear_rate, kappa, rear_lag,
                                               rear_lag_std, rear_floor)
    mask |= _flag_axle_tires(params, inputs, state, 1, dt, rear_balanced, rear_fails)
    outputs[OUT.HUB_FAULTS] = float(mask)
