"""Pacejka magic-formula tire (simplified 'Magic Formula 89' shape), numba kernels.

Lateral:      Fy0 = D sin(C_y atan(B_y a - E_y (B_y a - atan(B_y a)))),  B_y C_y D = K_y(Fz)
Longitudinal: Fx0 = D sin(C_x atan(B_x k - E_x (B_x k - atan(B_x k)))),  B_x C_x D = K_x(Fz)
Peak:         D = mu(Fz) Fz, mu(Fz) = mu_0 (1 + s_mu (Fz - Fz0)/Fz0) * road friction scale
Cornering stiffness (slope at alpha = 0, N/rad):
              K_y(Fz) = K_peak sin(2 atan(Fz / Fz_peak)) * stiffness scale
Combined slip: cosine weighting G_y = cos(atan(B_yk kappa)), G_x = cos(atan(B_xa alpha)), then the
resultant is clipped to the friction circle D, so |F| <= mu Fz always holds.
Sign convention: ISO, alpha > 0 gives Fy > 0 (to the left), kappa > 0 (driving) gives Fx > 0.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from .vehicle import VP


@njit(cache=True)
def cornering_stiffness(vp, fz, stiffness_scale):
    """Linear-region slope dFy/dalpha at alpha = 0, kappa = 0 [N/rad] for load fz [N]."""
    if fz <= 0.0:
        return 0.0
    return vp[VP.K_PEAK] * math.sin(2.0 * math.atan(fz / vp[VP.K_PEAK_LOAD])) * stiffness_scale


@njit(cache=True)
def peak_friction(vp, fz, friction_scale):
    """Peak friction coefficient mu at load fz [-]."""
    dfz = (fz - vp[VP.NOMINAL_LOAD]) / vp[VP.NOMINAL_LOAD]
    mu = vp[VP.MU] * (1.0 + vp[VP.MU_LOAD_SENS] * dfz) * friction_scale
    return max(mu, 0.01 * friction_scale)


@njit(cache=True)
def _magic(stiffness, shape, curvature, peak, slip):
    b = stiffness / (shape * peak)
    x = b * slip
    return peak * math.sin(shape * math.atan(x - curvature * (x - math.atan(x))))


@njit(cache=True)
def tire_forces(vp, slip_angle, slip_ratio, fz, friction_scale, stiffness_scale):
    """Tire-frame forces (Fx, Fy) [N] from slip angle [rad], slip ratio [-], load [N] and road scales."""
    if fz <= 0.0:
        return 0.0, 0.0
    peak = peak_friction(vp, fz, friction_scale) * fz
    k_y = cornering_stiffness(vp, fz, stiffness_scale)
    k_x = vp[VP.SLIP_STIFF_PER_LOAD] * fz * stiffness_scale
    fy0 = _magic(k_y, vp[VP.LAT_SHAPE], vp[VP.LAT_CURV], peak, slip_angle)
    fx0 = _magic(k_x, vp[VP.LONG_SHAPE], vp[VP.LONG_CURV], peak, slip_ratio)
    fy = fy0 * math.cos(math.atan(vp[VP.COMB_LAT_BY_SLIP] * slip_ratio))
    fx = fx0 * math.cos(math.atan(vp[VP.COMB_LONG_BY_ANGLE] * slip_angle))
    resultant = math.sqrt(fx * fx + fy * fy)
    if resultant > peak:
        fx *= peak / resultant
        fy *= peak / resultant
    return fx, fy


@njit(cache=True)
def lateral_force_curve(vp, slip_angles, fz, friction_scale, stiffness_scale, out):
    """Pure-slip Fy [N] over an array of slip angles [rad] (for tests and plots)."""
    for i in range(slip_angles.shape[0]):
        out[i] = tire_forces(vp, slip_angles[i], 0.0, fz, friction_scale, stiffness_scale)[1]


def lateral_force(vp: np.ndarray, slip_angles, fz: float, friction_scale: float = 1.0,
                  stiffness_scale: float = 1.0) -> np.ndarray:
    """Python wrapper: pure-slip lateral force [N] at the given slip angles [rad]."""
    alpha = np.atleast_1d(np.asarray(slip_angles, dtype=np.float64))
    out = np.empty_like(alpha)
    lateral_force_curve(vp, alpha, float(fz), float(friction_scale), float(stiffness_scale), out)
    return out
