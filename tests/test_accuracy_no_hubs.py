"""Accuracy without hub force sensors (issue 11): ``[estimator] hub_force_sensors = "none"``, the car as most cars
are, against firmware_sim truth, end to end through frames as tests/test_accuracy.py (its helpers). The TIRE_*
frames are still on the bus and must be ignored: the estimate comes from the yaw rate, a_y, the steering and
the motors only.

Limits (issue 11): beta RMS <= 0.15 deg; C_f, C_r bias within +-8 % and max |e| <= 25 % after convergence;
dry -> wet recovered within 2 s of steering resuming (the metric's 10 % band, stricter than the issue's 15 %).
"""
import pytest

import firmware_sim
from estimator import logio, replay
from test_accuracy import SEEDS, VEHICLES, Limits, estimator_config, evaluate_frames, violations

NO_HUBS = Limits(bias_pct=8.0, mean_abs_pct=None, max_abs_pct=25.0, beta_rms_deg=0.15, beta_max_deg=None)
RECOVERY_S = 2.0
SPEEDS_KMH = (60.0, 90.0, 120.0, 150.0)


def replay_without_hubs(scenario: str, vehicle: str, **kwargs) -> dict:
    result = firmware_sim.simulate(scenario, vehicle=VEHICLES[vehicle], **kwargs)
    frames = logio.frames_from_messages(result.frames, expected_dlc=replay.input_lengths())
    cfg = estimator_config(VEHICLES[vehicle]).with_values("estimator", hub_force_sensors="none")
    return evaluate_frames(frames, result.truth, cfg)


def test_lane_change_without_hubs():
    report = replay_without_hubs("lane_change", "default", speed_kmh=90.0, seed=0)
    assert not violations(report, NO_HUBS, "no hubs 90 km/h")


@pytest.mark.slow
@pytest.mark.parametrize("vehicle", VEHICLES)
@pytest.mark.parametrize("speed_kmh", SPEEDS_KMH)
def test_lane_change_without_hubs_every_seed(vehicle, speed_kmh):
    found = []
    for seed in SEEDS:
        report = replay_without_hubs("lane_change", vehicle, speed_kmh=speed_kmh, seed=seed)
        found += violations(report, NO_HUBS, f"no hubs {vehicle} {speed_kmh:.0f} km/h seed {seed}")
    assert not found, "\n".join(found)


@pytest.mark.slow
@pytest.mark.parametrize("vehicle", VEHICLES)
def test_dry_to_wet_without_hubs_every_seed(vehicle):
    found = []
    for seed in SEEDS:
        report = replay_without_hubs("road_change", vehicle, speed_kmh=90.0, seed=seed, sequence="dry,wet",
                                     pause_s=2.0)
        for entry in (c for c in report["convergence"] if c["event"] == "change"):
            took = entry["after_excitation_s"]
            if took is None or took > RECOVERY_S:
                found.append(f"no hubs {vehicle} seed {seed}: {entry['axle']} within 10 % only {took} s after "
                             f"steering resumed (limit {RECOVERY_S} s)")
    assert not found, "\n".join(found)
