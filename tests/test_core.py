"""Estimator core: frames in -> one jitted cycle -> EST_* frames out; run_log is the same path as run_cycle."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from estimator import config
from estimator.core import QUEUE_CAPACITY, Estimator
from estimator.kernels.slots import IN, OUT, WHEELS, ForceSource, Mode
from framekit import ID, INPUT_NAMES, InputFrames, cornering_values, decode_output, output_crc_ok

PAPER = config.default().with_mode("paper")


def _drive(estimator, cycles, *, t0=0.0, period=0.01, skip=(), kit=None):
    kit = kit or InputFrames()
    frames = []
    for k in range(cycles):
        t = t0 + k * period
        for fid, data in kit.all(cornering_values(25.0, 40.0, k * period)):
            if fid not in skip:
                estimator.handle_frame(t, fid, data)
        frames.append(estimator.run_cycle(t))
    return frames


def test_four_frames_per_cycle_with_counter_and_checksum():
    estimator = Estimator(config.default())
    cycles = _drive(estimator, 40)
    for k, frames in enumerate(cycles):
        assert [fid for fid, _ in frames] == [768, 769, 770, 771]
        for fid, data in frames:
            assert len(data) == 8 and output_crc_ok(fid, data)
            assert data[1] & 0xF == k % 16  # +1 mod 16 from 0
    assert np.all(np.isfinite(estimator.outputs))


def test_diag_frame_carries_the_force_sources_and_hub_faults_of_every_cycle():
    """EST_DIAG = OUT.FRONT_SOURCE, OUT.REAR_SOURCE and the OUT.HUB_FAULTS bits (FL, FR, RL, RR) of the same cycle,
    whatever the kernels decide (framekit's synthetic forces do not balance a_y: the hub check flags them)."""
    estimator = Estimator(config.default())
    kit = InputFrames()
    seen = set()
    for k in range(80):
        t = k * 0.01
        for fid, data in kit.all(cornering_values(25.0, 40.0, t)):
            if k < 40 or fid != ID["TIRE_RR"]:  # TIRE_RR silent from 0.4 s
                estimator.handle_frame(t, fid, data)
        cycle = estimator.run_cycle(t)
        diag = decode_output(*cycle[3])
        o = estimator.outputs
        assert (diag["FRONT_FORCE_SOURCE"], diag["REAR_FORCE_SOURCE"]) == (o[OUT.FRONT_SOURCE], o[OUT.REAR_SOURCE]), k
        mask = int(o[OUT.HUB_FAULTS])
        assert [diag[f"HUB_FAULT_{w}"] for w in WHEELS] == [mask >> i & 1 for i in range(4)], (k, mask)
        seen.add((diag["FRONT_FORCE_SOURCE"], diag["REAR_FORCE_SOURCE"], mask))
    assert len(seen) > 1, seen  # the frame followed the kernel's changes, not a constant
    words = {0: "held", 1: "hubs", 2: "model"}
    flagged = "+".join(w for i, w in enumerate(WHEELS) if mask >> i & 1) or "none"
    assert (f" front={words[int(o[OUT.FRONT_SOURCE])]} rear={words[int(o[OUT.REAR_SOURCE])]} hub_faults={flagged} "
            in estimator.summary())


def test_inputs_are_decoded_to_si_and_flagged_ok():
    estimator = Estimator(config.default())
    _drive(estimator, 30)
    values = cornering_values(25.0, 40.0, 29 * 0.01)
    i = estimator.inputs
    assert i[IN.STEER_WHEEL_ANGLE] == pytest.approx(math.radians(values["STEERING"]["STEER_WHEEL_ANGLE"]),
                                                    abs=math.radians(0.02))
    assert i[IN.YAW_RATE] == pytest.approx(math.radians(values["IMU"]["YAW_RATE"]), abs=math.radians(0.005))
    assert i[IN.WHEEL_SPEED_RR] == pytest.approx(25.0 / 0.3, abs=0.01)
    assert i[IN.FY_FL] == pytest.approx(values["TIRE_FL"]["FY"], abs=0.5)
    assert i[IN.DT] == pytest.approx(0.01)
    assert np.all(i[IN.MOTOR_FL_OK:IN.IMU_OK + 1] == 1.0) and np.all(i[IN.TORQUE_OK_FL:] == 1.0)
    status = estimator.status
    assert (status["timeout_mask"], status["invalid_mask"], status["e2e_errors"]) == (0, 0, 0)
    assert status["accepted_frames"] == 300


def test_no_frames_means_everything_timed_out_and_nothing_valid():
    estimator = Estimator(config.default())
    for k in range(20):
        frames = estimator.run_cycle(k * 0.01)
    assert estimator.status["timeout_mask"] == (1 << len(INPUT_NAMES)) - 1
    assert np.all(estimator.inputs[IN.MOTOR_FL_OK:IN.IMU_OK + 1] == 0.0)
    stiffness, sideslip, status, diag = (decode_output(fid, data) for fid, data in frames)
    assert (stiffness["CF_VALID"], stiffness["CR_VALID"], sideslip["BETA_VALID"], status["CONVERGED"]) == (0, 0, 0, 0)
    assert status["TIMEOUT_MASK"] == 0x3FF
    assert (diag["FRONT_FORCE_SOURCE"], diag["REAR_FORCE_SOURCE"]) == (ForceSource.HELD, ForceSource.HELD)
    assert np.all(np.isfinite(estimator.outputs))


@pytest.mark.parametrize("factor, timed_out", [(3.0, True), (10.0, False)])
def test_timeout_factor_is_configurable(factor, timed_out):
    estimator = Estimator(config.default().with_values("estimator", timeout_factor=factor))
    kit = InputFrames()
    _drive(estimator, 20, kit=kit)
    _drive(estimator, 6, t0=0.2, skip={ID["STEERING"]}, kit=kit)  # 60 ms of silence
    assert bool(estimator.status["timeout_mask"] & (1 << INPUT_NAMES.index("STEERING"))) is timed_out


def test_bad_frames_to_invalid_is_configurable():
    estimator = Estimator(config.default().with_values("estimator", bad_frames_to_invalid=2))
    kit = InputFrames()
    _drive(estimator, 10, kit=kit)
    for k in range(2):
        fid, data = kit.frame("IMU", cornering_values(25.0, 40.0, 0.1)["IMU"])
        estimator.handle_frame(0.1 + k * 0.01, fid, bytes([data[0] ^ 1]) + data[1:])
        estimator.run_cycle(0.1 + k * 0.01)
    assert estimator.status["invalid_mask"] == 1 << INPUT_NAMES.index("IMU")
    assert estimator.status["e2e_errors"] == 2


@pytest.mark.parametrize("mode", list(Mode))
def test_status_frame_carries_the_mode(mode):
    estimator = Estimator(config.default().with_mode(mode.name.lower()))
    frames = estimator.run_cycle(0.0)
    assert decode_output(*frames[2])["MODE"] == int(mode)


def test_bus_fault_stands_until_a_status_frame_carrying_it_was_sent():
    """note_link_error / note_link_down set BUS_FAULT; status_sent clears it only once the last EST_STATUS sent
    carried it (a fault noted after the cycle waits for the next frame)."""
    estimator = Estimator(config.default())
    estimator.run_cycle(0.0)
    estimator.status_sent()
    assert not estimator.status["bus_fault"]
    for k, note in enumerate((estimator.note_link_error, estimator.note_link_down)):
        note()
        estimator.status_sent()  # the frame sent before the fault did not carry it
        assert estimator.status["bus_fault"]
        frames = estimator.run_cycle(0.01 * (2 * k + 1))
        assert decode_output(*frames[2])["BUS_FAULT"] == 1
        estimator.status_sent()
        assert not estimator.status["bus_fault"]
        assert decode_output(*estimator.run_cycle(0.01 * (2 * k + 2))[2])["BUS_FAULT"] == 0
    assert estimator.status["link_errors"] == 1


def test_run_log_is_the_same_code_path_as_run_cycle():
    kit = InputFrames()
    log = []
    for k in range(300):
        t = 5.0 + k * 0.01 - 0.003  # frames 3 ms before each cycle, like an ECU phase
        for fid, data in kit.all(cornering_values(25.0, 40.0, k * 0.01)):
            log.append((t, fid, data))
    timestamps = np.array([t for t, _, _ in log])
    ids = np.array([fid for _, fid, _ in log])
    data = np.array([list(d) for _, _, d in log], dtype=np.uint8)
    dlcs = np.full(len(log), 8)

    batch = Estimator(PAPER)
    out_t, out_ids, out_data, outputs_matrix = batch.run_log(timestamps, ids, dlcs, data)

    live = Estimator(PAPER)
    period, t0 = PAPER.period_s, timestamps[0]
    live_frames, live_outputs, i = [], [], 0
    for k in range(outputs_matrix.shape[0]):
        t = t0 + k * period
        while i < len(log) and log[i][0] <= t + 1e-9:
            live.handle_frame(*log[i])
            i += 1
        live_frames.extend(live.run_cycle(t))
        live_outputs.append(live.outputs.copy())
    assert outputs_matrix.shape[0] == 300
    assert list(out_ids) == [fid for fid, _ in live_frames]
    assert [bytes(row) for row in out_data] == [d for _, d in live_frames]
    np.testing.assert_array_equal(outputs_matrix, np.array(live_outputs))
    np.testing.assert_allclose(out_t[::4], t0 + np.arange(300) * period)
    assert batch.status == live.status
    assert outputs_matrix[-1, OUT.CF_VALID] == 1.0  # the log really exercised the filters


def test_run_log_rejects_unsorted_or_mismatched_arrays():
    from estimator.errors import LogError
    estimator = Estimator(PAPER)
    with pytest.raises(LogError, match="sorted"):
        estimator.run_log(np.array([1.0, 0.5]), np.array([1, 2]), np.array([8, 8]), np.zeros((2, 8)))
    with pytest.raises(LogError, match="disagree"):
        estimator.run_log(np.array([1.0, 1.5]), np.array([1, 2]), np.array([8, 8]), np.zeros((3, 8)))
    with pytest.raises(LogError, match="empty"):
        estimator.run_log(np.array([]), np.array([]), np.array([]), np.zeros((0, 8)))


def test_learned_stiffness_and_restore():
    estimator = Estimator(PAPER)
    assert estimator.learned_stiffness() is None
    _drive(estimator, 200)
    cf, cr, var_f, var_r = estimator.learned_stiffness()
    assert cf == estimator.outputs[OUT.CF] and var_r == pytest.approx(estimator.outputs[OUT.CR_STD] ** 2)

    fresh = Estimator(PAPER)
    fresh.restore(41000.0, 52000.0, 4.0e6, 9.0e6)
    assert fresh.learned_stiffness() == (41000.0, 52000.0, 4.0e6, 9.0e6)
    stiffness = decode_output(*fresh.run_cycle(0.0)[0])
    assert (stiffness["CF"], stiffness["CR"]) == (pytest.approx(41000.0), pytest.approx(52000.0))


def test_cycle_rewrites_out_frames_in_place_with_the_frames_run_cycle_returns():
    """The loop's path (cycle + out_frames, sent before the next cycle) carries what run_cycle returns."""
    copied, in_place = Estimator(config.default()), Estimator(config.default())
    kit = InputFrames()
    views = [data for _fid, data in in_place.out_frames]
    previous = None
    for k in range(30):
        t = k * 0.01
        for fid, data in kit.all(cornering_values(25.0, 40.0, t)):
            copied.handle_frame(t, fid, data)
            in_place.handle_frame(t, fid, memoryview(data))  # any bytes-like payload
        expected = copied.run_cycle(t)
        in_place.cycle(t)
        sent = [(fid, bytes(data)) for fid, data in in_place.out_frames]
        assert sent == expected, k
        assert [data for _fid, data in in_place.out_frames] == views  # the same buffers every cycle
        assert sent != previous  # COUNTER moves: the buffers were rewritten
        previous = sent


def test_short_and_long_payloads_are_queued_as_their_dlc_and_first_8_bytes():
    """A frame's DLC is its payload's length (3: a DLC error; 12: an FD-sized payload cut to 8), as handle_frame
    always counted it, whatever the payload type."""
    estimator = Estimator(config.default())
    fid, data = next(iter(InputFrames().all(cornering_values(25.0, 40.0, 0.0))))
    for payload in (bytes(data[:3]), bytearray(data[:3]), list(data[:3]), bytes(data) + bytes(4)):
        estimator.handle_frame(0.0, fid, payload)
    estimator.run_cycle(0.0)
    assert estimator.status["dlc_errors"] == 4 and estimator.status["accepted_frames"] == 0


def test_queue_overflow_is_counted_not_fatal():
    estimator = Estimator(config.default())
    for _ in range(QUEUE_CAPACITY + 10):
        estimator.handle_frame(0.0, 0x555, bytes(8))
    estimator.run_cycle(0.0)
    assert estimator.status["dropped_frames"] == 10 and estimator.status["unknown_frames"] == QUEUE_CAPACITY


def test_summary_is_one_line():
    estimator = Estimator(config.default())
    _drive(estimator, 5)
    line = estimator.summary()
    assert "\n" not in line and line.startswith("mode=robust cycles=5 ")


# ------------------------------------------------------------------ the kernel boundary (issue 14 item 5)

def _corrupt(name, make):
    from estimator.codec import load_codec
    codec = load_codec()
    return dataclasses.replace(codec, **{name: make(getattr(codec, name).copy())})


def _non_contiguous(a):
    wide = np.zeros(a.shape[:-1] + (2 * a.shape[-1],), dtype=a.dtype)
    wide[..., ::2] = a
    return wide[..., ::2]


def _slot_out_of_range(sig):
    from estimator.codec import SIG
    sig[0, 0, SIG.SLOT] = 10_000  # the kernel would write inputs[10000]
    return sig


def _id_out_of_range(table):
    table[0x123] = 99  # the kernel would read track[99]
    return table


@pytest.mark.parametrize("name, make, message", [
    ("dec_msg", lambda a: a.astype(np.int32), "codec dec_msg: expected int64[10, 4] C-contiguous, got int32[10, 4]"),
    ("crc_table", lambda a: a[:255], "codec crc_table: expected uint8[256] C-contiguous, got uint8[255]"),
    ("dec_scale", _non_contiguous, "codec dec_scale: expected float64[10, 8, 7] C-contiguous, got float64[10, 8, 7] "
                                   "non-contiguous"),
    ("enc_msg", lambda a: a[:2], "codec enc_msg: expected int64[4, 4] C-contiguous, got int64[2, 4]"),
    ("dec_sig", _slot_out_of_range, "codec dec_sig[0]: SLOT outside 0 .. "),
    ("id_to_input", _id_out_of_range, "codec id_to_input: values must be -1 or 0 .. 9"),
])
def test_kernel_boundary_rejects_bad_arrays_at_start_up(name, make, message):
    from estimator.core import KernelArrayError
    codec = _corrupt(name, make)
    with pytest.raises(KernelArrayError) as raised:
        Estimator(config.default(), codec)
    assert str(raised.value).startswith(message)


def test_kernel_boundary_accepts_the_real_arrays():
    Estimator(config.default())._check_kernel_boundary()  # what every start runs; must not raise


# ------------------------------------------------------------------ E2E Profile 2 (issue 14 item 4)

def _steer_frames(estimator, counters, *, data_id_list=None, t0=0.0):
    """One STEERING frame per cycle with the given counters (plus every other input, clean); returns the status
    after each cycle. data_id_list: the CRC uses data_id_list[counter] instead of frame_id & 0xFF."""
    from cantools.autosar.end_to_end import compute_profile2_crc
    kit = InputFrames()
    statuses = []
    for k, counter in enumerate(counters):
        t = t0 + 0.01 * k
        values = cornering_values(25.0, 40.0, t)
        for name in INPUT_NAMES:
            if name == "STEERING":
                if counter is None:
                    continue
                payload = bytearray(kit.raw_payload(name, values["STEERING"], counter))
                if data_id_list is not None:
                    payload[0] = compute_profile2_crc(bytes(payload), data_id_list[counter])
                estimator.handle_frame(t, ID[name], bytes(payload))
            else:
                fid, data = kit.frame(name, values[name])
                estimator.handle_frame(t, fid, data)
        estimator.run_cycle(t)
        statuses.append(estimator.status)
    return statuses


def test_one_lost_frame_costs_no_good_frame():
    """Counter 0 1 2 _ 4 5: the 3 was lost on the bus; 4 is within MaxDeltaCounter (2) and accepted."""
    statuses = _steer_frames(Estimator(PAPER), [0, 1, 2, None, 4, 5])
    assert statuses[-1]["counter_errors"] == 0 and statuses[-1]["e2e_errors"] == 0
    assert statuses[-1]["accepted_frames"] == 6 * 10 - 1  # every frame that arrived
    assert statuses[-1]["lost_frames"] == 1


def test_a_jump_beyond_max_delta_counter_is_rejected_then_resyncs():
    statuses = _steer_frames(Estimator(PAPER), [0, 1, 2, 5, 6])  # 3 and 4 lost: step 3 > 2
    assert [s["counter_errors"] for s in statuses] == [0, 0, 0, 1, 1]
    assert statuses[-1]["lost_frames"] == 0
    strict = PAPER.with_values("can", e2e_max_delta_counter=1)  # the old behaviour, if configured
    statuses = _steer_frames(Estimator(strict), [0, 1, 2, None, 4, 5])
    assert statuses[-1]["counter_errors"] == 1


def test_a_repeated_counter_is_rejected_whatever_max_delta_counter():
    cfg = PAPER.with_values("can", e2e_max_delta_counter=15)
    statuses = _steer_frames(Estimator(cfg), [0, 1, 1, 2])
    assert [s["counter_errors"] for s in statuses] == [0, 0, 1, 1]


def test_data_id_list_per_message_one_data_id_per_counter_value():
    ids = [(0x40 + 7 * k) & 0xFF for k in range(16)]
    cfg = PAPER.with_values("can", e2e_data_id_lists={"STEERING": ids})
    counters = [k % 16 for k in range(20)]
    statuses = _steer_frames(Estimator(cfg), counters, data_id_list=ids)
    assert statuses[-1]["crc_errors"] == 0 and statuses[-1]["accepted_frames"] == 20 * 10
    # the same frames with the single default Data ID (frame_id & 0xFF) fail the CRC under that list
    statuses = _steer_frames(Estimator(cfg), counters)
    assert statuses[-1]["crc_errors"] == 20
    # and the default configuration keeps accepting the default Data ID (existing ECUs and logs)
    statuses = _steer_frames(Estimator(PAPER), counters)
    assert statuses[-1]["crc_errors"] == 0 and statuses[-1]["accepted_frames"] == 20 * 10


def test_data_id_list_config_errors_name_the_key():
    from estimator.errors import ConfigError
    with pytest.raises(ConfigError, match=r"^\[can\] e2e_data_id_lists.STEERING: expected 16 Data IDs 0 .. 255"):
        config.from_dict({"can": {"e2e_data_id_lists": {"STEERING": [1, 2, 3]}}})
    with pytest.raises(ConfigError, match=r"^\[can\] e2e_data_id_lists.NOPE: unknown input message"):
        config.from_dict({"can": {"e2e_data_id_lists": {"NOPE": [0] * 16}}})
    with pytest.raises(ConfigError, match=r"^\[can\] e2e_max_delta_counter: expected 1 .. 15, got 0"):
        config.from_dict({"can": {"e2e_max_delta_counter": 0}})


def test_the_live_cycle_remembers_the_valid_stiffness_as_the_outputs_give_it():
    """learned_stiffness after Estimator.cycle (the kernel keeps the last valid axle values) = the same rule
    applied to the outputs of every cycle in Python: valid, a finite std, C > 0 and the nominal C > 0."""
    estimator = Estimator(config.default())
    kit = InputFrames()
    expected = {"front": None, "rear": None}
    for k in range(400):
        t = k * 0.01
        for fid, data in kit.all(cornering_values(25.0, 40.0 if k < 300 else 0.0, t)):
            estimator.handle_frame(t, fid, data)
        estimator.cycle(t)
        o = estimator.outputs
        for axle, (c, std, valid, nominal) in (("front", (OUT.CF, OUT.CF_STD, OUT.CF_VALID, OUT.CF_NOMINAL)),
                                                ("rear", (OUT.CR, OUT.CR_STD, OUT.CR_VALID, OUT.CR_NOMINAL))):
            if o[valid] and math.isfinite(o[std]) and o[c] > 0.0 and o[nominal] > 0.0:
                expected[axle] = (float(o[nominal]), (float(o[std]) * float(o[nominal]) / float(o[c])) ** 2)
    assert expected["front"] is not None and expected["rear"] is not None
    assert estimator.learned_stiffness() == (expected["front"][0], expected["rear"][0], expected["front"][1],
                                             expected["rear"][1])
