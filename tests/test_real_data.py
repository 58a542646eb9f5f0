"""The real race-track run (tests/data/real, Stanford test car, GNSS/INS sideslip truth) through
``estimator replay --signals``: the product path, the shipped defaults, nothing tuned to the run.

The limits are what the estimator must never lose again (the issue's targets are in docs/real-data.md,
with what is still missing): never worse than publishing beta = 0, better than the data authors' fixed
linear KF without hub sensors, C off its clamps, and valid most of the time.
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


def test_without_hub_sensors_beats_beta_zero_and_the_authors_kf(car):
    report = replay("stanford_map_nohubs.toml", car)
    beta, bands = report["beta"], report["beta_bands_lat_accel_mps2"]
    assert beta["rmse_deg"] < AUTHORS_KF_RMSE, beta
    for band, limit in BETA_ZERO.items():
        got = beta if band == "all" else bands[band]
        assert got["rmse_deg"] < limit, (band, got)
    assert beta["max_abs_deg"] < 4.0, beta
    assert beta["valid_fraction"] >= 0.80, beta
    for axle in ("cf", "cr"):
        assert not report[axle]["touches_clamp"], (axle, report[axle])


def test_with_virtual_hub_forces_straight_driving_and_stiffness(car):
    """With the rigid-body virtual hub forces only the low-a_y band beats beta = 0 today (overall 1.45 deg
    against 1.43: docs/real-data.md); that band, and C off its clamps, must hold."""
    report = replay("stanford_map.toml", car)
    assert report["beta_bands_lat_accel_mps2"]["<4"]["rmse_deg"] < BETA_ZERO["<4"], report["beta_bands_lat_accel_mps2"]
    for axle in ("cf", "cr"):
        assert not report[axle]["touches_clamp"], (axle, report[axle])


def test_required_hubs_on_a_car_without_them_hold_everything_invalid(car):
    report = replay("stanford_map_nohubs.toml", car.with_values("estimator", hub_force_sensors="required"))
    assert report["beta"]["valid_fraction"] == 0.0
