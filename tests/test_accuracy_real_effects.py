"""Accuracy of the default (robust) estimator on firmware_sim's real-car effects (issue 10 item 4): braking into
and through a corner, a banked corner, an a_y offset, and the closed race-track lap, both cars.

The same path as tests/test_accuracy.py (its helpers): firmware_sim frames -> estimator.replay.replay_frames ->
estimator.metrics.evaluate against the truth, estimators cold at 30 kN/rad. The corner_brake and track
scenarios run with the sprung mass' roll dynamics on (the IMU tilted by roll). Limits (issue 10): stiffness
bias within +-6 %, beta RMS <= 0.15 deg.
"""
import math

import pytest

from test_accuracy import VEHICLES, Limits, simulate_and_replay, violations

REAL_EFFECTS = Limits(bias_pct=6.0, mean_abs_pct=None, max_abs_pct=math.inf, beta_rms_deg=0.15, beta_max_deg=None)
AY_OFFSET_MPS2 = 0.2

#: case -> (scenario, simulate kwargs)
CASES = {
    "corner_brake": ("corner_brake", {"decel_mps2": 6.0, "ay_target": 7.0}),
    "banked_corner": ("corner_brake", {"decel_mps2": 4.0, "ay_target": 6.0, "bank_deg": 4.0, "corner_s": 4.0}),
    "ay_offset": ("lane_change", {"speed_kmh": 90.0, "sensor": {"ay_offset_mps2": AY_OFFSET_MPS2}}),
    "track": ("track", {}),
}

#: (case, vehicle) the current estimator misses, with the figures measured on it at 87432f7 (remove when it passes).
#: At c891648 (before the load exponent was on and the hub-free friction circle) they were C_f -11.0 / C_r -8.1 %
#: (corner_brake, default car), C_f -6.9 % (heavy), C -38.5 / -40.8 and -45.8 / -46.5 % (banked), C +33.8 / +44.7 and
#: +8.7 / +33.8 % (track); docs/estimator-design.md, sessions 6-8
FAILING: dict[tuple[str, str], str] = {
    ("corner_brake", "default"): "measured: C_f bias -7.43 %, beta RMS 0.405 deg",
    ("corner_brake", "heavy"): "measured: C_f bias -15.03 %, beta RMS 0.485 deg",
    ("banked_corner", "default"): "measured: C_f bias -38.59 %, C_r -41.27 %, C within 3 std 0 %, beta RMS 1.037 deg",
    ("banked_corner", "heavy"): "measured: C_f bias -46.21 %, C_r -47.11 %, C within 3 std 0 %, beta RMS 1.179 deg",
    ("track", "default"): "measured: C_f bias +34.57 %, C_r +46.43 %, C within 3 std 42 / 62 %, beta RMS 0.735 deg",
    ("track", "heavy"): "measured: C_r bias +16.58 %, C_f within 3 std 91 %, beta RMS 0.738 deg",
}


def _params():
    for case in CASES:
        for vehicle in VEHICLES:
            reason = FAILING.get((case, vehicle))
            marks = [pytest.mark.xfail(strict=False, reason=reason)] if reason else []
            yield pytest.param(case, vehicle, marks=marks, id=f"{case}-{vehicle}")


@pytest.mark.slow
@pytest.mark.parametrize("case, vehicle", list(_params()))
def test_real_effects(case, vehicle):
    scenario, kwargs = CASES[case]
    report = simulate_and_replay(scenario, vehicle_file=VEHICLES[vehicle], seed=0, **kwargs)
    found = violations(report, REAL_EFFECTS, f"{case} {vehicle}")
    assert not found, "\n".join(found)


def test_limits_are_the_issue_numbers():
    """Guard against loosening: issue 10's limits for the real effects."""
    assert REAL_EFFECTS.bias_pct == 6.0 and REAL_EFFECTS.beta_rms_deg == 0.15
