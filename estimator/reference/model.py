"""The continuous-time observer model (31), corrected, in plain Python: the reference the discretised kernel
(estimator.kernels.model, whose transition integrates it) is checked against."""
import math

from estimator.kernels.slots import P


def lateral_derivatives(params, model_inputs, x, out):
    """Continuous-time (31), corrected, into out[6]; x = [beta, gamma, F_f, F_r, C_f, C_r] (27).

    tau_f = tau_r = sigma_y / v_x (relaxation length, ERRATA "missing parameters").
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
    out[0] = -x[1] + x[2] * cos_steer / (mass * speed) + x[3] / (mass * speed)
    # f2 corrected: - l_r x4 / I_z (printed - l_f x4 / I_z)
    out[1] = (lf * x[2] * cos_steer - lr * x[3]
              + 0.5 * track * (model_inputs[5] - model_inputs[4]
                               + (model_inputs[3] - model_inputs[2]) * cos_steer)) / yaw_inertia
    # f3 corrected: + 2 x5 u1 / tau_f (printed + 2 x3 u1 / tau_f)
    out[2] = (-2.0 * x[0] * front_stiffness - 2.0 * lf * x[1] * front_stiffness / speed - x[2]
              + 2.0 * front_stiffness * steer) / tau
    # f4 corrected: + 2 l_r x2 x6 / (v_x tau_r) (printed l_f); also (24) rear uses C_r, not C_f
    out[3] = (-2.0 * x[0] * rear_stiffness + 2.0 * lr * x[1] * rear_stiffness / speed - x[3]) / tau
    out[4] = 0.0  # (30)
    out[5] = 0.0
