"""The fault catalogue on python-can's virtual bus: each fault drives the real loop, and each test checks the
EST_STATUS bits on the bus, the validity flags, and that every cycle still sent 4 healthy frames (no NaN)."""
from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import can
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from estimator import config
from estimator.core import Estimator
from estimator.kernels.slots import IN, OUT
from framekit import ID, INPUT_NAMES, InputFrames, cornering_values, with_crc
import loopkit
from loopkit import VirtualCar, assert_healthy_outputs, bit, messages, run_simulation, status_of
from test_bus_native import NativeLinkCar

PAPER = config.default().with_mode("paper")  # validity logic of the paper mode: all three valid on this traffic
WARM = 150  # cycles of clean cornering before a fault (all outputs valid by then in both modes)


@pytest.fixture(params=["python-can", "native"])
def link(request, monkeypatch):
    """The fault catalogue runs on both links: python-can's virtual bus, and the native SocketCAN link on a
    loopback stand-in for the interface (tests/test_bus_native.py; on a real vcan0 in tests/vcan)."""
    if request.param == "native":
        monkeypatch.setattr(sys.modules[__name__], "VirtualCar", NativeLinkCar)
        monkeypatch.setattr(loopkit, "VirtualCar", NativeLinkCar)
    return request.param


@pytest.fixture(params=["paper", "robust"])
def cfg(request):
    """The fault catalogue runs in the paper mode and in the default (robust) mode."""
    return config.default().with_mode(request.param)


def _flags_without(cfg, name):
    """(CF_VALID, CR_VALID, BETA_VALID) while input `name` is lost. Paper mode: every output needs every tire
    force, the steering and the IMU. Robust mode (hub_force_sensors = auto): a silent hub's axle force comes
    from the model, so a lost tire message keeps every output; the steering and the IMU are needed by all."""
    if cfg.estimator.mode == "robust" and name.startswith("TIRE_"):
        return (1, 1, 1)
    return (0, 0, 0)


def _car_with(fault, cfg=PAPER, **kwargs) -> VirtualCar:
    """A car whose traffic is clean cornering, passed through fault(car, cycle, frames) -> frames."""
    car = VirtualCar(cfg, **kwargs)

    def traffic(cycle, t):
        values = cornering_values(25.0, 40.0, cycle * cfg.period_s)
        frames = [(name, values[name]) for name in INPUT_NAMES]
        return fault(car, cycle, frames)
    car.traffic = traffic
    return car


def _clean(car, frames):
    return messages(car.kit.frame(name, values) for name, values in frames)


def _replace(name, make):
    """Fault: message `name` is built by make(car, values) -> can.Message or None (silent) in the fault window."""
    def fault_in(window):
        def fault(car, cycle, frames):
            out = []
            for message_name, values in frames:
                if message_name == name and cycle in window:
                    message = make(car, values)
                    if message is not None:
                        out.append(message)
                else:
                    out.extend(_clean(car, [(message_name, values)]))
            return out
        return fault
    return fault_in


def _valid_flags(record):
    d = record.decoded
    return d["EST_STIFFNESS"]["CF_VALID"], d["EST_STIFFNESS"]["CR_VALID"], d["EST_SIDESLIP"]["BETA_VALID"]


def test_clean_traffic_has_no_status_bits(link, cfg):
    records = _car_with(lambda car, cycle, frames: _clean(car, frames), cfg=cfg).run(WARM + 50)
    assert_healthy_outputs(records)
    status = status_of(records[-1])
    assert (status["TIMEOUT_MASK"], status["INVALID_MASK"], status["E2E_ERRORS"], status["BUS_ERRORS"],
            status["BUS_FAULT"]) == (0, 0, 0, 0, 0)
    assert _valid_flags(records[-1]) == (1, 1, 1)
    assert status_of(records[0])["TIMEOUT_MASK"] == 0  # the first cycle already had every message


def test_wrong_dlc_is_rejected_and_five_in_a_row_make_the_input_invalid(link, cfg):
    def short(car, values):
        _, data = car.kit.frame("IMU", values)
        return can.Message(arbitration_id=ID["IMU"], data=data[:6], is_extended_id=False)
    records = _car_with(_replace("IMU", short)(range(WARM, WARM + 8)), cfg=cfg).run(WARM + 40)
    assert_healthy_outputs(records)
    assert status_of(records[WARM])["E2E_ERRORS"] == 1
    assert status_of(records[WARM])["INVALID_MASK"] == 0
    assert status_of(records[WARM + 3])["INVALID_MASK"] == 0
    assert status_of(records[WARM + 4])["INVALID_MASK"] == bit("IMU")  # the 5th bad frame in a row
    assert _valid_flags(records[WARM + 6]) == (0, 0, 0)
    assert status_of(records[WARM + 8])["INVALID_MASK"] == 0  # the first good frame clears it
    assert status_of(records[WARM + 8])["TIMEOUT_MASK"] == 0
    assert status_of(records[-1])["E2E_ERRORS"] == 8
    assert records[-1].status["dlc_errors"] == 8


def test_unknown_and_extended_ids_are_filtered_out(link, cfg):
    def fault(car, cycle, frames):
        extra = [can.Message(arbitration_id=0x555, data=bytes(8), is_extended_id=False),
                 can.Message(arbitration_id=ID["IMU"], data=bytes(8), is_extended_id=True),
                 can.Message(arbitration_id=0x7FF, data=b"\x01", is_extended_id=False)]
        return _clean(car, frames) + extra
    records = _car_with(fault, cfg=cfg).run(100)
    assert_healthy_outputs(records)
    status = status_of(records[-1])
    assert (status["E2E_ERRORS"], status["TIMEOUT_MASK"], status["INVALID_MASK"]) == (0, 0, 0)
    assert records[-1].status["accepted_frames"] == 100 * len(INPUT_NAMES)
    assert records[-1].status["unknown_frames"] == 0  # never reached the estimator (the link filters)


def test_unknown_ids_reaching_the_core_are_counted_and_ignored(cfg):
    estimator = Estimator(cfg)
    kit = InputFrames()
    for fid, data in kit.all(cornering_values(25.0, 40.0, 0.0)):
        estimator.handle_frame(0.0, fid, data)
    estimator.handle_frame(0.0, 0x555, bytes(8))
    estimator.handle_frame(0.0, ID["IMU"], bytes(8), is_extended=True)
    estimator.handle_frame(0.0, 0x1FFFFFFF, bytes(8), is_extended=True)
    estimator.handle_frame(0.0, ID["IMU"], b"", is_remote=True)
    estimator.run_cycle(0.0)
    assert estimator.status["unknown_frames"] == 4
    assert estimator.status["e2e_errors"] == 0 and estimator.status["timeout_mask"] == 0


def test_can_fd_frame_on_an_input_id_is_rejected(link, cfg):
    def fd(car, values):
        _, data = car.kit.frame("STEERING", values)
        return can.Message(arbitration_id=ID["STEERING"], data=data, is_extended_id=False, is_fd=True)
    records = _car_with(_replace("STEERING", fd)(range(WARM, WARM + 2)), cfg=cfg).run(WARM + 20)
    assert_healthy_outputs(records)
    assert status_of(records[WARM + 1])["E2E_ERRORS"] == 2
    assert status_of(records[WARM + 1])["INVALID_MASK"] == 0
    assert status_of(records[WARM + 1])["TIMEOUT_MASK"] == 0  # 20 ms old: not yet timed out
    assert records[-1].status["fd_frames"] == 2
    # the two unreadable frames used up two counter values: the next classic frame is in sequence
    assert records[-1].status["counter_errors"] == 0
    assert status_of(records[-1])["E2E_ERRORS"] == 2
    assert status_of(records[-1])["TIMEOUT_MASK"] == 0


def test_error_frames_and_bus_off_are_counted_as_bus_errors(link, cfg):
    def fault(car, cycle, frames):
        extra = []
        if cycle in (WARM, WARM + 1, WARM + 2):
            extra.append(can.Message(arbitration_id=0x004, is_error_frame=True, data=bytes(8)))  # controller
        if cycle == WARM + 3:
            extra.append(can.Message(arbitration_id=0x040, is_error_frame=True, data=bytes(8)))  # bus-off
        return _clean(car, frames) + extra
    records = _car_with(fault, cfg=cfg).run(WARM + 10)
    assert_healthy_outputs(records)
    assert status_of(records[WARM - 1])["BUS_ERRORS"] == 0
    assert status_of(records[WARM + 2])["BUS_ERRORS"] == 3
    assert status_of(records[-1])["BUS_ERRORS"] == 4
    assert records[-1].status["bus_off"] == 1
    assert (status_of(records[-1])["E2E_ERRORS"], status_of(records[-1])["TIMEOUT_MASK"]) == (0, 0)


def test_bad_crc_is_rejected_counted_and_invalidates_after_five(link, cfg):
    def bad_crc(car, values):
        _, data = car.kit.frame("TIRE_FR", values)
        return can.Message(arbitration_id=ID["TIRE_FR"], data=bytes([data[0] ^ 0x5A]) + data[1:],
                           is_extended_id=False)
    window = [WARM] + list(range(WARM + 10, WARM + 17))
    records = _car_with(_replace("TIRE_FR", bad_crc)(window), cfg=cfg).run(WARM + 40)
    assert_healthy_outputs(records)
    assert status_of(records[WARM])["E2E_ERRORS"] == 1
    assert status_of(records[WARM + 1])["INVALID_MASK"] == 0
    assert status_of(records[WARM + 1])["TIMEOUT_MASK"] == 0
    assert status_of(records[WARM + 14])["INVALID_MASK"] == bit("TIRE_FR")
    assert _valid_flags(records[WARM + 15]) == _flags_without(cfg, "TIRE_FR")
    assert status_of(records[WARM + 18])["INVALID_MASK"] == 0
    assert status_of(records[-1])["E2E_ERRORS"] == 8
    assert records[-1].status["crc_errors"] == 8


def test_stuck_counter_is_rejected_and_invalidates_after_five(link, cfg):
    def stuck(car, values):
        last = (car.kit.counters["IMU"] - 1) % 16  # repeat the last counter sent
        return messages([car.kit.frame("IMU", values, counter=last)])[0]
    records = _car_with(_replace("IMU", stuck)(range(WARM, WARM + 10)), cfg=cfg).run(WARM + 30)
    assert_healthy_outputs(records)
    assert status_of(records[WARM])["E2E_ERRORS"] == 1
    assert status_of(records[WARM + 4])["INVALID_MASK"] == bit("IMU")
    assert _valid_flags(records[WARM + 9]) == (0, 0, 0)
    assert status_of(records[WARM + 10])["INVALID_MASK"] == 0
    assert status_of(records[-1])["E2E_ERRORS"] == 10
    assert records[-1].status["counter_errors"] == 10


def test_counter_jump_rejects_one_frame_then_resyncs(link, cfg):
    def jump(car, values):
        car.kit.counters["STEERING"] = (car.kit.counters["STEERING"] + 4) % 16
        return messages([car.kit.frame("STEERING", values)])[0]
    records = _car_with(_replace("STEERING", jump)({WARM}), cfg=cfg).run(WARM + 20)
    assert_healthy_outputs(records)
    assert status_of(records[WARM])["E2E_ERRORS"] == 1
    assert status_of(records[-1])["E2E_ERRORS"] == 1  # the next frame (+1 from the jumped one) is accepted
    assert (status_of(records[-1])["INVALID_MASK"], status_of(records[-1])["TIMEOUT_MASK"]) == (0, 0)
    assert records[-1].status["counter_errors"] == 1


def test_out_of_range_lateral_force_rejects_the_frame(link, cfg):
    def too_big(car, values):
        values = dict(values, FY=16383.5)  # raw 0x7FFF: outside the DBC range [-16000, 16000] N
        return messages([car.kit.frame("TIRE_RL", values)])[0]
    records = _car_with(_replace("TIRE_RL", too_big)(range(WARM, WARM + 6)), cfg=cfg).run(WARM + 20)
    assert_healthy_outputs(records)
    assert status_of(records[WARM])["E2E_ERRORS"] == 1
    assert status_of(records[WARM + 4])["INVALID_MASK"] == bit("TIRE_RL")
    assert records[WARM + 3].inputs[IN.FY_RL] == pytest.approx(records[WARM - 1].inputs[IN.FY_RL])  # held
    assert records[-1].status["range_errors"] == 6


def test_out_of_range_torque_falls_back_to_current_and_keeps_the_frame(link, cfg):
    def no_torque(car, values):
        return messages([car.kit.frame("MOTOR_FL", dict(values, MOTOR_TORQUE=-3276.8))])[0]  # raw 0x8000
    records = _car_with(_replace("MOTOR_FL", no_torque)(range(WARM, WARM + 20)), cfg=cfg).run(WARM + 25)
    assert_healthy_outputs(records)
    during, after = records[WARM + 10], records[-1]
    assert during.inputs[IN.TORQUE_OK_FL] == 0.0 and during.inputs[IN.MOTOR_FL_OK] == 1.0
    assert during.inputs[IN.TORQUE_OK_FR] == 1.0
    assert (status_of(during)["INVALID_MASK"], status_of(during)["TIMEOUT_MASK"]) == (0, 0)
    assert status_of(during)["E2E_ERRORS"] == 11
    assert np.isfinite(during.outputs[OUT.FX_FL])
    assert after.inputs[IN.TORQUE_OK_FL] == 1.0


@pytest.mark.parametrize("name", INPUT_NAMES)
def test_each_input_silent_times_out_then_comes_back(link, name, cfg):
    records = _car_with(_replace(name, lambda car, values: None)(range(WARM, WARM + 10)), cfg=cfg).run(WARM + 20)
    assert_healthy_outputs(records)
    assert status_of(records[WARM + 1])["TIMEOUT_MASK"] == 0  # 20 ms old: still fresh
    for k in range(WARM + 4, WARM + 10):
        assert status_of(records[k])["TIMEOUT_MASK"] == bit(name), k
    assert status_of(records[WARM + 10])["TIMEOUT_MASK"] == 0  # the first frame back resyncs the counter
    assert status_of(records[-1])["E2E_ERRORS"] == 0
    if name.startswith(("TIRE", "STEERING", "IMU")):
        expected = _flags_without(cfg, name)
        for k in range(WARM + 4, WARM + 10):
            assert _valid_flags(records[k]) == expected, k
            assert status_of(records[k])["CONVERGED"] == int(all(expected))  # CONVERGED = all three valid
        for flag, (message, signal) in zip(expected, (("EST_STIFFNESS", "CF"), ("EST_STIFFNESS", "CR"),
                                                      ("EST_SIDESLIP", "BETA"))):
            if not flag:
                held = {r.decoded[message][signal] for r in records[WARM + 4:WARM + 10]}
                assert len(held) == 1, f"{signal} of an invalid input must hold its value"


def test_default_mode_without_any_wheel_speed_flags_invalid_and_holds(link):
    """All four MOTOR_* silent: v_x is unknown, so the robust filter must neither publish nor learn."""
    motors = {name for name in INPUT_NAMES if name.startswith("MOTOR")}
    silent = range(WARM, WARM + 100)

    def fault(car, cycle, frames):
        return _clean(car, [(name, values) for name, values in frames if not (name in motors and cycle in silent)])
    records = _car_with(fault, cfg=config.default()).run(WARM + 100)
    assert_healthy_outputs(records)
    during = records[WARM + 4:WARM + 100]
    for record in during:
        assert _valid_flags(record) == (0, 0, 0)
    published = {(r.decoded["EST_STIFFNESS"]["CF"], r.decoded["EST_STIFFNESS"]["CR"],
                  r.decoded["EST_SIDESLIP"]["BETA"], r.decoded["EST_SIDESLIP"]["BETA_RAW"]) for r in during}
    assert len(published) == 1, "estimates must hold while v_x is unknown"


def test_frozen_sensor_value_passes_e2e_and_stays_finite(link, cfg):
    frozen = {}

    def freeze(car, values):
        frozen.setdefault("v", dict(values))
        return messages([car.kit.frame("STEERING", frozen["v"])])[0]
    records = _car_with(_replace("STEERING", freeze)(range(WARM, WARM + 200)), cfg=cfg).run(WARM + 200)
    assert_healthy_outputs(records)
    status = status_of(records[-1])
    assert (status["E2E_ERRORS"], status["TIMEOUT_MASK"], status["INVALID_MASK"]) == (0, 0, 0)
    # the estimator used the frozen frames: its input is the value frozen at WARM, not the live steering
    frozen_rad = math.radians(frozen["v"]["STEER_WHEEL_ANGLE"])
    live_rad = [math.radians(cornering_values(25.0, 40.0, k * cfg.period_s)["STEERING"]["STEER_WHEEL_ANGLE"])
                for k in range(WARM + 1, WARM + 200)]
    used = [r.inputs[IN.STEER_WHEEL_ANGLE] for r in records[WARM + 1:WARM + 200]]
    assert used == pytest.approx([frozen_rad] * len(used), abs=1e-3)
    assert max(abs(frozen_rad - v) for v in live_rad) > 0.5  # while the live steering swept +-0.7 rad


def test_ten_times_flood_keeps_one_output_per_cycle(link, cfg):
    def flood(car, cycle, frames):
        out = []
        for _ in range(10):  # every message 10x per cycle, counters consecutive: a 1 kHz sender
            out.extend(_clean(car, frames))
        out.extend(can.Message(arbitration_id=0x600 + i, data=bytes(8), is_extended_id=False) for i in range(50))
        return out
    # the rate check (on by default) flags exactly this 10x sender and stops using it (tests/test_intrusion.py);
    # here it is off, to see the queue carry the flood
    records = _car_with(flood, cfg=cfg.with_values("estimator", intrusion_rate_factor=0.0)).run(100)
    assert_healthy_outputs(records)
    status = status_of(records[-1])
    assert (status["E2E_ERRORS"], status["TIMEOUT_MASK"], status["INVALID_MASK"]) == (0, 0, 0)
    assert records[-1].status["accepted_frames"] == 100 * 10 * len(INPUT_NAMES)
    assert records[-1].status["dropped_frames"] == 0


def test_clock_jump_forward_reanchors_the_schedule(link, cfg):
    def jump(car):
        car.t += 5.0  # e.g. a suspend: the monotonic clock is far ahead of the schedule
    car = _car_with(lambda car, cycle, frames: _clean(car, frames), events={WARM: jump}, cfg=cfg)
    records = car.run(WARM + 50)
    assert_healthy_outputs(records)
    assert car.daemon.clock_jumps == 1
    assert status_of(records[-1])["OVERRUNS"] == 0  # not 500 missed deadlines
    assert records[WARM].t - records[WARM - 1].t == pytest.approx(5.01)
    assert (status_of(records[-1])["TIMEOUT_MASK"], status_of(records[-1])["E2E_ERRORS"]) == (0, 0)


def test_clock_stepping_back_restarts_the_ages_and_a_silent_input_still_times_out(cfg):
    estimator = Estimator(cfg)
    kit = InputFrames()
    t = 50.0
    for k in range(100):
        t = 50.0 + k * 0.01
        for fid, data in kit.all(cornering_values(25.0, 40.0, k * 0.01)):
            if fid != ID["IMU"] or k < 98:
                estimator.handle_frame(t, fid, data)
        estimator.run_cycle(t)
    t = 10.0  # the clock steps back 40 s
    for k in range(10):
        for fid, data in kit.all(cornering_values(25.0, 40.0, 1.0 + k * 0.01)):
            if fid != ID["IMU"]:
                estimator.handle_frame(t + k * 0.01, fid, data)
        frames = estimator.run_cycle(t + k * 0.01)
        assert np.all(np.isfinite(estimator.outputs)) and len(frames) == 4
        if k == 0:
            assert estimator.status["timeout_mask"] == 0  # ages restarted, nothing timed out by the jump
    assert estimator.status["timeout_mask"] == bit("IMU")
    assert estimator.status["clock_jumps"] == 1 and estimator.status["e2e_errors"] == 0


def test_standstill_and_reversing_hold_and_flag_invalid(link, cfg):
    def slow(car, cycle, frames):
        if cycle >= WARM:
            speed = 0.0 if cycle < WARM + 100 else -5.0
            values = cornering_values(25.0, 40.0, cycle * 0.01)
            for wheel in ("FL", "FR", "RL", "RR"):
                values[f"MOTOR_{wheel}"]["WHEEL_SPEED"] = speed / 0.3
            frames = [(name, values[name]) for name in INPUT_NAMES]
        return _clean(car, frames)
    records = _car_with(slow, cfg=cfg).run(WARM + 200)
    assert_healthy_outputs(records)
    for record in records[WARM + 5:]:
        assert _valid_flags(record) == (0, 0, 0)
        assert record.outputs[OUT.VX] <= 0.01
    status = status_of(records[-1])
    assert (status["E2E_ERRORS"], status["TIMEOUT_MASK"], status["INVALID_MASK"]) == (0, 0, 0)


def test_firmware_sim_scripted_faults_show_in_the_status_bits(link):
    """firmware_sim's faulty_lane_change (an independent E2E sender) through the loop: each scripted fault
    (see firmware_sim.scenarios.FAULT_SCRIPT) flags its input while it lasts and clears afterwards."""
    firmware_sim = pytest.importorskip("firmware_sim")
    result = firmware_sim.simulate("faulty_lane_change", seed=0)
    car, records = run_simulation(result)
    assert_healthy_outputs(records)

    def masks(t):
        status = status_of(records[round(t / car.cfg.period_s)])
        return status["TIMEOUT_MASK"], status["INVALID_MASK"]
    assert masks(1.5) == (0, 0)
    assert masks(2.2) == (bit("IMU"), 0)  # silence 2.0-2.3 s
    assert masks(2.4) == (0, 0)
    assert masks(2.65) == (bit("TIRE_FL"), bit("TIRE_FL"))  # bad CRC 2.5-2.7 s: rejected, then invalid
    assert masks(2.8) == (0, 0)
    assert masks(3.15)[1] == bit("STEERING")  # stuck counter 3.0-3.2 s
    assert masks(3.3) == (0, 0)
    assert masks(3.58)[1] == bit("MOTOR_RR")  # wrong DLC 3.5-3.6 s
    assert masks(3.7) == (0, 0)
    assert masks(5.03)[1] == bit("MOTOR_FL")  # babbling MOTOR_FL 5.0-5.05 s repeats its counter
    # ... at 40x its DBC rate: the rate check flags it as a second sender and leaves it unused (so it times out)
    # until its 1 s rate window has forgotten the burst and the 1 s hold has passed, beyond this log's end
    assert masks(5.2) == (bit("MOTOR_FL"), bit("MOTOR_FL"))
    assert records[-1].status["rate_detections"] > 0
    assert records[-1].status["crc_errors"] == 20 and records[-1].status["dlc_errors"] == 10
    assert masks(result.truth["t"][-1] - 0.05) == (bit("MOTOR_FL"), bit("MOTOR_FL"))  # every other input clear


@pytest.mark.parametrize("mode", ["paper", "coupled", "robust"])
def test_minutes_of_straight_driving_do_not_drift(mode, straight_cruise):
    """Two minutes of firmware_sim straight cruise from a learned (restored) stiffness: no drift > 5 %."""
    result, arrays = straight_cruise
    front, rear = result.truth["cf_n_per_rad"][0], result.truth["cr_n_per_rad"][0]
    estimator = Estimator(config.default().with_mode(mode))
    estimator.restore(front, rear, (0.1 * front) ** 2, (0.1 * rear) ** 2)
    _, _, out_data, outputs = estimator.run_log(*arrays)  # the loop's kernel, on the log's clock
    assert outputs.shape[0] >= 12000 and np.all(np.isfinite(outputs))
    assert np.max(np.abs(outputs[:, OUT.CF] / front - 1.0)) <= 0.05
    assert np.max(np.abs(outputs[:, OUT.CR] / rear - 1.0)) <= 0.05
    assert np.max(np.abs(np.degrees(outputs[:, OUT.BETA]))) < 0.5
    assert estimator.status["e2e_errors"] == 0 and estimator.status["timeout_mask"] == 0


@pytest.fixture(scope="module")
def straight_cruise():
    firmware_sim = pytest.importorskip("firmware_sim")
    result = firmware_sim.simulate("straight_cruise", seed=0, duration_s=120.0)
    frames = result.frames
    data = np.zeros((len(frames), 8), dtype=np.uint8)
    for i, frame in enumerate(frames):
        data[i, :len(frame.data)] = frame.data
    arrays = (np.array([f.timestamp for f in frames]), np.array([f.arbitration_id for f in frames]),
              np.array([len(f.data) for f in frames]), data)
    return result, arrays


# ------------------------------------------------------------------ hypothesis fuzz: 10^4 cycles in all

_input_ids = st.sampled_from(sorted(ID.values()))
_random_frame = st.builds(
    lambda fid, data, ext, fd, err, remote: (fid, data, ext, fd, err, remote),
    st.one_of(_input_ids, st.integers(0, 0x7FF), st.integers(0, 0x1FFFFFFF)),
    st.binary(min_size=0, max_size=8), st.booleans(), st.booleans(), st.booleans(), st.booleans())


def _fuzz_message(fid, data, ext, fd, err, remote):
    if fid > 0x7FF:
        ext = True
    if remote:
        return can.Message(arbitration_id=fid, is_extended_id=ext, is_remote_frame=True, dlc=len(data))
    return can.Message(arbitration_id=fid, data=data, is_extended_id=ext, is_fd=fd, is_error_frame=err)


@settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                                                  HealthCheck.function_scoped_fixture])
@given(junk=st.lists(st.tuples(st.integers(0, 999), st.lists(_random_frame, min_size=1, max_size=20)),
                     min_size=1, max_size=60),
       crc_valid_junk=st.lists(st.tuples(st.integers(0, 999), st.sampled_from(INPUT_NAMES),
                                         st.binary(min_size=8, max_size=8)), max_size=30))
def test_fuzz_random_frames_among_valid_traffic_never_crash_or_emit_nan(link, junk, crc_valid_junk):
    """1000 cycles per example x 10 examples: random IDs/DLCs/payloads/flags, plus random payloads with a
    valid CRC on input IDs (so they get past the CRC into the counter and range checks)."""
    by_cycle: dict[int, list[can.Message]] = {}
    for cycle, frames in junk:
        by_cycle.setdefault(cycle, []).extend(_fuzz_message(*f) for f in frames)
    for cycle, name, payload in crc_valid_junk:
        by_cycle.setdefault(cycle, []).append(can.Message(arbitration_id=ID[name], data=with_crc(ID[name], payload),
                                                          is_extended_id=False))

    def fault(car, cycle, frames):
        return _clean(car, frames) + by_cycle.get(cycle, [])
    car = _car_with(fault, cfg=config.default())
    records = car.run(1000)
    assert len(records) == 1000
    assert_healthy_outputs(records)
    assert car.daemon.cycle_exceptions == 0


# ------------------------------------------------------------------ process-level faults

def _estimator(*args, env=None, **kwargs):
    return subprocess.Popen([sys.executable, "-m", "estimator", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=dict(os.environ, **(env or {})), **kwargs)


def notify_socket(tmp_path: Path) -> tuple[socket.socket, str]:
    """A real sd_notify datagram socket, as systemd would pass in $NOTIFY_SOCKET."""
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    path = str(tmp_path / "notify.sock")
    sock.bind(path)
    sock.settimeout(90)
    return sock, path


def wait_for(sock: socket.socket, key: str) -> list[str]:
    """Datagrams until one carries key (raises socket.timeout after the socket's timeout)."""
    seen = []
    while True:
        seen.append(sock.recv(4096).decode())
        if key in seen[-1].splitlines() or any(line.startswith(key) for line in seen[-1].splitlines()):
            return seen


def _prior(path: Path, front=41000.0, rear=52000.0):
    path.write_text(json.dumps({"format": "ev-state-estimator/learned-stiffness", "version": 1,
                                "saved_unix_s": 0.0, "front_stiffness_n_per_rad": front,
                                "rear_stiffness_n_per_rad": rear, "front_variance_n2_per_rad2": 4.0e6,
                                "rear_variance_n2_per_rad2": 9.0e6}))


def _config_file(tmp_path: Path, state: Path, save_interval_s: float = 60.0) -> Path:
    path = tmp_path / "estimator.toml"
    path.write_text(config.vehicle_table() + f'[estimator]\nstate_file = "{state}"\nsave_interval_s = {save_interval_s}\n')
    return path


@pytest.mark.parametrize("content", ["{not json", json.dumps({"format": "someone-else", "version": 1}),
                                     json.dumps({"format": "ev-state-estimator/learned-stiffness", "version": 1,
                                                 "front_stiffness_n_per_rad": float("nan")})[:-1] + "}",
                                     "\x00\xff" * 40])
def test_corrupt_or_foreign_state_file_is_logged_and_ignored(tmp_path, content):
    state = tmp_path / "state.json"
    state.write_text(content, errors="surrogateescape")
    process = _estimator("run", "--config", str(_config_file(tmp_path, state)), "--interface", "virtual",
                         "--channel", "corrupt", "--cycles", "20")
    _, stderr = process.communicate(timeout=120)
    assert process.returncode == 0, stderr
    assert "ignoring saved state" in stderr and "starting fresh" in stderr
    assert "Traceback" not in stderr


def test_sigterm_during_state_writes_leaves_a_whole_file(tmp_path):
    """Saving every 1 ms in the background while SIGTERM lands: the file is always complete, no temp left."""
    state = tmp_path / "state.json"
    _prior(state)
    cfg = _config_file(tmp_path, state, save_interval_s=0.001)
    sock, address = notify_socket(tmp_path)
    for delay in (0.0, 0.13, 0.31):
        process = _estimator("run", "--config", str(cfg), "--interface", "virtual", "--channel", "sigterm",
                             env={"NOTIFY_SOCKET": address})
        wait_for(sock, "READY=1")
        time.sleep(delay)
        process.send_signal(signal.SIGTERM)
        _, stderr = process.communicate(timeout=60)
        assert process.returncode == 0, stderr
        assert "STOPPING=1" in "".join(wait_for(sock, "STOPPING=1"))
        document = json.loads(state.read_text())
        assert document["saved_unix_s"] > 0.0  # rewritten by the daemon, not the prior written above
        assert document["front_stiffness_n_per_rad"] == pytest.approx(41000.0)
        assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")], list(tmp_path.iterdir())


def test_sigkill_during_state_writes_never_tears_the_file(tmp_path):
    state = tmp_path / "state.json"
    _prior(state)
    cfg = _config_file(tmp_path, state, save_interval_s=0.001)
    sock, address = notify_socket(tmp_path)
    process = _estimator("run", "--config", str(cfg), "--interface", "virtual", "--channel", "sigkill",
                         env={"NOTIFY_SOCKET": address})
    wait_for(sock, "READY=1")
    time.sleep(0.2)
    process.kill()
    process.communicate(timeout=60)
    assert json.loads(state.read_text())["rear_stiffness_n_per_rad"] == pytest.approx(52000.0)


@pytest.mark.parametrize("text, expected", [
    ("[estimator]\nrate_hz = 0.0\n", "[estimator] rate_hz: expected a number > 0, got 0.0"),
    ("[can]\nport = 1\n", "[can] port: unknown key"),
])
def test_bad_config_key_or_value_exits_2_with_one_line(tmp_path, text, expected):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    process = _estimator("run", "--config", str(path), "--interface", "virtual")
    stdout, stderr = process.communicate(timeout=120)
    assert process.returncode == 2
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and expected in lines[0], stderr
