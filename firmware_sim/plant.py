"""Nonlinear two-track plant with four in-wheel motors (the ground truth), numba kernels.

Bodies and axes: ISO (x forward, y left, z up, yaw anticlockwise positive), SI units, wheels ordered
FL, FR, RL, RR. States (slots :class:`X`): body velocities v_x, v_y, yaw rate; wheel spin speeds
(I_w omega_dot = T - r Fx); relaxed slip angles (first-order lateral relaxation, rate |v_x,wheel| / sigma_y);
lagged longitudinal and front/rear lateral load transfer; pose (X, Y, heading) and travelled distance; the
sprung mass' roll angle and rate (1-DOF, when [chassis] roll_dynamics is on). Road bank and grade by distance:
gravity acts on the kinematics, the accelerometer reads the specific force (see :func:`derivatives`).
Fixed-step RK4 with inputs held over the step; a discrete PI speed controller distributes drive torque to
the four motors, optionally with a yaw moment from a left/right torque difference (paper eq (3)).
"""
from __future__ import annotations

import math
from enum import IntEnum, unique

import numpy as np
from numba import njit

from .tires import cornering_stiffness, peak_friction, tire_forces
from .vehicle import GRAVITY, VP


@unique
class X(IntEnum):
    """Plant state slots."""

    VX = 0  # body longitudinal velocity [m/s]
    VY = 1  # body lateral velocity [m/s]
    YAW_RATE = 2  # [rad/s]
    OMEGA_FL = 3  # wheel spin speed [rad/s] (FL, FR, RL, RR in 3..6)
    ALPHA_FL = 7  # relaxed slip angle [rad] (FL..RR in 7..10)
    LOAD_LONG = 11  # longitudinal load transfer, front -> rear, whole car [N]
    LOAD_LAT_F = 12  # front-axle lateral load transfer, left -> right [N]
    LOAD_LAT_R = 13  # rear-axle lateral load transfer, left -> right [N]
    POS_X = 14  # [m]
    POS_Y = 15  # [m]
    HEADING = 16  # [rad]
    DISTANCE = 17  # travelled distance [m]
    ROLL = 18  # roll angle phi of the sprung mass relative to the road plane [rad], > 0 right side down
    ROLL_RATE = 19  # [rad/s]


N_X = 20


@unique
class S(IntEnum):
    """Sensor-source channels recorded at every plant step (true values, before any sensor model)."""

    TORQUE_FL = 0  # motor torque [N m] (FL..RR in 0..3)
    OMEGA_FL = 4  # wheel speed [rad/s] (4..7)
    FY_FL = 8  # tire-frame lateral force [N] (8..11)
    FZ_FL = 12  # vertical load [N] (12..15)
    STEER = 16  # road-wheel angle [rad]
    YAW_RATE = 17  # what a z-gyro on the sprung mass sees: gamma cos(phi) [rad/s]
    AY = 18  # what a y-accelerometer on the sprung mass sees (specific force, tilted by roll) [m/s^2]
    AX = 19  # longitudinal specific force at the CG (no pitch model) [m/s^2]


N_S = 20


@unique
class TR(IntEnum):
    """Truth columns (recorded every ``truth_every`` steps). Per-wheel blocks hold FL, FR, RL, RR."""

    T = 0  # [s]
    VX = 1  # [m/s]
    VY = 2  # [m/s]
    YAW_RATE = 3  # [rad/s]
    BETA = 4  # sideslip atan(v_y / v_x) [rad]
    AY = 5  # lateral specific force in the road plane, sum F_y / m [m/s^2] (= kinematic on a level road)
    AX = 6  # longitudinal specific force in the road plane [m/s^2]
    STEER = 7  # road-wheel angle [rad]
    CF = 8  # mean front cornering stiffness per tire [N/rad]
    CR = 9  # mean rear cornering stiffness per tire [N/rad]
    YAW_MOMENT = 10  # commanded direct yaw moment [N m]
    POS_X = 11  # [m]
    POS_Y = 12  # [m]
    HEADING = 13  # [rad]
    MU_FL = 14  # peak friction under each wheel [-] (14..17)
    FX_FL = 18  # tire-frame longitudinal force [N] (18..21)
    FY_FL = 22  # tire-frame lateral force [N] (22..25)
    FZ_FL = 26  # vertical load [N] (26..29)
    ALPHA_FL = 30  # kinematic slip angle [rad] (30..33)
    KAPPA_FL = 34  # slip ratio [-] (34..37)
    OMEGA_FL = 38  # wheel speed [rad/s] (38..41)
    TORQUE_FL = 42  # motor torque [N m] (42..45)
    ROLL = 46  # roll angle of the sprung mass relative to the road [rad], > 0 right side down
    ROLL_RATE = 47  # [rad/s]
    BANK = 48  # road bank [rad], > 0 left side low: gravity pulls toward +y with g sin(bank)
    GRADE = 49  # road grade [rad], > 0 uphill: gravity pulls toward -x with g sin(grade)
    AY_IMU = 50  # the IMU's true a_y (sprung mass, tilted by roll) before noise/offset [m/s^2]
    AY_KIN = 51  # kinematic lateral acceleration dv_y/dt + gamma v_x = AY + g_y [m/s^2]
    AX_KIN = 52  # kinematic longitudinal acceleration dv_x/dt - gamma v_y = AX + g_x [m/s^2]


N_TR = 53


@njit(cache=True)
def _wheel_geometry(vp, xw, yw):
    lf, lr, half = vp[VP.LF], vp[VP.LR], 0.5 * vp[VP.TRACK]
    xw[0] = lf
    xw[1] = lf
    xw[2] = -lr
    xw[3] = -lr
    yw[0] = half
    yw[1] = -half
    yw[2] = half
    yw[3] = -half


@njit(cache=True)
def roll_arm(vp):
    """(sprung mass [kg], height e of its CG above the roll axis [m], IMU height above the roll axis [m]).
    The unsprung mass sits at the wheel centres, so the sprung CG is at (m h - m_u r) / m_s; the IMU is on
    the sprung mass at the car's CG height."""
    share = vp[VP.SPRUNG_SHARE]
    h_s = (vp[VP.CG_HEIGHT] - (1.0 - share) * vp[VP.WHEEL_RADIUS]) / share
    return vp[VP.MASS] * share, h_s - vp[VP.ROLL_AXIS_HEIGHT], vp[VP.CG_HEIGHT] - vp[VP.ROLL_AXIS_HEIGHT]


@njit(cache=True)
def wheel_loads(vp, x, fz, gn):
    """Vertical load per wheel [N]: the static split of m g_n (g_n = g cos(bank) cos(grade), the gravity
    normal to the road), the lagged load-transfer states and, with roll dynamics, the elastic lateral
    transfer through the suspension (K_phi phi + C_phi phi'), split by roll_stiffness_front_share."""
    m, lf, lr = vp[VP.MASS], vp[VP.LF], vp[VP.LR]
    wheelbase = lf + lr
    front = m * gn * lr / wheelbase * 0.5 - 0.5 * x[X.LOAD_LONG]
    rear = m * gn * lf / wheelbase * 0.5 + 0.5 * x[X.LOAD_LONG]
    lat_f = x[X.LOAD_LAT_F]
    lat_r = x[X.LOAD_LAT_R]
    if vp[VP.ROLL_ON] > 0.5:
        elastic = (vp[VP.ROLL_STIFFNESS] * x[X.ROLL] + vp[VP.ROLL_DAMPING] * x[X.ROLL_RATE]) / vp[VP.TRACK]
        lat_f += vp[VP.ROLL_SHARE_FRONT] * elastic
        lat_r += (1.0 - vp[VP.ROLL_SHARE_FRONT]) * elastic
    fz[0] = max(front - lat_f, 0.0)
    fz[1] = max(front + lat_f, 0.0)
    fz[2] = max(rear - lat_r, 0.0)
    fz[3] = max(rear + lat_r, 0.0)


@njit(cache=True)
def resistance_force(vp, vx):
    """Aero drag plus rolling resistance on the body [N], opposing v_x."""
    aero = 0.5 * vp[VP.AIR_DENSITY] * vp[VP.DRAG_AREA] * vx * abs(vx)
    rolling = vp[VP.ROLL_RES] * vp[VP.MASS] * GRAVITY * math.tanh(vx / 0.5)
    return aero + rolling


@njit(cache=True)
def _wheel_forces(vp, x, steer, torque, mu_w, k_w, dx, fx, fy, fz, alpha_kin, kappa, xw, yw):
    """Per wheel: the kinematic slip angle alpha_kin [rad] and slip ratio kappa [-], the tire forces fx, fy [N]
    (wheel frame) and the derivatives of the relaxed slip angle and the spin speed; returns the forces'
    sum on the body (F_x, F_y [N], M_z [N m])."""
    radius = vp[VP.WHEEL_RADIUS]
    vx, vy, r = x[X.VX], x[X.VY], x[X.YAW_RATE]
    sum_fx = 0.0
    sum_fy = 0.0
    sum_mz = 0.0
    for w in range(4):
        delta = steer if w < 2 else 0.0
        c, s = math.cos(delta), math.sin(delta)
        vwx = vx - r * yw[w]
        vwy = vy + r * xw[w]
        v_long = vwx * c + vwy * s
        v_lat = -vwx * s + vwy * c
        v_ref = max(abs(v_long), 1.0)
        alpha_kin[w] = -math.atan(v_lat / v_ref)
        kappa[w] = (x[X.OMEGA_FL + w] * radius - v_long) / v_ref
        # first-order lateral relaxation: sigma_y d(alpha)/dt = |v| (alpha_kinematic - alpha)
        dx[X.ALPHA_FL + w] = v_ref / vp[VP.RELAX_LENGTH] * (alpha_kin[w] - x[X.ALPHA_FL + w])
        f_long, f_lat = tire_forces(vp, x[X.ALPHA_FL + w], kappa[w], fz[w], mu_w[w], k_w[w])
        fx[w] = f_long
        fy[w] = f_lat
        fbx = f_long * c - f_lat * s
        fby = f_long * s + f_lat * c
        sum_fx += fbx
        sum_fy += fby
        sum_mz += xw[w] * fby - yw[w] * fbx
        dx[X.OMEGA_FL + w] = (torque[w] - radius * f_long) / vp[VP.WHEEL_INERTIA]  # I_w w' = T - r Fx
    return sum_fx, sum_fy, sum_mz


@njit(cache=True)
def _load_and_roll_rates(vp, x, ax, ay, gn, dx):
    """dx/dt of the lagged load transfers and of the roll angle and rate, driven by the specific forces
    a_x, a_y [m/s^2] (g_n [m/s^2]: the gravity normal to the road)."""
    m = vp[VP.MASS]
    tau = vp[VP.LOAD_TAU]
    h = vp[VP.CG_HEIGHT]
    share = vp[VP.ROLL_SHARE_FRONT]
    # lateral load-transfer moment not carried by the suspension springs: all of m a_y h for a rigid body;
    # with roll, m a_y h - m_s e a_y (the roll-centre and unsprung share), the rest through K_phi phi
    lat_moment = m * ay * h
    if vp[VP.ROLL_ON] > 0.5:
        m_s, arm, _ = roll_arm(vp)
        lat_moment -= m_s * arm * ay
        phi = x[X.ROLL]
        # I_x phi'' = m_s e (a_y cos(phi) + g_n sin(phi)) - K_phi phi - C_phi phi'
        drive = m_s * arm * (ay * math.cos(phi) + gn * math.sin(phi))
        dx[X.ROLL] = x[X.ROLL_RATE]
        dx[X.ROLL_RATE] = (drive - vp[VP.ROLL_STIFFNESS] * phi - vp[VP.ROLL_DAMPING] * x[X.ROLL_RATE]) \
            / vp[VP.ROLL_INERTIA]
    else:
        dx[X.ROLL] = 0.0
        dx[X.ROLL_RATE] = 0.0
    dx[X.LOAD_LONG] = (m * ax * h / (vp[VP.LF] + vp[VP.LR]) - x[X.LOAD_LONG]) / tau
    dx[X.LOAD_LAT_F] = (share * lat_moment / vp[VP.TRACK] - x[X.LOAD_LAT_F]) / tau
    dx[X.LOAD_LAT_R] = ((1.0 - share) * lat_moment / vp[VP.TRACK] - x[X.LOAD_LAT_R]) / tau


@njit(cache=True)
def _pose_rates(x, dx):
    """dx/dt of the pose (X, Y [m], heading [rad]) and the travelled distance [m]."""
    vx, vy = x[X.VX], x[X.VY]
    psi = x[X.HEADING]
    dx[X.POS_X] = vx * math.cos(psi) - vy * math.sin(psi)
    dx[X.POS_Y] = vx * math.sin(psi) + vy * math.cos(psi)
    dx[X.HEADING] = x[X.YAW_RATE]
    dx[X.DISTANCE] = math.sqrt(vx * vx + vy * vy)


@njit(cache=True)
def derivatives(vp, x, steer, torque, mu_w, k_w, dx, fx, fy, fz, alpha_kin, kappa, xw, yw, gx, gy, gn):
    """dx/dt of the two-track model; fills per-wheel force/slip arrays; returns the specific forces
    (a_x, a_y) at the CG in the road plane (what a level accelerometer on the car reads: forces / m).

    Road frame: x along the car's heading in the road plane, z normal to it. Gravity there is
    (g_x, g_y, -g_n): g_x = -g sin(grade), g_y = g cos(grade) sin(bank), g_n = g cos(grade) cos(bank). It
    acts on the kinematics (v_y' = a_y - gamma v_x + g_y) but not on the accelerometer, which measures
    the specific force. The load transfers and the roll are driven by the specific forces."""
    m = vp[VP.MASS]
    vx, vy, r = x[X.VX], x[X.VY], x[X.YAW_RATE]
    wheel_loads(vp, x, fz, gn)
    sum_fx, sum_fy, sum_mz = _wheel_forces(vp, x, steer, torque, mu_w, k_w, dx, fx, fy, fz, alpha_kin, kappa,
                                           xw, yw)
    ax = (sum_fx - resistance_force(vp, vx)) / m
    ay = sum_fy / m
    dx[X.VX] = ax + gx + r * vy
    dx[X.VY] = ay + gy - r * vx
    dx[X.YAW_RATE] = sum_mz / vp[VP.YAW_INERTIA]
    _load_and_roll_rates(vp, x, ax, ay, gn, dx)
    _pose_rates(x, dx)
    return ax, ay


@njit(cache=True)
def _interp(knots, values, col, s):
    n = knots.shape[0]
    if s <= knots[0]:
        return values[0, col]
    for i in range(1, n):
        if s <= knots[i]:
            f = (s - knots[i - 1]) / (knots[i] - knots[i - 1])
            return values[i - 1, col] + f * (values[i, col] - values[i - 1, col])
    return values[n - 1, col]


@njit(cache=True)
def road_under_wheels(x, xw, road_s, road_mu, road_k, tire_k, mu_w, k_w):
    """Friction and stiffness scales under each wheel: road tables by distance (columns left/right) times
    the per-wheel tire stiffness scale of this instant."""
    for w in range(4):
        s = x[X.DISTANCE] + xw[w]
        side = w % 2
        mu_w[w] = _interp(road_s, road_mu, side, s)
        k_w[w] = _interp(road_s, road_k, side, s) * tire_k[w]


@njit(cache=True)
def _road_gravity(geo_s, geo, distance):
    """(bank, grade [rad], g_x, g_y, g_n [m/s^2]): road bank and grade at the travelled distance [m] (columns
    of ``geo`` over knots ``geo_s``) and gravity in the road frame (see :func:`derivatives`)."""
    bank = _interp(geo_s, geo, 0, distance)
    grade = _interp(geo_s, geo, 1, distance)
    gx = -GRAVITY * math.sin(grade)
    gy = GRAVITY * math.cos(grade) * math.sin(bank)
    gn = GRAVITY * math.cos(grade) * math.cos(bank)
    return bank, grade, gx, gy, gn


@njit(cache=True)
def _speed_controller(vp, x, ctrl, dt, motor_gain, v_target, accel_ff, yaw_moment, gx, gn, mu_w, fz, torque):
    """One step of dt [s] of the speed controller and the motors: fills torque [N m] per wheel, updates ctrl
    (speed-error integral, lagged motor torques) in place; fz [4] is work space for the wheel loads [N]."""
    m = vp[VP.MASS]
    radius = vp[VP.WHEEL_RADIUS]
    wheel_loads(vp, x, fz, gn)
    # speed controller (discrete PI + feed-forward), left/right split for the yaw moment (eq (3))
    error = v_target - x[X.VX]
    accel_cmd = accel_ff + vp[VP.SPEED_KP] * error + vp[VP.SPEED_KI] * ctrl[0]
    drive = (m * accel_cmd + resistance_force(vp, x[X.VX]) - m * gx) * radius / 4.0  # the driver knows the hill
    split = radius * yaw_moment / (2.0 * vp[VP.TRACK])
    saturated = False
    for w in range(4):
        cmd = drive + (split if w % 2 == 1 else -split)
        limit = min(vp[VP.MOTOR_MAX_TORQUE], 0.9 * peak_friction(vp, fz[w], mu_w[w]) * fz[w] * radius)
        if cmd > limit:
            cmd = limit
            saturated = True
        elif cmd < -limit:
            cmd = -limit
            saturated = True
        ctrl[1 + w] += motor_gain * (cmd - ctrl[1 + w])
        torque[w] = ctrl[1 + w]
    if not saturated:
        ctrl[0] += error * dt


@njit(cache=True)
def _imu_reading(vp, x, ay, gn, imu_arm, roll_accel):
    """(a_y [m/s^2], gyro [rad/s]) as the IMU on the sprung mass reads them, from the road-plane specific force
    a_y, g_n [m/s^2], the IMU height above the roll axis [m] and the roll acceleration [rad/s^2]."""
    # the IMU on the sprung mass, its axes rolled by phi about x: a_y reads the specific force's y
    # component, f_y cos(phi) + g_n sin(phi), plus the roll acceleration at its height above the roll
    # axis; the z-gyro reads gamma cos(phi). Without roll (or on a level road at rest) it is (a_y, gamma).
    if vp[VP.ROLL_ON] > 0.5:
        phi = x[X.ROLL]
        return ay * math.cos(phi) + gn * math.sin(phi) - imu_arm * roll_accel, x[X.YAW_RATE] * math.cos(phi)
    return ay, x[X.YAW_RATE]


@njit(cache=True)
def _record_sensors(row, x, torque, fy, fz, delta, gyro, ay_imu, ax):
    """Fill one sensors row [N_S] with the true sensor sources of the step's start (see :class:`S`)."""
    for w in range(4):
        row[S.TORQUE_FL + w] = torque[w]
        row[S.OMEGA_FL + w] = x[X.OMEGA_FL + w]
        row[S.FY_FL + w] = fy[w]
        row[S.FZ_FL + w] = fz[w]
    row[S.STEER] = delta
    row[S.YAW_RATE] = gyro
    row[S.AY] = ay_imu
    row[S.AX] = ax


@njit(cache=True)
def _record_truth_body(row, t, x, ax, ay, delta, yaw_moment, bank, grade, ay_imu, gx, gy):
    """Fill the body and road columns of one truth row [N_TR] (see :class:`TR`) at time t [s]."""
    row[TR.T] = t
    row[TR.VX] = x[X.VX]
    row[TR.VY] = x[X.VY]
    row[TR.YAW_RATE] = x[X.YAW_RATE]
    row[TR.BETA] = math.atan2(x[X.VY], x[X.VX])
    row[TR.AY] = ay
    row[TR.AX] = ax
    row[TR.STEER] = delta
    row[TR.YAW_MOMENT] = yaw_moment
    row[TR.POS_X] = x[X.POS_X]
    row[TR.POS_Y] = x[X.POS_Y]
    row[TR.HEADING] = x[X.HEADING]
    row[TR.ROLL] = x[X.ROLL]
    row[TR.ROLL_RATE] = x[X.ROLL_RATE]
    row[TR.BANK] = bank
    row[TR.GRADE] = grade
    row[TR.AY_IMU] = ay_imu
    row[TR.AY_KIN] = ay + gy
    row[TR.AX_KIN] = ax + gx


@njit(cache=True)
def _record_truth_wheels(row, vp, x, mu_w, k_w, torque, fx, fy, fz, alpha, kappa):
    """Fill the per-wheel columns of one truth row [N_TR] and the axles' mean cornering stiffness [N/rad]."""
    cf = 0.0
    cr = 0.0
    for w in range(4):
        stiffness = cornering_stiffness(vp, fz[w], k_w[w])
        if w < 2:
            cf += 0.5 * stiffness
        else:
            cr += 0.5 * stiffness
        row[TR.MU_FL + w] = peak_friction(vp, fz[w], mu_w[w])
        row[TR.FX_FL + w] = fx[w]
        row[TR.FY_FL + w] = fy[w]
        row[TR.FZ_FL + w] = fz[w]
        row[TR.ALPHA_FL + w] = alpha[w]
        row[TR.KAPPA_FL + w] = kappa[w]
        row[TR.OMEGA_FL + w] = x[X.OMEGA_FL + w]
        row[TR.TORQUE_FL + w] = torque[w]
    row[TR.CF] = cf
    row[TR.CR] = cr


@njit(cache=True)
def _rk4_finish(vp, x, dt, delta, torque, mu_w, k_w, xw, yw, gx, gy, gn, k, xs, scratch):
    """Complete the RK4 step of dt [s] from x (in place), inputs held over the step: k[0] holds dx/dt at x,
    k[1..3] and xs [N_X] are work space, as is scratch[5, 4] (the stages' per-wheel forces, loads, slips)."""
    nx = x.shape[0]
    for stage in range(1, 4):
        h = dt if stage == 3 else 0.5 * dt
        for j in range(nx):
            xs[j] = x[j] + h * k[stage - 1, j]
        derivatives(vp, xs, delta, torque, mu_w, k_w, k[stage], scratch[0], scratch[1], scratch[2], scratch[3],
                    scratch[4], xw, yw, gx, gy, gn)
    for j in range(nx):
        x[j] += dt / 6.0 * (k[0, j] + 2.0 * k[1, j] + 2.0 * k[2, j] + k[3, j])


@njit(cache=True)
def run_plant(vp, dt, x0, ctrl, first_step, steer, v_target, accel_ff, yaw_moment, tire_k, road_s, road_mu,
              road_k, geo_s, geo, yaw_feedback_s, truth_every, record_sensors, sensors, truth):
    """Integrate len(steer) RK4 steps of dt [s] from x0 and the controller state ctrl (both modified in
    place, so a run can continue in chunks; ``first_step`` is the global index of steer[0]).

    Inputs per step: road-wheel angle [rad], target speed [m/s] and its derivative [m/s^2], direct yaw
    moment [N m], tire stiffness scale [n, 4]; road bank and grade [rad] (columns of ``geo``) by travelled
    distance (knots ``geo_s``), read at the CG at each step's start; a driver adds ``-yaw_feedback_s * yaw_rate`` to the steer
    (counter-steer, 0 = open loop). Motor torques are limited per wheel to the tire's friction (ideal
    traction control / ABS), so a wheel on ice neither spins up nor reverses. Fills sensors[n, N_S] (if record_sensors) with the state at
    each step's start, and truth[i // truth_every, N_TR] every truth_every steps.
    """
    n = steer.shape[0]
    x = x0
    k = np.empty((4, x0.shape[0]))  # RK4 slopes k1..k4
    xs = np.empty(x0.shape[0])  # RK4 stage point
    scratch = np.empty((5, 4))  # per-wheel forces, loads and slips of the RK4 stages 2..4 (not kept)
    fz = np.empty(4)  # wheel loads at the step's start for the torque limits [N]
    sfx = np.empty(4)  # tire forces [N], loads [N] and slips at the step's start (recorded)
    sfy = np.empty(4)
    sfz = np.empty(4)
    salpha = np.empty(4)
    skappa = np.empty(4)
    xw = np.empty(4)
    yw = np.empty(4)
    mu_w = np.empty(4)
    k_w = np.empty(4)
    torque = np.empty(4)
    tire_k_now = np.empty(4)
    _wheel_geometry(vp, xw, yw)
    motor_gain = 1.0 - math.exp(-dt / vp[VP.MOTOR_TAU])
    imu_arm = roll_arm(vp)[2]
    for i in range(n):
        step = first_step + i
        for w in range(4):
            tire_k_now[w] = tire_k[i, w]
        road_under_wheels(x, xw, road_s, road_mu, road_k, tire_k_now, mu_w, k_w)
        bank, grade, gx, gy, gn = _road_gravity(geo_s, geo, x[X.DISTANCE])
        _speed_controller(vp, x, ctrl, dt, motor_gain, v_target[i], accel_ff[i], yaw_moment[i], gx, gn, mu_w, fz,
                          torque)
        delta = steer[i] - yaw_feedback_s * x[X.YAW_RATE]
        ax, ay = derivatives(vp, x, delta, torque, mu_w, k_w, k[0], sfx, sfy, sfz, salpha, skappa, xw, yw, gx, gy,
                             gn)
        ay_imu, gyro = _imu_reading(vp, x, ay, gn, imu_arm, k[0, X.ROLL_RATE])
        if record_sensors:
            _record_sensors(sensors[step], x, torque, sfy, sfz, delta, gyro, ay_imu, ax)
        if step % truth_every == 0:
            row = truth[step // truth_every]
            _record_truth_body(row, step * dt, x, ax, ay, delta, yaw_moment[i], bank, grade, ay_imu, gx, gy)
            _record_truth_wheels(row, vp, x, mu_w, k_w, torque, sfx, sfy, sfz, salpha, skappa)
        _rk4_finish(vp, x, dt, delta, torque, mu_w, k_w, xw, yw, gx, gy, gn, k, xs, scratch)


def initial_state(vp: np.ndarray, speed_mps: float) -> np.ndarray:
    """Straight-ahead state at speed [m/s], wheels rolling freely."""
    x0 = np.zeros(N_X)
    x0[X.VX] = speed_mps
    x0[X.OMEGA_FL:X.OMEGA_FL + 4] = speed_mps / vp[VP.WHEEL_RADIUS]
    return x0


def initial_controller(vp: np.ndarray, speed_mps: float) -> np.ndarray:
    """Controller state [speed-error integral, motor torques FL..RR]: motors hold the initial speed."""
    ctrl = np.zeros(5)
    ctrl[1:5] = resistance_force(vp, speed_mps) * vp[VP.WHEEL_RADIUS] / 4.0
    return ctrl
