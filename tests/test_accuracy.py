"""Accuracy of the default (robust) estimator against firmware_sim ground truth: the thresholds of issue 7.

End to end: CAN frames (the shipped candump logs, or firmware_sim.simulate) -> estimator.replay.replay_frames
(Estimator.run_log: codec, E2E, the one jitted cycle step, exactly the daemon's path) -> estimator.metrics
.evaluate against the truth (windows and error definitions are the ones metrics.py writes into its reports).
Estimators start cold at 30 kN/rad. The other vehicle is configured only through the [vehicle] keys of its
firmware_sim file; every other setting is the same for both cars.

The fast set replays tests/data; the slow set (``-m slow``) runs 5 seeds x 4 speeds on both vehicles plus
the a_y 8, dry -> wet, straight-drift and gyro-bias + force-gain cases.
"""
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

import pytest

import firmware_sim
from estimator import logio, metrics, replay
from test_robust import robust_config

DATA = Path(__file__).parent / "data"
HEAVY_VEHICLE = Path(firmware_sim.__file__).parent / "vehicles" / "heavy.toml"
SEEDS = range(5)
SPEEDS_KMH = (60.0, 90.0, 120.0, 150.0)


@dataclass(frozen=True)
class Limits:
    """Issue 7 thresholds for one kind of run (None: not required)."""

    bias_pct: float  # |bias| of C_f and C_r [%]
    mean_abs_pct: float | None  # mean |e| [%]
    max_abs_pct: float  # max |e| [%]
    beta_rms_deg: float
    beta_max_deg: float | None


LANE_CHANGE = Limits(bias_pct=4.0, mean_abs_pct=5.0, max_abs_pct=15.0, beta_rms_deg=0.10, beta_max_deg=0.25)
HIGH_LATERAL_ACCEL = Limits(bias_pct=5.0, mean_abs_pct=None, max_abs_pct=25.0, beta_rms_deg=0.16,
                            beta_max_deg=0.4)
RECOVERY_AFTER_STEERING_S = 1.0  # within 10 % no later than this after steering resumes on the new road
STRAIGHT_DRIFT_PCT = 5.0
GYRO_BIAS_RAD_S = 0.003
FORCE_GAIN_ERROR = 0.02
GYRO_AND_GAIN_BETA_RMS_DEG = 0.15
STD_COVERAGE = 0.99  # issue 10 item 3: while C is valid, |C - C_true| <= 3 CF_STD / CR_STD in this share


def vehicle_keys(path: Path) -> dict:
    """The [vehicle] table of a firmware_sim vehicle file: the only thing the estimator is told about a car."""
    with open(path, "rb") as fh:
        return tomllib.load(fh)["vehicle"]


def estimator_config(vehicle_file: Path | None = None):
    return robust_config(**vehicle_keys(vehicle_file)) if vehicle_file else robust_config()


def evaluate_frames(frames: logio.FrameLog, truth: dict, config) -> dict:
    result = replay.replay_frames(frames, config)
    return metrics.evaluate(truth, result.estimates())


def replay_shipped(stem: str, config=None) -> dict:
    frames = logio.read_log(DATA / f"{stem}.log", expected_dlc=replay.input_lengths())
    assert not frames.problems, f"{stem}.log: {frames.problems[:3]}"
    return evaluate_frames(frames, metrics.load_truth(DATA / f"{stem}.truth.csv"), config or estimator_config())


def simulate_and_replay(scenario: str, *, vehicle_file: Path | None = None, **kwargs) -> dict:
    result = firmware_sim.simulate(scenario, vehicle=vehicle_file, **kwargs)
    frames = logio.frames_from_messages(result.frames, expected_dlc=replay.input_lengths())
    return evaluate_frames(frames, result.truth, estimator_config(vehicle_file))


def violations(report: dict, limits: Limits, label: str) -> list[str]:
    """Every threshold the run misses, as readable lines (empty: all met). BETA is the published value."""
    found = []
    for axle in ("cf", "cr"):
        stats = report[axle]
        assert stats["samples"] > 100, f"{label}: too few {axle} samples to judge"
        if abs(stats["bias_pct"]) > limits.bias_pct:
            found.append(f"{label}: {axle} bias {stats['bias_pct']:+.2f} % (limit +-{limits.bias_pct})")
        if limits.mean_abs_pct is not None and stats["mean_abs_pct"] > limits.mean_abs_pct:
            found.append(f"{label}: {axle} mean |e| {stats['mean_abs_pct']:.2f} % (limit {limits.mean_abs_pct})")
        if stats["max_abs_pct"] > limits.max_abs_pct:
            found.append(f"{label}: {axle} max |e| {stats['max_abs_pct']:.2f} % (limit {limits.max_abs_pct})")
        covered = stats["within_3std_of_valid"]
        if covered is not None and covered < STD_COVERAGE:
            found.append(f"{label}: {axle} within 3 std while valid {covered:.3f} (limit {STD_COVERAGE})")
    beta = report["beta"]
    assert beta["samples"] > 100, f"{label}: too few beta samples to judge"
    for name in ("", "raw_"):
        if beta[f"{name}rms_deg"] > limits.beta_rms_deg:
            found.append(f"{label}: beta {name}RMS {beta[f'{name}rms_deg']:.3f} deg (limit {limits.beta_rms_deg})")
        if limits.beta_max_deg is not None and beta[f"{name}max_deg"] > limits.beta_max_deg:
            found.append(f"{label}: beta {name}max {beta[f'{name}max_deg']:.3f} deg (limit {limits.beta_max_deg})")
    return found


def recovery_violations(report: dict, label: str) -> list[str]:
    changes = [c for c in report["convergence"] if c["event"] == "change"]
    assert changes, f"{label}: the truth has no stiffness change"
    found = []
    for entry in changes:
        took = entry["after_excitation_s"]
        if took is None or took > RECOVERY_AFTER_STEERING_S:
            found.append(f"{label}: {entry['axle']} within 10 % only {took} s after steering resumed "
                         f"(limit {RECOVERY_AFTER_STEERING_S} s)")
    return found


def drift_violations(report: dict, label: str) -> list[str]:
    drift = report["drift"]
    assert drift["sections_s"], f"{label}: no straight section found"
    return [f"{label}: {axle} drift {drift[f'{axle}_pct']:.2f} % on the straight (limit {STRAIGHT_DRIFT_PCT})"
            for axle in ("cf", "cr") if drift[f"{axle}_pct"] >= STRAIGHT_DRIFT_PCT]


# ---------------------------------------------------------------- fast: the shipped logs
@pytest.mark.parametrize("stem", ["lane_change_60", "lane_change_90", "lane_change_150"])
def test_shipped_lane_changes(stem):
    report = replay_shipped(stem)
    assert not violations(report, LANE_CHANGE, stem)
    for axle in ("cf", "cr"):  # converged and excited most of the window: the flags mean something
        assert report[axle]["valid_fraction"] > 0.8, (stem, axle, report[axle]["valid_fraction"])


def test_shipped_high_lateral_acceleration():
    assert not violations(replay_shipped("lane_change_90_ay8"), HIGH_LATERAL_ACCEL, "ay 8")


def test_shipped_straight_then_lane_change_does_not_drift():
    report = replay_shipped("lane_change_90_straight5")
    assert report["excitation_start_s"] >= 5.0
    assert not drift_violations(report, "5 s straight")
    assert not violations(report, LANE_CHANGE, "after 5 s straight")


def test_shipped_dry_to_wet_recovers_within_a_second_of_steering():
    report = replay_shipped("road_change_90")
    assert not recovery_violations(report, "dry -> wet")
    assert not violations(report, LANE_CHANGE, "dry and wet lane changes")


def test_other_vehicle_lane_change():
    report = simulate_and_replay("lane_change", vehicle_file=HEAVY_VEHICLE, speed_kmh=90.0, seed=0)
    assert not violations(report, LANE_CHANGE, "heavy 90 km/h")


def test_the_thresholds_can_fail():
    """The same check rejects a car it was not told about: the default car's config on the heavy car."""
    result = firmware_sim.simulate("lane_change", vehicle=HEAVY_VEHICLE, speed_kmh=90.0, seed=0)
    frames = logio.frames_from_messages(result.frames, expected_dlc=replay.input_lengths())
    wrong = robust_config(mass_kg=0.6 * vehicle_keys(HEAVY_VEHICLE)["mass_kg"])
    assert violations(evaluate_frames(frames, result.truth, wrong), LANE_CHANGE, "wrong mass")


# ---------------------------------------------------------------- slow: seeds x speeds x vehicles
VEHICLES = {"default": None, "heavy": HEAVY_VEHICLE}


@pytest.mark.slow
@pytest.mark.parametrize("vehicle", VEHICLES)
@pytest.mark.parametrize("speed_kmh", SPEEDS_KMH)
def test_lane_change_every_seed(vehicle, speed_kmh):
    found = []
    for seed in SEEDS:
        report = simulate_and_replay("lane_change", vehicle_file=VEHICLES[vehicle], speed_kmh=speed_kmh, seed=seed)
        found += violations(report, LANE_CHANGE, f"{vehicle} {speed_kmh:.0f} km/h seed {seed}")
    assert not found, "\n".join(found)


@pytest.mark.slow
@pytest.mark.parametrize("vehicle", VEHICLES)
@pytest.mark.parametrize("speed_kmh", SPEEDS_KMH)
def test_gyro_bias_and_force_gain_error_every_seed(vehicle, speed_kmh):
    found = []
    for seed in SEEDS:
        report = simulate_and_replay("lane_change", vehicle_file=VEHICLES[vehicle], speed_kmh=speed_kmh, seed=seed,
                                     gyro_bias_rad_s=GYRO_BIAS_RAD_S, force_gain_error=FORCE_GAIN_ERROR)
        for name in ("rms_deg", "raw_rms_deg"):
            if report["beta"][name] > GYRO_AND_GAIN_BETA_RMS_DEG:
                found.append(f"{vehicle} {speed_kmh:.0f} km/h seed {seed}: beta {name} {report['beta'][name]:.3f}")
    assert not found, "\n".join(found)


@pytest.mark.slow
@pytest.mark.parametrize("vehicle", VEHICLES)
def test_high_lateral_acceleration_every_seed(vehicle):
    found = []
    for seed in SEEDS:
        report = simulate_and_replay("lane_change", vehicle_file=VEHICLES[vehicle], speed_kmh=90.0, seed=seed,
                                     ay_peak=8.0)
        found += violations(report, HIGH_LATERAL_ACCEL, f"{vehicle} ay 8 seed {seed}")
    assert not found, "\n".join(found)


@pytest.mark.slow
@pytest.mark.parametrize("vehicle", VEHICLES)
def test_dry_to_wet_every_seed(vehicle):
    found = []
    for seed in SEEDS:
        report = simulate_and_replay("road_change", vehicle_file=VEHICLES[vehicle], speed_kmh=90.0, seed=seed,
                                     sequence="dry,wet", pause_s=2.0)
        found += recovery_violations(report, f"{vehicle} seed {seed}")
    assert not found, "\n".join(found)


@pytest.mark.slow
@pytest.mark.parametrize("vehicle", VEHICLES)
def test_straight_before_the_manoeuvre_every_seed(vehicle):
    found = []
    for seed in SEEDS:
        report = simulate_and_replay("lane_change", vehicle_file=VEHICLES[vehicle], speed_kmh=90.0, seed=seed,
                                     pre_straight_s=5.0, kind="single")
        found += drift_violations(report, f"{vehicle} seed {seed}")
        found += violations(report, LANE_CHANGE, f"{vehicle} after 5 s straight, seed {seed}")
    assert not found, "\n".join(found)

