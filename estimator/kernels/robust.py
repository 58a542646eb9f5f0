"""Beyond-the-paper joint filter (placeholder: the robust-estimator helper replaces this file)."""
from numba import njit


@njit(cache=True)
def robust_reset(params, state):
    """Cold-start the robust filter's region of ``state``."""
    return


@njit(cache=True)
def robust_update(params, inputs, state, outputs):
    """One cycle of the robust filter (outputs VX, STEER_ANGLE, FX_*, YAW_MOMENT already filled)."""
    return


@njit(cache=True)
def robust_restore(params, state, front_stiffness, rear_stiffness, front_variance, rear_variance):
    """Use a persisted C_f, C_r [N/rad] with variances [(N/rad)^2] as the prior."""
    return
