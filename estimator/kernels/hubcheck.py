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
  gives each axle's lateral force; the residual r = (hub sum - inversion), low-passed, flags the axle when
  |r| > max(noise, min(force tolerance, relative tolerance x min_w |F_w - r|)): F_w - r is the force tire w
  would carry were its partner exact, so a gain error beyond the relative tolerance on either tire, and
  an offset beyond the force tolerance at any load, both cross it; residuals below the noise floor are
  the balance's own error (IMU noise, the differentiated gyro, mass and inertia);
* partner difference in straight driving, for that axle: while the balance gives the axle less than the
  force tolerance, the tires carry almost no lateral force and no load transfer, so a low-passed
  |F_l - F_r| beyond the force tolerance is an offset. (The axle's force, not a_y, tells straight: as a_y
  crosses zero in a lane change the rear axle still carries the yaw moment, 1.8 kN, split 40/60 by load.)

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
NOISE_WINDOW = 2.0  # [s] time constant of the residual's first-difference noise estimate
BALANCE_NOISE_SIGMAS = 3.0  # [-] a residual within this many stds of the sensors' noise is the balance's own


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
def _balance_noise(params, dt):
    """BALANCE_NOISE_SIGMAS x the std [N] of an axle's low-passed balance residual from the sensors' own noise.

    The gyro's first difference has std sqrt(2) sigma_gyro / dt; a first-order low-pass of time constant tau
    keeps dt / (2 tau) of a white variance, so gamma' carries sigma_gyro / sqrt(dt tau) and a_y carries
    sigma_ay sqrt(dt / (2 tau)); through the inversion they weigh I_z / L and m l / L on the larger axle.
    """
    tau = params[P.HUB_CHECK_TIME_CONSTANT]
    wheelbase = params[P.LF] + params[P.LR]
    yaw_accel_std = params[P.DD1_R_YAW_RATE] / math.sqrt(dt * tau)
    lat_accel_std = params[P.ROBUST_R_LAT_ACCEL] * math.sqrt(dt / (2.0 * tau))
    lever = max(params[P.LF], params[P.LR])
    std = math.hypot(params[P.YAW_INERTIA] * yaw_accel_std, params[P.MASS] * lever * lat_accel_std) / wheelbase
    return BALANCE_NOISE_SIGMAS * std


@njit(cache=True)
def hub_check(params, inputs, state, outputs):
    """One cycle of the hub fault check (outputs VX, STEER_ANGLE, FX_*, YAW_MOMENT already filled)."""
    nominal_dt = params[P.DT]
    dt = min(max(inputs[IN.DT], 0.1 * nominal_dt), 10.0 * nominal_dt)
    smoothing = min(dt / params[P.HUB_CHECK_TIME_CONSTANT], 1.0)  # first-order low-pass gain
    stuck_time = params[P.HUB_CHECK_STUCK]
    force_tolerance = params[P.HUB_CHECK_FORCE_TOLERANCE]

    # gamma' from the gyro's first difference (its noise is low-passed with the residual below)
    gyro = inputs[IN.YAW_RATE]
    reference_ok = inputs[IN.IMU_OK] > 0.5 and inputs[IN.STEERING_OK] > 0.5
    balance_possible = reference_ok and state[L.HUB_HAVE_PREV_GYRO] > 0.5
    yaw_accel = (gyro - state[L.HUB_PREV_GYRO]) / dt if balance_possible else 0.0
    state[L.HUB_PREV_GYRO] = gyro
    state[L.HUB_HAVE_PREV_GYRO] = 1.0 if reference_ok else 0.0

    for w in range(L.N_WHEELS):
        force = inputs[_IN_FY + w]
        if inputs[_IN_TIRE_OK + w] > 0.5:
            if state[L.HUB_EVER_VALID + w] > 0.5 and force == state[L.HUB_PREV_FY + w]:
                state[L.HUB_UNCHANGED_TIME + w] += dt
            else:
                state[L.HUB_UNCHANGED_TIME + w] = 0.0
            state[L.HUB_EVER_VALID + w] = 1.0
            state[L.HUB_PREV_FY + w] = force
            state[L.HUB_FORCE + w] += smoothing * (force - state[L.HUB_FORCE + w])
        else:
            state[L.HUB_UNCHANGED_TIME + w] = 0.0

    noise_floor = max(params[P.HUB_CHECK_BALANCE_NOISE], _balance_noise(params, dt))
    # near the friction limit the inversion's own errors (load-transfer and roll lags, frame timing) grow past
    # the tolerances: the balance is judged only below the utilisation where the filter down-weights forces
    within_linear_range = abs(inputs[IN.LAT_ACCEL]) <= params[P.ROBUST_FRICTION_UTILISATION] * \
        params[P.FRICTION_COEFFICIENT] * params[P.GRAVITY]
    mask = 0
    for axle in range(2):
        left = 2 * axle
        right = left + 1
        axle_live = inputs[_IN_TIRE_OK + left] > 0.5 and inputs[_IN_TIRE_OK + right] > 0.5
        balanced = axle_live and balance_possible and within_linear_range
        noise = L.HUB_RAW_NOISE + 3 * axle
        if balanced:
            raw = _axle_balance_residual(params, inputs, outputs, axle, yaw_accel)
            if state[noise] > 0.5:  # the residual's own noise, from its first differences (as the robust filter)
                step = raw - state[noise + 1]
                state[noise + 2] += min(dt / NOISE_WINDOW, 1.0) * (0.5 * step * step - state[noise + 2])
            state[noise] = 1.0
            state[noise + 1] = raw
            state[L.HUB_RESIDUAL + axle] += smoothing * (raw - state[L.HUB_RESIDUAL + axle])
            state[L.HUB_PARTNER_DIFF + axle] += smoothing * (
                inputs[_IN_FY + left] - inputs[_IN_FY + right] - state[L.HUB_PARTNER_DIFF + axle])
        else:  # restart from zero when the balance can be formed again (stale memories would judge new data)
            state[noise] = 0.0
            state[L.HUB_RESIDUAL + axle] = 0.0
            state[L.HUB_PARTNER_DIFF + axle] = 0.0
        residual = state[L.HUB_RESIDUAL + axle]
        balance_force = state[L.HUB_FORCE + left] + state[L.HUB_FORCE + right] - residual  # the inversion's
        straight = abs(balance_force) <= force_tolerance
        implied = min(abs(state[L.HUB_FORCE + left] - residual), abs(state[L.HUB_FORCE + right] - residual))
        # the measured noise of this axle's residual after the low-pass (a white variance keeps dt / (2 tau))
        measured_floor = BALANCE_NOISE_SIGMAS * math.sqrt(state[noise + 2] * dt / (2.0 * params[P.HUB_CHECK_TIME_CONSTANT]))
        threshold = max(noise_floor, measured_floor,
                        min(force_tolerance, params[P.HUB_CHECK_RELATIVE_TOLERANCE] * implied))
        # The balance sees only the axle sum: a residual r is explained as well by an offset r on either tire
        # as by a gain F_w / (F_w - r) on either, so it flags both. Nor can the partner comparison pick one:
        # load-sensitive tires at the same slip do not share F_y / F_z (the lightly loaded inner tire's is
        # up to 47 % higher at a_y 6 m/s^2 on the default car), so F_y / F_z differs far beyond 10 % when healthy.
        axle_fails = balanced and (abs(residual) > threshold
                                   or (straight and abs(state[L.HUB_PARTNER_DIFF + axle]) > force_tolerance))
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
    outputs[OUT.HUB_FAULTS] = float(mask)
