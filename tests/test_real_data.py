"""The real race-track run (tests/data/real, Stanford test car, GNSS/INS sideslip truth) through
``estimator replay --signals``: the product path, the shipped defaults, nothing tuned to the run.

The limits are what the estimator must never lose again (the issues' targets are in docs/real-data.md,
with what is still missing): better than publishing beta = 0 in every |a_y| band and than the data authors'
fixed linear KF overall, the issue targets it meets, C off its clamps, and valid most of the time.
"""
import math
from pathlib import Path

import numpy as np
import pytest

from estimator import config, realdata, signals

REAL = Path(__file__).resolve().parent / "data" / "real"
TABLE = REAL / "stanford_dev.csv.gz"
BETA_ZERO = {"all": 1.433, "<4": 0.389, "4-8": 1.422, ">8": 2.316}  # [deg] RMSE of beta = 0 (README anchors)
AUTHORS_KF_RMSE = 0.707  # [deg] the data authors' linear bicycle KF, fixed C 70k / 120k N/rad per axle

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def car():
    return config.load(REAL / "stanford.toml")


def replay(map_name: str, cfg) -> dict:
    result = signals.replay_table(TABLE, REAL / map_name, cfg, truth_column="beta_true_rad")
    return result.report["real_data"]


def _assert_beats_beta_zero(report):
    beta, bands = report["beta"], report["beta_bands_lat_accel_mps2"]
    for band, limit in BETA_ZERO.items():
        got = beta if band == "all" else bands[band]
        assert got["rmse_deg"] < limit, (band, got)
    for axle in ("cf", "cr"):
        assert not report[axle]["touches_clamp"], (axle, report[axle])


NO_HUBS_TARGETS = {"all": 0.60, "<4": 0.20, ">8": 1.0}  # [deg] issue 11's beta RMSE targets on the real run
# [deg] issue 10's, with the virtual hub forces; met with thin margins on this half (0.444 overall, 0.692 at > 8
# when they were first asserted, 87432f7): a change that loses them must say so, not loosen them
HUBS_TARGETS = {"all": 0.45, "<4": 0.20, ">8": 0.70}


@pytest.mark.parametrize("map_name", ["stanford_map.toml", "stanford_map_nohubs.toml"],
                         ids=["virtual-hub-forces", "no-hub-sensors"])
def test_real_run(car, map_name):
    """The issue targets met on this half, with the virtual hub forces (issue 10) and without hubs (issue 11):
    every beta RMSE target of the issue (virtual hubs 0.45 overall, 0.20 at |a_y| < 4, 0.70 at |a_y| > 8; without
    hubs 0.60, 0.20, 1.0), max |e| <= 2.5 deg with the virtual hubs (3 deg without), valid >= 80 % and the error
    within 3 BETA_STD in >= 99 % of the valid samples, C off its clamps."""
    report = replay(map_name, car)
    _assert_beats_beta_zero(report)
    beta, bands = report["beta"], report["beta_bands_lat_accel_mps2"]
    assert beta["rmse_deg"] < AUTHORS_KF_RMSE, beta
    targets = NO_HUBS_TARGETS if map_name == "stanford_map_nohubs.toml" else HUBS_TARGETS
    for band, limit in targets.items():
        got = beta if band == "all" else bands[band]
        assert got["rmse_deg"] <= limit, (band, got)
    # max |e|: issue 10's 2.5 deg with the virtual hub forces, issue 11's 3 deg without hubs
    assert beta["max_abs_deg"] <= (3.0 if map_name == "stanford_map_nohubs.toml" else 2.5), beta
    assert beta["valid_fraction"] >= 0.80, beta
    # issue 10 item 3: while BETA_VALID = 1, |e| <= 3 BETA_STD in at least 99 % of the samples
    assert beta["within_3std_of_valid"] >= 0.99, beta


def test_required_hubs_on_a_car_without_them_hold_everything_invalid(car):
    report = replay("stanford_map_nohubs.toml", car.with_values("estimator", hub_force_sensors="required"))
    assert report["beta"]["valid_fraction"] == 0.0


COLD_START_OFFSETS_S = tuple(range(1, 21))  # [s] every second of the run's first 20 s: a log may begin anywhere
# share of the valid samples within 3 BETA_STD from a cold start: below the 99 % the run from its start is held to
# (test_real_run), as a cold start mid-corner has seen nothing of the car (98.7-99.6 % when first asserted)
COLD_START_WITHIN_3STD = 0.98


@pytest.mark.parametrize("map_name", ["stanford_map.toml", "stanford_map_nohubs.toml"],
                         ids=["virtual-hub-forces", "no-hub-sensors"])
def test_a_cold_start_anywhere_in_the_first_20_s_is_never_worse_than_beta_zero(car, map_name, tmp_path):
    """Issue 10 item 3, "never worse than beta = 0", for a log that begins mid-run (in a corner, braking): the
    run from each second of its first 20 s, cold, against publishing 0 over the same samples, overall, at |a_y|
    > 8 and in max |e|; and valid samples within 3 BETA_STD. (A cold start at 3 s once ran beta away to 946 deg.)"""
    cols = signals.read_table(TABLE, ["t_s", "beta_true_rad", "ay_mps2"]).columns
    t, truth_deg, ay = cols["t_s"], np.degrees(cols["beta_true_rad"]), cols["ay_mps2"]
    failures = []
    for offset in COLD_START_OFFSETS_S:
        start = float(t[0]) + offset
        sliced = tmp_path / f"from_{offset}s.csv.gz"
        realdata.write_rows_from(TABLE, start, sliced)
        report = signals.replay_table(sliced, REAL / map_name, car, truth_column="beta_true_rad").report["real_data"]
        zero = truth_deg[t >= start - 1e-9]  # the error of beta = 0
        limit = (math.sqrt(np.mean(zero ** 2)), math.sqrt(np.mean(zero[np.abs(ay[t >= start - 1e-9]) > 8.0] ** 2)),
                 float(np.max(np.abs(zero))))
        beta = report["beta"]
        got = (beta["rmse_deg"], report["beta_bands_lat_accel_mps2"][">8"]["rmse_deg"], beta["max_abs_deg"])
        if not all(g < z for g, z in zip(got, limit)) or beta["within_3std_of_valid"] < COLD_START_WITHIN_3STD:
            failures.append(f"from {offset} s: RMSE, > 8, max {got} against beta = 0's {tuple(round(z, 3) for z in limit)}, "
                            f"within 3 std {beta['within_3std_of_valid']}")
    assert not failures, "\n".join(failures)
