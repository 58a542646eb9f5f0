"""Vehicle equations of the seed paper (eq. numbers in comments) and the DD1 model kernels.

Linear tire / single-track relations (6), (7), (9)-(14) and the paper's 6-state lateral observer model
(31)/(32) with inputs (29), every misprint of ERRATA fixed where it is marked "corrected".

The DD1 filter (dd1.py) is generic over the model through three kernels that dispatch on an integer
model id: ``transition`` (x_k -> x_{k+1}), ``measurement`` (x -> y) and ``constrain`` (clamp a state
into its physical range). Model ids:

* VEHICLE_MODEL: (31)/(32). ``model_params`` is the kernels' params array (slots.P);
  ``model_inputs`` = [v_x m/s, delta_f rad, F_fl^x, F_fr^x, F_rl^x, F_rr^x N], i.e. (29) plus v_x
  (the outputs slice OUT.VX : OUT.FX_RR + 1).
* LINEAR_MODEL: x_{k+1} = F x_k + u, y = H x. ``model_params`` = [F row-major (n*n), H row-major (m*n)],
  ``model_inputs`` = u (n). Used to check DD1 against the Kalman filter.
"""
import math

from numba import njit

from estimator.kernels.slots import P

VEHICLE_MODEL = 0
LINEAR_MODEL = 1

# Longest integration sub-step of (31) [s]; the loop period is split into equal sub-steps no longer than this.
MAX_SUBSTEP = 0.01


# ---------------------------------------------------------------- linear tire / single-track relations
@njit(cache=True)
def front_axle_force(front_stiffness, beta, yaw_rate, steer, speed, lf):
    """(6) front axle lateral force [N]: F_f = -2 C_f (beta + gamma l_f / v_x - delta_f)."""
    return -2.0 * front_stiffness * (beta + yaw_rate * lf / speed - steer)


@njit(cache=True)
def rear_axle_force(rear_stiffness, beta, yaw_rate, speed, lr):
    """(7) rear axle lateral force [N]: F_r = -2 C_r (beta - gamma l_r / v_x)."""
    return -2.0 * rear_stiffness * (beta - yaw_rate * lr / speed)


@njit(cache=True)
def front_wheel_forces(front_stiffness, beta, yaw_rate, steer, speed, lf, track):
    """(10), (11) per-wheel front lateral forces [N] (F_fl, F_fr), each wheel at its own speed.

    The left wheel (y > 0) is the inner one for gamma > 0, its longitudinal speed v_x - d gamma/2.
    """
    lateral_speed = speed * beta + lf * yaw_rate
    left = -front_stiffness * (lateral_speed / (speed - 0.5 * track * yaw_rate) - steer)
    right = -front_stiffness * (lateral_speed / (speed + 0.5 * track * yaw_rate) - steer)
    return left, right


@njit(cache=True)
def static_axle_loads(params):
    """The axle loads at rest [N]: m g l_r / l (front), m g l_f / l (rear)."""
    mass = params[P.MASS]
    wheelbase = params[P.LF] + params[P.LR]
    return mass * params[P.GRAVITY] * params[P.LR] / wheelbase, mass * params[P.GRAVITY] * params[P.LF] / wheelbase


@njit(cache=True)
def longitudinal_load_transfer(params, long_accel):
    """m a_x h / l [N]: the load the longitudinal acceleration [m/s^2] moves off the front axle onto the rear."""
    return params[P.MASS] * long_accel * params[P.CG_HEIGHT] / (params[P.LF] + params[P.LR])


@njit(cache=True)
def rigid_body_tire_forces(params, wheel, lat_accel, long_accel):
    """(F_y, F_z) [N] of one tire (0 FL, 1 FR, 2 RL, 3 RR) from the car's planar accelerations [m/s^2], for a tire
    without hub data: the static load, plus the longitudinal transfer m a_x h / l (half per tire) and the lateral
    transfer m a_y h / d shared as the static loads are (as the robust filter's hub-free axle loads); F_y the same
    share of m a_y as F_z is of m g (every tire at the car's lateral utilisation a_y / g). A tire the transfer
    lifts has no load (and so, by (25), no F_x)."""
    front = wheel < 2
    static_front, static_rear = static_axle_loads(params)
    transfer = longitudinal_load_transfer(params, long_accel)
    axle = static_front - transfer if front else static_rear + transfer
    share = (params[P.LR] if front else params[P.LF]) / (params[P.LF] + params[P.LR])  # of the static weight
    lateral = params[P.MASS] * lat_accel * params[P.CG_HEIGHT] / params[P.TRACK] * share  # a_y > 0 loads the right
    load = max(0.5 * axle + (lateral if wheel % 2 == 1 else -lateral), 0.0)
    return lat_accel * load / params[P.GRAVITY], load


@njit(cache=True)
def yaw_moment(fx_fl, fx_fr, fx_rl, fx_rr, steer, track):
    """(3) yaw moment of the longitudinal forces [N m]: d/2 (F_rr - F_rl) + d/2 (F_fr - F_fl) cos delta_f."""
    return 0.5 * track * (fx_rr - fx_rl) + 0.5 * track * (fx_fr - fx_fl) * math.cos(steer)


# ---------------------------------------------------------------- the 6-state observer model (31)/(32)
@njit(cache=True)
def _vehicle_transition(params, model_inputs, dt, x, out):
    """(31) discretised over dt (corrects (33), which applies the continuous f as a map).

    Sub-steps of at most MAX_SUBSTEP. In each, beta and gamma take an Euler step of f1, f2, and the lagged
    forces F_f, F_r take the exact step of the first-order lag (23)/(24) towards their linear-tire value
    (6)/(7) with beta, gamma held: F <- F_ss + (F - F_ss) exp(-h/tau), stable for any tau = sigma_y/v_x.
    """
    speed = max(model_inputs[0], params[P.MIN_SPEED])
    steer = model_inputs[1]
    mass = params[P.MASS]
    lf = params[P.LF]
    lr = params[P.LR]
    yaw_inertia = params[P.YAW_INERTIA]
    track = params[P.TRACK]
    tau = params[P.RELAXATION_LENGTH] / speed
    front_stiffness = max(x[4], 0.0)  # stiffness sigma points never negative
    rear_stiffness = max(x[5], 0.0)
    cos_steer = math.cos(steer)
    differential = 0.5 * track * (model_inputs[5] - model_inputs[4]
                                  + (model_inputs[3] - model_inputs[2]) * cos_steer)
    n_sub = max(1, int(math.ceil(dt / MAX_SUBSTEP - 1e-9)))
    h = dt / n_sub
    decay = math.exp(-h / tau)
    beta = x[0]
    yaw_rate = x[1]
    front_force = x[2]
    rear_force = x[3]
    for _ in range(n_sub):
        beta_rate = -yaw_rate + front_force * cos_steer / (mass * speed) + rear_force / (mass * speed)  # f1
        # f2 corrected: - l_r x4 / I_z (printed - l_f x4 / I_z)
        yaw_accel = (lf * front_force * cos_steer - lr * rear_force + differential) / yaw_inertia
        # f3 corrected: + 2 x5 u1 / tau_f (printed + 2 x3 u1 / tau_f)
        front_target = 2.0 * front_stiffness * (steer - beta - lf * yaw_rate / speed)  # (6)
        # f4 corrected: + 2 l_r x2 x6 / (v_x tau_r) (printed l_f), and (24) rear uses C_r (printed C_f)
        rear_target = 2.0 * rear_stiffness * (lr * yaw_rate / speed - beta)  # (7)
        front_force = front_target + (front_force - front_target) * decay
        rear_force = rear_target + (rear_force - rear_target) * decay
        beta += h * beta_rate
        yaw_rate += h * yaw_accel
    out[0] = beta
    out[1] = yaw_rate
    out[2] = front_force
    out[3] = rear_force
    out[4] = x[4]  # (30): random walk
    out[5] = x[5]


@njit(cache=True)
def transition(model, model_params, model_inputs, dt, x, out):
    """x_{k+1} into out (same length as x) for model id ``model``."""
    n = x.shape[0]
    if model == VEHICLE_MODEL:
        _vehicle_transition(model_params, model_inputs, dt, x, out)
    else:
        for i in range(n):
            acc = model_inputs[i]
            for j in range(n):
                acc += model_params[i * n + j] * x[j]
            out[i] = acc


@njit(cache=True)
def measurement(model, model_params, x, out):
    """y = g(x) into out (length m) for model id ``model``."""
    if model == VEHICLE_MODEL:
        # (32): y = [x2, x3, x4, x5, x6] = [gamma, F_f, F_r, C_f, C_r]
        for i in range(out.shape[0]):
            out[i] = x[i + 1]
    else:
        n = x.shape[0]
        base = n * n
        for i in range(out.shape[0]):
            acc = 0.0
            for j in range(n):
                acc += model_params[base + i * n + j] * x[j]
            out[i] = acc


@njit(cache=True)
def within_stiffness_clamps(params, stiffness):
    """The cornering stiffness [N/rad] within the configured physical bounds [STIFFNESS_MIN, STIFFNESS_MAX]."""
    return min(max(stiffness, params[P.STIFFNESS_MIN]), params[P.STIFFNESS_MAX])


@njit(cache=True)
def constrain(model, model_params, x):
    """Clamp an estimate into its physical range: C_f, C_r in [STIFFNESS_MIN, STIFFNESS_MAX]."""
    if model == VEHICLE_MODEL:
        x[4] = within_stiffness_clamps(model_params, x[4])
        x[5] = within_stiffness_clamps(model_params, x[5])
