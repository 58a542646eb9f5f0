"""The real race-track run (tests/data/real, Stanford test car, GNSS/INS sideslip truth) through
``estimator replay --signals``: the product path, the shipped defaults, nothing tuned to the run.

The limits are what the estimator must never lose again (the issues' targets are in docs/real-data.md,
with what is still missing): better than publishing beta = 0 in every |a_y| band and than the data authors'
fixed linear KF overall, the issue targets it meets, C off its clamps, and valid most of the time.
"""
from pathlib import Path

import pytest

from estimator import config, signals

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
