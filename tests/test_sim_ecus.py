"""Simulated ECUs: DBC layout, E2E protection, sensor models, latency and fault injection, checked by
decoding frames with cantools (independent of the simulator's own packer) against the ground truth."""
from __future__ import annotations

import math
from collections import defaultdict
from pathlib import Path

import can
import cantools
import numpy as np
import pytest
from cantools.autosar.end_to_end import compute_profile2_crc

from firmware_sim import simulate, write_log
from firmware_sim.dbc import vehicle_dbc_path
from firmware_sim.errors import FaultSpecError
from firmware_sim.faults import Fault, parse_fault

ROOT = Path(__file__).resolve().parent.parent
DATA = Path(__file__).resolve().parent / "data"
DB = cantools.database.load_file(str(ROOT / "dbc" / "vehicle.dbc"))
LATENCY_S = 0.002  # default.toml [sensors] latency_s (jitter up to 0.2 ms on top)


def crc_ok(msg: can.Message) -> bool:
    return len(msg.data) == 8 and msg.data[0] == compute_profile2_crc(bytes(msg.data), msg.arbitration_id & 0xFF)


def decoded(frames, name):
    """(timestamps, dict of signal arrays) of one message, decoded by cantools."""
    fid = DB.get_message_by_name(name).frame_id
    sel = [m for m in frames if m.arbitration_id == fid]
    ts = np.array([m.timestamp for m in sel])
    rows = [DB.decode_message(fid, bytes(m.data), decode_choices=False, scaling=True) for m in sel]
    return ts, {k: np.array([r[k] for r in rows], dtype=float) for k in rows[0]}


def truth_at(truth, key, t):
    return np.interp(t, truth["t"], truth[key])


def test_dbc_is_found_in_the_checkout():
    assert vehicle_dbc_path() == ROOT / "dbc" / "vehicle.dbc"


def test_shipped_log_decodes_with_valid_e2e_and_rates():
    path = DATA / "lane_change_90.log"
    frames = list(can.LogReader(str(path)))
    assert frames, path
    stamps = np.array([m.timestamp for m in frames])
    assert stamps[0] >= 0.0 and np.all(np.diff(stamps) >= 0)
    by_id = defaultdict(list)
    for m in frames:
        DB.decode_message(m.arbitration_id, bytes(m.data))  # raises on an unknown id or bad length
        assert crc_ok(m), m
        by_id[m.arbitration_id].append(m)
    assert set(by_id) == {msg.frame_id for msg in DB.messages}
    duration = stamps[-1]
    for fid, msgs in by_id.items():
        cycle = DB.get_message_by_frame_id(fid).cycle_time / 1000.0
        assert len(msgs) == pytest.approx(duration / cycle, abs=2)
        counters = np.array([m.data[1] & 0x0F for m in msgs])
        assert np.all(np.diff(counters) % 16 == 1)
        gaps = np.diff([m.timestamp for m in msgs])
        assert gaps == pytest.approx(cycle, abs=2.5e-4)  # own rate, latency jitter <= 0.2 ms


@pytest.fixture(scope="module")
def cruise():
    return simulate("straight_cruise", duration_s=20.0, seed=11)


@pytest.fixture(scope="module")
def lane():
    return simulate("lane_change", speed_kmh=90.0, seed=12)


def test_gyro_and_steering_noise_levels(cruise):
    ts, sig = decoded(cruise.frames, "IMU")
    yaw = np.radians(sig["YAW_RATE"])
    assert np.std(yaw) == pytest.approx(0.005, rel=0.1)
    assert abs(np.mean(yaw)) < 0.0005
    ts, sig = decoded(cruise.frames, "STEERING")
    road_wheel = np.radians(sig["STEER_WHEEL_ANGLE"]) / 16.0
    assert np.std(road_wheel) == pytest.approx(0.001, rel=0.1)
    ts, sig = decoded(cruise.frames, "TIRE_FL")
    assert np.std(sig["FY"]) == pytest.approx(20.0, rel=0.1)  # 1.5 % of ~0 N + 20 N


def test_signals_track_truth_with_latency(lane):
    tr = lane.truth
    ts, sig = decoded(lane.frames, "STEERING")
    sample_t = ts - LATENCY_S - 0.0001
    err = np.radians(sig["STEER_WHEEL_ANGLE"]) / 16.0 - truth_at(tr, "steer_rad", sample_t)
    assert np.std(err) == pytest.approx(0.001, rel=0.15) and abs(np.mean(err)) < 2e-4
    ts, sig = decoded(lane.frames, "IMU")
    sample_t = ts - LATENCY_S - 0.0001
    err = np.radians(sig["YAW_RATE"]) - np.radians(truth_at(tr, "yaw_rate_deg_s", sample_t))
    assert np.std(err) == pytest.approx(0.005, rel=0.15)
    err = sig["LAT_ACCEL"] - truth_at(tr, "ay_imu_mps2", sample_t)  # the IMU on the sprung mass, tilted by roll
    assert np.std(err) < 0.1
    ts, sig = decoded(lane.frames, "TIRE_RR")
    fy = truth_at(tr, "fy_rr_n", ts - LATENCY_S - 0.0001)
    rel = (sig["FY"] - fy) / (0.015 * np.abs(fy) + 20.0)
    assert np.std(rel) == pytest.approx(1.0, rel=0.2)
    fz = truth_at(tr, "fz_rr_n", ts - LATENCY_S - 0.0001)
    assert np.std((sig["FZ"] - fz) / (0.01 * fz + 20.0)) == pytest.approx(1.0, rel=0.2)
    ts, sig = decoded(lane.frames, "MOTOR_FL")
    omega = truth_at(tr, "omega_fl_rad_s", ts - LATENCY_S)
    assert np.std(sig["WHEEL_SPEED"] - omega) == pytest.approx(0.02, rel=0.3)  # noise + DBC resolution
    assert np.mean(omega) == pytest.approx(25.0 / 0.30, rel=0.01)
    assert sig["MOTOR_CURRENT"] == pytest.approx(sig["MOTOR_TORQUE"] / 2.0, abs=3.0)  # k_t = 2 N m/A
    # quantisation by the DBC scaling: every decoded value is a multiple of the signal's scale
    raw = decoded(lane.frames, "IMU")[1]["YAW_RATE"] / 0.005
    assert np.allclose(raw, np.round(raw), atol=1e-6)


def test_a_frame_sampled_at_t_arrives_after_the_latency(lane):
    ts, sig = decoded(lane.frames, "STEERING")
    truth_t, steer = lane.truth["t"], lane.truth["steer_rad"]
    first_truth = truth_t[np.argmax(np.abs(steer) > 0.004)]
    first_frame = ts[np.argmax(np.abs(np.radians(sig["STEER_WHEEL_ANGLE"]) / 16.0) > 0.008)]
    assert first_frame > first_truth + LATENCY_S


def test_gyro_bias_and_force_gain_options():
    res = simulate("straight_cruise", duration_s=10.0, gyro_bias_rad_s=0.01, force_gain_error=0.1, seed=2)
    _, sig = decoded(res.frames, "IMU")
    assert np.mean(np.radians(sig["YAW_RATE"])) == pytest.approx(0.01, abs=0.0005)
    lane = simulate("lane_change", force_gain_error=0.1, seed=2)
    ts, sig = decoded(lane.frames, "TIRE_FL")
    fy = truth_at(lane.truth, "fy_fl_n", ts - LATENCY_S)
    big = np.abs(fy) > 1500
    assert np.median(sig["FY"][big] / fy[big]) == pytest.approx(1.1, abs=0.02)


def test_same_seed_same_bytes_other_seed_differs(tmp_path):
    paths = []
    for k, seed in enumerate((5, 5, 6)):
        res = simulate("lane_change", speed_kmh=60.0, seed=seed, duration_s=3.0)
        paths.append(tmp_path / f"run{k}.log")
        write_log(paths[-1], res.frames)
    assert paths[0].read_bytes() == paths[1].read_bytes()
    assert paths[0].read_bytes() != paths[2].read_bytes()


def _window(frames, name, t0, t1):
    fid = DB.get_message_by_name(name).frame_id
    mine = [m for m in frames if m.arbitration_id == fid]
    inside = [m for m in mine if t0 + LATENCY_S <= m.timestamp < t1 + LATENCY_S]
    outside = [m for m in mine if m.timestamp < t0 or m.timestamp > t1 + 0.003]
    return mine, inside, outside


def test_fault_injection_each_kind():
    faults = ["silence:IMU:2-3", "drop:TIRE_RL:1-4:p=0.5", "freeze:TIRE_FL:2-3", "stuck_counter:MOTOR_RR:2-3",
              "bad_crc:STEERING:2-2.5", "wrong_dlc:TIRE_FR:2-2.5:dlc=4", "bias:MOTOR_RL:3-4:signal=MOTOR_TORQUE,value=50",
              Fault("gain", "TIRE_RR", 3.0, 4.0, {"signal": "FY", "value": 2.0}),
              {"kind": "flood", "ecu": "MOTOR_FL", "start_s": 2.0, "end_s": 2.1, "rate_hz": 5000}]
    res = simulate("lane_change", seed=4, faults=faults)
    ref = simulate("lane_change", seed=4)
    frames = res.frames
    assert all(a.timestamp <= b.timestamp for a, b in zip(frames, frames[1:]))
    _, inside, outside = _window(frames, "IMU", 2.0, 3.0)
    assert not inside and outside
    mine, inside, _ = _window(frames, "TIRE_RL", 1.0, 4.0)
    assert 0.3 < len(inside) / 300 < 0.7
    assert all(crc_ok(m) for m in mine)
    _, inside, _ = _window(frames, "TIRE_FL", 2.0, 3.0)
    assert len({bytes(m.data[2:]) for m in inside}) == 1 and all(crc_ok(m) for m in inside)
    _, inside, outside = _window(frames, "MOTOR_RR", 2.0, 3.0)
    assert len({m.data[1] & 0xF for m in inside}) == 1 and all(crc_ok(m) for m in inside)
    _, inside, outside = _window(frames, "STEERING", 2.0, 2.5)
    assert inside and not any(crc_ok(m) for m in inside) and all(crc_ok(m) for m in outside)
    _, inside, outside = _window(frames, "TIRE_FR", 2.0, 2.5)
    assert inside and all(len(m.data) == 4 for m in inside) and all(len(m.data) == 8 for m in outside)
    t_rl, biased = decoded(frames, "MOTOR_RL")
    t_ref, clean = decoded(ref.frames, "MOTOR_RL")
    win = (t_rl > 3.01) & (t_rl < 3.99)
    assert np.mean(biased["MOTOR_TORQUE"][win] - clean["MOTOR_TORQUE"][win]) == pytest.approx(50.0, abs=0.2)
    t_rr, gained = decoded(frames, "TIRE_RR")
    _, clean = decoded(ref.frames, "TIRE_RR")
    win = (t_rr > 3.01) & (t_rr < 3.99) & (np.abs(clean["FY"]) > 200)
    assert np.median(gained["FY"][win] / clean["FY"][win]) == pytest.approx(2.0, rel=0.01)
    mine, inside, _ = _window(frames, "MOTOR_FL", 2.0, 2.1)
    assert len(inside) > 400 and all(crc_ok(m) for m in inside)
    # faults outside their window change nothing: frames before t = 1 s are identical to the clean run
    early = [(m.timestamp, m.arbitration_id, bytes(m.data)) for m in frames if m.timestamp < 0.99]
    early_ref = [(m.timestamp, m.arbitration_id, bytes(m.data)) for m in ref.frames if m.timestamp < 0.99]
    assert early == early_ref


def test_bad_fault_specs_are_named():
    with pytest.raises(FaultSpecError, match="NOPE"):
        simulate("lane_change", duration_s=1.0, faults=["silence:NOPE:0-1"])
    with pytest.raises(FaultSpecError, match="SPEED"):
        simulate("lane_change", duration_s=1.0, faults=["bias:IMU:0-1:signal=SPEED,value=1"])
    with pytest.raises(FaultSpecError, match="melt"):
        parse_fault("melt:IMU:0-1")
    with pytest.raises(FaultSpecError, match="start-end"):
        parse_fault("silence:IMU:5")
    assert parse_fault("drop:TIRE_FL::p=0.25") == Fault("drop", "TIRE_FL", 0.0, math.inf, {"p": 0.25})


def test_installed_dbc_route_and_no_estimator_import():
    code = ("import sys, firmware_sim\n"
            "from firmware_sim.dbc import installed_vehicle_dbc\n"
            "firmware_sim.simulate('lane_change', duration_s=0.2)\n"
            "p = installed_vehicle_dbc()\n"
            "assert p is not None and p.read_bytes() == open(sys.argv[1], 'rb').read(), p\n"
            "bad = [m for m in sys.modules if m == 'estimator' or m.startswith('estimator.')]\n"
            "assert not bad, bad\n")
    import subprocess
    import sys
    proc = subprocess.run([sys.executable, "-c", code, str(ROOT / "dbc" / "vehicle.dbc")], capture_output=True,
                          text=True, timeout=120, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr


def test_scripted_faults_of_the_faulty_lane_change():
    res = simulate("faulty_lane_change", seed=1)
    _, inside, outside = _window(res.frames, "IMU", 2.0, 2.3)
    assert not inside and outside
    _, inside, outside = _window(res.frames, "TIRE_FL", 2.5, 2.7)
    assert inside and not any(crc_ok(m) for m in inside) and all(crc_ok(m) for m in outside)
    _, inside, _ = _window(res.frames, "MOTOR_RR", 3.5, 3.6)
    assert inside and all(len(m.data) == 6 for m in inside)


def test_sensor_offsets_drift_and_latency():
    sensor = {"ay_offset_mps2": 0.2, "ax_offset_mps2": -0.1, "steer_offset_rad": 0.002, "gyro_drift_rad_s2": 0.001}
    res = simulate("straight_cruise", duration_s=10.0, sensor=sensor, seed=2)
    ts, imu = decoded(res.frames, "IMU")
    assert np.mean(imu["LAT_ACCEL"]) == pytest.approx(0.2, abs=0.01)
    assert np.mean(imu["LONG_ACCEL"]) == pytest.approx(-0.1, abs=0.02)
    late = ts > 9.0
    assert np.mean(np.radians(imu["YAW_RATE"][late])) == pytest.approx(0.0095, abs=0.001)  # 0.001 rad/s per s
    _, steering = decoded(res.frames, "STEERING")
    assert np.mean(np.radians(steering["STEER_WHEEL_ANGLE"]) / 16.0) == pytest.approx(0.002, abs=0.0002)
    with pytest.raises(Exception, match="no_such"):
        simulate("lane_change", duration_s=0.5, sensor={"no_such": 1.0})
    # IMU latency of 3 cycles (10 ms each): the same values, 30 ms later, same timestamps
    lane = simulate("lane_change", seed=1)
    late_run = simulate("lane_change", seed=1, sensor={"imu_delay_cycles": 3})
    t0, a = decoded(lane.frames, "IMU")
    t1, b = decoded(late_run.frames, "IMU")
    assert np.array_equal(t0, t1)
    lag = [np.mean(np.abs(b["YAW_RATE"][k:] - a["YAW_RATE"][: len(a["YAW_RATE"]) - k])) for k in range(6)]
    assert int(np.argmin(lag)) == 3
    _, s0 = decoded(lane.frames, "STEERING")
    _, s1 = decoded(late_run.frames, "STEERING")
    assert np.array_equal(s0["STEER_WHEEL_ANGLE"], s1["STEER_WHEEL_ANGLE"])  # only the IMU is late


def test_drift_and_delay_faults_in_their_window():
    ref = simulate("lane_change", seed=3)
    res = simulate("lane_change", seed=3, faults=["drift:IMU:2-4:signal=LAT_ACCEL,value=0.5",
                                                  "delay:STEERING:2-4:cycles=2"])
    t, a = decoded(ref.frames, "IMU")
    _, b = decoded(res.frames, "IMU")
    diff = b["LAT_ACCEL"] - a["LAT_ACCEL"]
    inside = (t > 2.0 + LATENCY_S + 0.001) & (t < 4.0)
    assert np.allclose(diff[inside], 0.5 * (t[inside] - LATENCY_S - 2.0), atol=0.003)
    assert np.all(diff[(t < 2.0) | (t > 4.01)] == 0.0)
    ts, s0 = decoded(ref.frames, "STEERING")
    _, s1 = decoded(res.frames, "STEERING")
    inside = np.flatnonzero((ts > 2.05) & (ts < 3.9))
    lag = [np.mean(np.abs(s1["STEER_WHEEL_ANGLE"][inside] - s0["STEER_WHEEL_ANGLE"][inside - k])) for k in range(5)]
    assert int(np.argmin(lag)) == 2  # the frames carry the angle of two cycles earlier (their own noise)
    outside = np.flatnonzero((ts < 1.99) | (ts > 4.01))
    assert np.array_equal(s1["STEER_WHEEL_ANGLE"][outside], s0["STEER_WHEEL_ANGLE"][outside])
    with pytest.raises(FaultSpecError, match="cycles"):
        parse_fault("delay:IMU:0-1:cycles=1.5")


HUB_FAULTS = {  # issue 11's hub fault kinds, per tire, each with a window
    "silent": "silence:TIRE_FL:2-4",
    "stuck": "freeze:TIRE_FL:2-4:signal=FY",
    "stuck_at_zero": "freeze:TIRE_FL:2-4:signal=FY,value=0",
    "gain": "gain:TIRE_FL:2-4:signal=FY,value=1.15",
    "offset": "bias:TIRE_FL:2-4:signal=FY,value=400",
    "partner_disagrees": "gain:TIRE_FR:2-4:signal=FY,value=0.7",
    "axle_silent": "silence:TIRE_F?:2-4",
}


@pytest.mark.parametrize("kind", HUB_FAULTS)
def test_hub_faults_per_tire(kind):
    ref = simulate("lane_change", seed=5)
    res = simulate("lane_change", seed=5, faults=[HUB_FAULTS[kind]])
    for tire in ("TIRE_FL", "TIRE_FR", "TIRE_RL", "TIRE_RR"):
        mine, inside, outside = _window(res.frames, tire, 2.0, 4.0)
        ref_mine, ref_inside, ref_outside = _window(ref.frames, tire, 2.0, 4.0)
        assert all(crc_ok(m) for m in mine)  # transport always valid: the fault is in the value
        counters = [m.data[1] & 0xF for m in mine]
        assert all((b - a) % 16 in (1, 2) for a, b in zip(counters, counters[1:])) or kind.endswith("silent")
        assert [bytes(m.data) for m in outside] == [bytes(m.data) for m in ref_outside]
        hit = {"silent": ("TIRE_FL",), "axle_silent": ("TIRE_FL", "TIRE_FR"),
               "partner_disagrees": ("TIRE_FR",)}.get(kind, ("TIRE_FL",))
        if tire not in hit:
            assert [bytes(m.data) for m in inside] == [bytes(m.data) for m in ref_inside], tire
            continue
        if kind.endswith("silent"):
            assert not inside and outside
            continue
        fid = DB.get_message_by_name(tire).frame_id
        fy = np.array([DB.decode_message(fid, bytes(m.data))["FY"] for m in inside])
        fy_ref = np.array([DB.decode_message(fid, bytes(m.data))["FY"] for m in ref_inside])
        fz = np.array([DB.decode_message(fid, bytes(m.data))["FZ"] for m in inside])
        fz_ref = np.array([DB.decode_message(fid, bytes(m.data))["FZ"] for m in ref_inside])
        assert np.array_equal(fz, fz_ref)  # only FY is hit
        counters = {m.data[1] & 0xF for m in inside}
        assert len(counters) == 16  # the counter stays live
        if kind == "stuck":
            assert len(set(fy)) == 1 and np.std(fy_ref) > 100
        elif kind == "stuck_at_zero":
            assert np.all(fy == 0.0)
        elif kind == "offset":
            assert np.allclose(fy - fy_ref, 400.0, atol=0.6)
        else:
            big = np.abs(fy_ref) > 500
            factor = 1.15 if kind == "gain" else 0.7
            assert np.median(fy[big] / fy_ref[big]) == pytest.approx(factor, rel=0.005)
