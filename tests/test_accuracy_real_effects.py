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

#: (case, vehicle) the current estimator misses, with the figures measured on it at c891648 (remove when it passes).
#: At 003a105 they were C_f -9.3 % (corner_brake), C -32..-38 % (banked), C_r +15..+19 % (track); since then the
#: a_y row beside the hubs (840d966) and the hub check's balance (ab25f12) landed (docs/estimator-design.md, session 6)
FAILING: dict[tuple[str, str], str] = {
    ("corner_brake", "default"): "measured: C_f bias -10.99 %, C_r -8.05 %, beta RMS 0.412 deg",
    ("corner_brake", "heavy"): "measured: C_f bias -6.89 %, beta RMS 0.483 deg",
    ("banked_corner", "default"): "measured: C_f bias -38.50 %, C_r -40.80 %, C within 3 std 0 %, beta RMS 1.116 deg",
    ("banked_corner", "heavy"): "measured: C_f bias -45.78 %, C_r -46.53 %, C within 3 std 0 %, beta RMS 1.241 deg",
    ("track", "default"): "measured: C_f bias +33.83 %, C_r +44.74 %, C within 3 std 44 / 61 %, beta RMS 0.705 deg",
    ("track", "heavy"): "measured: C_f bias +8.68 %, C_r +33.77 %, C within 3 std 79 / 58 %, beta RMS 0.866 deg",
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
