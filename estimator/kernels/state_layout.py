"""Layout of the kernels' part of the ``state`` array: state[0 : ROBUST_STATE_OFFSET].

Every block is a fixed slice ``state[X : X + X_SIZE]``; 2-D blocks are row-major views made with
``reshape`` inside the kernels (no allocation). The robust filter owns
state[ROBUST_STATE_OFFSET : ROBUST_STATE_OFFSET + ROBUST_STATE_SIZE] (kernels/robust.py).

Module-level ints are compile-time constants for numba.
"""
from estimator.kernels.slots import N_OUTPUTS, ROBUST_STATE_OFFSET

# Sizes of the paper's DD1 observer (27)/(28).
NX = 6  # states [beta, gamma, F_f, F_r, C_f, C_r]
NY = 5  # measurements [gamma, F_f, F_r, C_f_rls, C_r_rls]
N_WHEELS = 4

_offset = 0


def _block(size: int) -> int:
    """Reserve ``size`` slots and return the first one."""
    global _offset
    start = _offset
    _offset += size
    return start


# --- scalars ---
RESETS = _block(1)  # [-] times a non-finite filter state was found and reset
FRONT_EXCITATION_AGE = _block(1)  # [s] time since the front stiffness last had excitation
REAR_EXCITATION_AGE = _block(1)  # [s] time since the rear stiffness last had excitation
CF_EVER_VALID = _block(1)  # [-] C_f has been valid since the last reset
CR_EVER_VALID = _block(1)  # [-] C_r has been valid since the last reset
# --- the last published outputs, indexed by OUT (held while invalid, replaces non-finite values) ---
HELD = _block(N_OUTPUTS)
# --- longitudinal force observer (22), per wheel FL, FR, RL, RR: Tustin low-pass memories ---
OBSERVER = _block(2 * N_WHEELS)  # [torque LPF memory N m, wheel-speed LPF memory rad/s] per wheel
OBSERVER_PRIMED = _block(N_WHEELS)  # [-] 1.0 while the wheel's observer runs on valid motor data
# --- RLS (18)-(21) ---
RLS_FRONT = _block(2)  # [theta = C_f N/rad, P (N/rad)^2] on (13)
RLS_REAR = _block(2)  # [theta = C_r N/rad, P (N/rad)^2] on (14)
RLS_COUPLED = _block(2 + 4)  # theta = [C_f/C_r, C_f], P 2x2 row-major, on (9) + corrected (12)
# --- DD1 filter (Norgaard 2000) on (31)/(32) ---
DD1_X = _block(NX)  # state estimate
DD1_S = _block(NX * NX)  # lower-triangular square root of P, row-major
DD1_SQ = _block(NX)  # diagonal square root of the discrete process noise Q (scratch)
DD1_SR = _block(NY)  # diagonal square root of R (scratch)
DD1_Y = _block(NY)  # measurement vector (scratch)
DD1_COMPOUND = _block(NX * 2 * NX)  # compound matrix triangularised by Householder (scratch)
DD1_SYX = _block(NY * NX)  # divided differences S_yx (48) (scratch)
DD1_GAIN = _block(NX * NY)  # Kalman gain K (35) (scratch)
DD1_POINT = _block(NX)  # one sigma point x +- h s_j (scratch)
DD1_VALUE = _block(NX)  # f or g at a sigma point (scratch)
DD1_INNOVATION = _block(NY)  # y - y_bar (scratch)
# --- hub fault check (kernels/hubcheck.py); per wheel FL, FR, RL, RR, per axle front, rear; zero = cold ---
HUB_CHECK = _block(4 + 11 * 2 + 7 * N_WHEELS)
HUB_GYRO_SAMPLES = HUB_CHECK  # [-] consecutive valid gyro samples before this cycle, 0, 1 or 2 (counts to 2)
HUB_PREV_GYRO = HUB_CHECK + 1  # [rad/s] last cycle's valid gyro
HUB_PREV_GYRO2 = HUB_CHECK + 2  # [rad/s] the one before
HUB_GYRO_NOISE = HUB_CHECK + 3  # [(rad/s)^2] gyro noise variance from its second differences
HUB_RESIDUAL = HUB_CHECK + 4  # [N] per axle: hub-force sum minus the rigid-body inversion, first low-pass stage
HUB_RESIDUAL2 = HUB_RESIDUAL + 2  # [N] per axle: the second stage
HUB_PARTNER_DIFF = HUB_RESIDUAL2 + 2  # [N] per axle: low-passed F_y,left - F_y,right
# per axle, the weighted least squares of the residual on [hub sum F, its rate F'] (common gain, sampling skew):
HUB_LEARN = HUB_PARTNER_DIFF + 2  # [sum F F, sum F F', sum F' F', sum r F, sum r F'] (weights 1 / N^2)
HUB_RAW_NOISE = HUB_LEARN + 5 * 2  # per axle: [have previous 0/1, previous gyro-free residual N, its variance N^2]
HUB_FORCE = HUB_RAW_NOISE + 3 * 2  # [N] per wheel: F_y, first low-pass stage
HUB_FORCE2 = HUB_FORCE + N_WHEELS  # [N] per wheel: F_y, second stage
HUB_EVER_VALID = HUB_FORCE2 + N_WHEELS  # [-] per wheel: 1.0 once a valid TIRE_* frame arrived since reset
HUB_PREV_FY = HUB_EVER_VALID + N_WHEELS  # [N] per wheel: F_y of the last valid cycle
HUB_UNCHANGED_TIME = HUB_PREV_FY + N_WHEELS  # [s] per wheel: how long F_y has been bit-identical
HUB_FLAGGED = HUB_UNCHANGED_TIME + N_WHEELS  # [-] per wheel: 1.0 while flagged
HUB_PASS_TIME = HUB_FLAGGED + N_WHEELS  # [s] per wheel: how long every check has passed without a break
assert HUB_PASS_TIME + N_WHEELS == HUB_CHECK + 4 + 11 * 2 + 7 * N_WHEELS

KERNEL_STATE_SIZE = _offset
assert KERNEL_STATE_SIZE <= ROBUST_STATE_OFFSET, "kernel state overlaps the robust filter's region"
del _offset
