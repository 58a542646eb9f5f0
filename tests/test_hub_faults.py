"""Hub fault detection (issue 11 item 2, kernels/hubcheck.py): unit tests on synthetic inputs, and the
"hub fault mid-manoeuvre" target end to end (firmware_sim frames -> replay -> OUT.HUB_FAULTS, beta, C).

Synthetic car: a 0.5 Hz sine of a_y at 25 m/s, gamma = a_y / v_x, the axle forces of the rigid-body
inversion the check uses, split unevenly left/right (the lightly loaded inner tire carries less), and
firmware_sim's default sensor noise (hub 20 N + 1.5 %, gyro 0.005 rad/s, IMU 0.05 m/s^2) when noisy.
"""
import numpy as np
import pytest

import firmware_sim
from estimator import config, logio, metrics, replay
from estimator.kernels.hubcheck import hub_check
from estimator.kernels.slots import IN, N_INPUTS, N_OUTPUTS, N_STATE, OUT, ForceSource, P

DETECTION_S = 0.5  # issue 11: every hub fault flagged within this
FAULT_START_S = 2.0
FAULT_END_S = 4.0
SPEED_MPS = 25.0
BETA_RMS_DEG = 0.15
C_JUMP = 0.05  # no published C moves more than this at a force-source switch
FRONT_LEFT, FRONT_RIGHT, REAR_LEFT, REAR_RIGHT = range(4)


def synthetic_inputs(params, *, duration_s=4.0, noisy=False, hubs=True, seed=0, hub_gain=1.0, hub_lag_cycles=0):
    """inputs[n, N_INPUTS], outputs[n, N_OUTPUTS] (the preprocessing's part) of the synthetic car.

    hub_gain: a gain on all four hubs (as a mass error would look); hub_lag_cycles: the hubs sampled that many
    cycles before the IMU (the ECUs' sampling phases differ by up to one period).
    """
    rng = np.random.default_rng(seed)
    dt = params[P.DT]
    t = np.arange(0.0, duration_s, dt)
    m, lf, lr, iz = params[P.MASS], params[P.LF], params[P.LR], params[P.YAW_INERTIA]
    wheelbase = lf + lr
    omega = 2.0 * np.pi * 0.5
    lat_accel = 5.0 * np.sin(omega * t)
    yaw_rate = lat_accel / SPEED_MPS
    yaw_accel = 5.0 * omega * np.cos(omega * t) / SPEED_MPS
    steer = wheelbase * yaw_rate / SPEED_MPS
    front = (lr * m * lat_accel + iz * yaw_accel) / wheelbase / np.cos(steer)
    rear = (lf * m * lat_accel - iz * yaw_accel) / wheelbase
    left_share = 0.5 - 0.15 * lat_accel / 5.0  # turning left (a_y > 0) loads the right tires
    transfer = m * lat_accel * params[P.CG_HEIGHT] / params[P.TRACK] / 2.0
    static_front = m * params[P.GRAVITY] * lr / wheelbase / 2.0
    static_rear = m * params[P.GRAVITY] * lf / wheelbase / 2.0
    inputs = np.zeros((t.size, N_INPUTS))
    outputs = np.zeros((t.size, N_OUTPUTS))
    inputs[:, IN.DT] = dt
    inputs[:, IN.LAT_ACCEL] = lat_accel
    inputs[:, IN.YAW_RATE] = yaw_rate
    inputs[:, IN.IMU_OK] = 1.0
    inputs[:, IN.STEERING_OK] = 1.0
    outputs[:, OUT.VX] = SPEED_MPS
    outputs[:, OUT.STEER_ANGLE] = steer
    if hubs:
        for wheel, axle_force, static in ((FRONT_LEFT, front, static_front), (REAR_LEFT, rear, static_rear)):
            inputs[:, IN.FY_FL + wheel] = left_share * axle_force
            inputs[:, IN.FY_FL + wheel + 1] = (1.0 - left_share) * axle_force
            inputs[:, IN.FZ_FL + wheel] = static - transfer
            inputs[:, IN.FZ_FL + wheel + 1] = static + transfer
        inputs[:, IN.TIRE_FL_OK:IN.TIRE_RR_OK + 1] = 1.0
    forces = inputs[:, IN.FY_FL:IN.FY_RR + 1]
    if hub_lag_cycles:
        forces[hub_lag_cycles:] = forces[:-hub_lag_cycles].copy()
    forces *= hub_gain
    if noisy:
        forces += rng.normal(size=forces.shape) * (20.0 + 0.015 * np.abs(forces))
        inputs[:, IN.YAW_RATE] += rng.normal(0.0, 0.005, t.size)
        inputs[:, IN.LAT_ACCEL] += rng.normal(0.0, 0.05, t.size)
    inputs[:, IN.FY_FL:IN.FY_RR + 1] = np.round(inputs[:, IN.FY_FL:IN.FY_RR + 1] * 2.0) / 2.0  # DBC: 0.5 N
    return t, inputs, outputs


def run_check(params, inputs, outputs):
    """hub_check over the rows; returns the fault mask per cycle (int)."""
    state = np.zeros(N_STATE)
    masks = np.zeros(inputs.shape[0], dtype=np.int64)
    for k in range(inputs.shape[0]):
        hub_check(params, inputs[k], state, outputs[k])
        masks[k] = int(outputs[k, OUT.HUB_FAULTS])
    return masks


def first_flag_s(t, masks, wheel):
    hit = np.flatnonzero(((masks >> wheel) & 1) & (t >= FAULT_START_S))
    return t[hit[0]] - FAULT_START_S if hit.size else None


@pytest.fixture(scope="module")
def params():
    return config.default().to_params()


# ---------------------------------------------------------------- unit: healthy data is never flagged
@pytest.mark.parametrize("noisy", [False, True], ids=["clean", "noisy"])
def test_healthy_hubs_are_never_flagged(params, noisy):
    for seed in range(3 if noisy else 1):
        t, inputs, outputs = synthetic_inputs(params, noisy=noisy, seed=seed)
        assert not run_check(params, inputs, outputs).any(), seed


@pytest.mark.parametrize("case", [{"hub_gain": 1.07}, {"hub_gain": 0.93}, {"hub_lag_cycles": 1}],
                         ids=["all_hubs_+7%", "all_hubs_-7%", "hubs_one_cycle_late"])
def test_errors_shared_by_all_four_hubs_are_not_flagged(params, case):
    """A gain on all four hubs (or a mass error, a passenger: the balance cannot tell them apart) below the
    relative tolerance, and hubs sampled a period before the IMU, are no single tire's fault. Without the
    learned common gain the inner tire's 10 % of force (~35 % of the axle's) is crossed by the 7 %."""
    for seed in range(3):
        t, inputs, outputs = synthetic_inputs(params, noisy=True, seed=seed, duration_s=8.0, **case)
        masks = run_check(params, inputs, outputs)
        assert not masks.any(), (seed, t[np.flatnonzero(masks)[0]])


@pytest.mark.parametrize("case", [{"hub_gain": 1.07}, {"hub_lag_cycles": 1}], ids=["all_hubs_+7%", "late"])
@pytest.mark.parametrize("wheel", [FRONT_LEFT, REAR_RIGHT], ids=["FL", "RR"])
def test_a_one_tire_gain_is_flagged_on_top_of_shared_errors(params, case, wheel):
    t, inputs, outputs = synthetic_inputs(params, noisy=True, duration_s=8.0, **case)
    inside = (t >= FAULT_START_S + 2.0) & (t < FAULT_END_S + 2.0)
    inputs[inside, IN.FY_FL + wheel] *= 1.12
    masks = run_check(params, inputs, outputs)
    assert not masks[~inside].any() or np.flatnonzero(masks)[0] >= np.flatnonzero(inside)[0]
    hit = np.flatnonzero(((masks >> wheel) & 1) & inside)
    assert hit.size and t[hit[0]] - (FAULT_START_S + 2.0) <= DETECTION_S, hit[:1]


def test_a_car_without_hub_frames_gets_no_fault_bits(params):
    t, inputs, outputs = synthetic_inputs(params, noisy=True, hubs=False)
    assert not run_check(params, inputs, outputs).any()


# ---------------------------------------------------------------- unit: each fault kind flagged within 0.5 s
def _faulty(params, wheel, apply, duration_s=4.0):
    t, inputs, outputs = synthetic_inputs(params, noisy=True, duration_s=duration_s)
    inside = (t >= FAULT_START_S) & (t < FAULT_END_S)
    apply(inputs, inside, wheel)
    return t, inputs, outputs


def _silent(inputs, inside, wheel):
    inputs[inside, IN.TIRE_FL_OK + wheel] = 0.0


def _stuck(inputs, inside, wheel):
    inputs[inside, IN.FY_FL + wheel] = inputs[np.flatnonzero(inside)[0], IN.FY_FL + wheel]


def _gain(inputs, inside, wheel):
    inputs[inside, IN.FY_FL + wheel] *= 1.12


def _partner_disagrees(inputs, inside, wheel):
    inputs[inside, IN.FY_FL + wheel] *= 0.7


def _offset(inputs, inside, wheel):
    inputs[inside, IN.FY_FL + wheel] += 320.0


FAULTS = {"silent": _silent, "stuck": _stuck, "gain": _gain, "partner_disagrees": _partner_disagrees,
          "offset": _offset}


@pytest.mark.parametrize("wheel", [FRONT_LEFT, REAR_RIGHT], ids=["FL", "RR"])
@pytest.mark.parametrize("kind", FAULTS)
def test_each_fault_kind_is_flagged_within_half_a_second(params, kind, wheel):
    t, inputs, outputs = _faulty(params, wheel, FAULTS[kind])
    masks = run_check(params, inputs, outputs)
    assert not masks[t < FAULT_START_S].any()
    took = first_flag_s(t, masks, wheel)
    assert took is not None and took <= DETECTION_S, (kind, took)
    other_axle = 0b1100 if wheel < 2 else 0b0011
    assert not (masks & other_axle).any(), "the healthy axle was flagged"


def test_a_flag_clears_only_after_every_check_passed_for_the_hold_time(params):
    t, inputs, outputs = _faulty(params, FRONT_LEFT, _stuck, duration_s=6.5)
    masks = run_check(params, inputs, outputs)
    assert not masks[-1], "never cleared"
    flagged = np.flatnonzero(masks & 1)
    cleared_at = t[flagged[-1]] + params[P.DT]
    assert FAULT_END_S + params[P.HUB_CHECK_HOLD] <= cleared_at < FAULT_END_S + params[P.HUB_CHECK_HOLD] + 0.3


def test_a_stuck_tire_whose_partner_is_stuck_too_is_not_called_stuck(params):
    """Both F_y frozen (a car at rest, or both hubs quantised to the same value): no partner that changes."""
    t, inputs, outputs = synthetic_inputs(params)
    inputs[:, IN.FY_FL:IN.FY_RR + 1] = 0.0
    inputs[:, IN.LAT_ACCEL] = 0.0
    inputs[:, IN.YAW_RATE] = 0.0
    assert not run_check(params, inputs, outputs).any()


# ---------------------------------------------------------------- end to end: the issue 11 target
E2E_FAULTS = {
    "silent": ("silence:TIRE_FL:2-4", FRONT_LEFT),
    "stuck": ("freeze:TIRE_FL:2-4:signal=FY", FRONT_LEFT),
    "stuck_at_zero": ("freeze:TIRE_FL:2-4:signal=FY,value=0", FRONT_LEFT),
    "gain": ("gain:TIRE_FL:2-4:signal=FY,value=1.15", FRONT_LEFT),
    "offset": ("bias:TIRE_FL:2-4:signal=FY,value=400", FRONT_LEFT),
    "partner_disagrees": ("gain:TIRE_FR:2-4:signal=FY,value=0.7", FRONT_RIGHT),
    "rear_offset": ("bias:TIRE_RL:2-4:signal=FY,value=-400", REAR_LEFT),
}


def lane_change_90(faults=()):
    cfg = config.default().with_mode("robust")
    sim = firmware_sim.simulate("lane_change", speed_kmh=90.0, seed=0, faults=list(faults))
    result = replay.replay_frames(logio.frames_from_messages(sim.frames, expected_dlc=replay.input_lengths()), cfg)
    return sim, result


def source_switch_jumps(outputs):
    """Relative change of each published C at every cycle where an axle's force source changes."""
    sources = outputs[:, [OUT.FRONT_SOURCE, OUT.REAR_SOURCE]]
    switches = np.flatnonzero(np.any(np.diff(sources, axis=0) != 0.0, axis=1)) + 1
    switches = switches[sources[switches - 1].min(axis=1) != float(ForceSource.HELD)]  # not the cold start
    jumps = [abs(outputs[k, slot] / outputs[k - 1, slot] - 1.0) for k in switches for slot in (OUT.CF, OUT.CR)]
    return switches, jumps


@pytest.mark.slow
def test_healthy_lane_change_has_no_fault_bits():
    _, result = lane_change_90()
    assert not result.outputs[:, OUT.HUB_FAULTS].any()


@pytest.mark.slow
@pytest.mark.parametrize("kind", E2E_FAULTS)
def test_hub_fault_mid_manoeuvre(kind):
    spec, wheel = E2E_FAULTS[kind]
    sim, result = lane_change_90([spec])
    t = result.cycle_times - result.cycle_times[0]
    masks = result.outputs[:, OUT.HUB_FAULTS].astype(np.int64)
    assert not masks[t < FAULT_START_S].any()
    took = first_flag_s(t, masks, wheel)
    assert took is not None and took <= DETECTION_S, f"{kind}: flagged after {took} s"
    beta = metrics.evaluate(sim.truth, result.estimates())["beta"]
    assert beta["rms_deg"] <= BETA_RMS_DEG, beta
    switches, jumps = source_switch_jumps(result.outputs)
    assert len(switches) >= 1, f"{kind}: the axle never left its hubs"
    assert max(jumps) <= C_JUMP, [(round(t[k], 2), j) for k, j in zip(np.repeat(switches, 2), jumps)]
