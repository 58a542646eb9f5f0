"""The hot codec against cantools: every message, every value in range, and the E2E CRC against the library."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from cantools.autosar.end_to_end import compute_profile2_crc
from hypothesis import given, settings
from hypothesis import strategies as st

from estimator.codec import (INPUT_CONTRACT, MAX_SIGNALS, N_SOURCES, OUTPUT_CONTRACT, OUTPUT_MESSAGES, UNIT_TO_SI,
                             e2e_crc, encode_frame, fill_derived_sources, load_codec, load_codec_from)
from estimator.dbc import ESTIMATOR_DBC, VEHICLE_DBC
from estimator.errors import DbcError
from estimator.kernels.slots import N_OUTPUTS, OUT, WHEELS, ForceSource

CODEC = load_codec()


def _raw_strategy(signal):
    """Raw integers whose physical value lies inside the DBC range (the contract: every value in range)."""
    lo = math.ceil((signal.minimum - signal.offset) / signal.scale - 1e-9)
    hi = math.floor((signal.maximum - signal.offset) / signal.scale + 1e-9)
    return st.integers(lo, hi)


def _physical(signal, raw):
    return raw * signal.scale + signal.offset


def _si_factor(signal):
    return UNIT_TO_SI[signal.unit or ""][1]


@pytest.mark.parametrize("name", list(INPUT_CONTRACT))
@settings(max_examples=150, deadline=None)
@given(data=st.data())
def test_hot_decode_equals_cantools_decode(name, data):
    message = CODEC.vehicle_db.get_message_by_name(name)
    values = {s.name: _physical(s, data.draw(_raw_strategy(s), label=s.name)) for s in message.signals}
    payload = message.encode(values, scaling=True)
    ours = CODEC.decode_input(message.frame_id, payload)
    theirs = message.decode(payload, decode_choices=False)
    for signal_name, *_ in INPUT_CONTRACT[name]:
        signal = message.get_signal_by_name(signal_name)
        expected = theirs[signal_name] * _si_factor(signal)
        assert ours[signal_name] == pytest.approx(expected, rel=1e-12, abs=1e-12), signal_name


@pytest.mark.parametrize("name", list(OUTPUT_CONTRACT))
@settings(max_examples=150, deadline=None)
@given(data=st.data(), counter=st.integers(0, 15))
def test_hot_encode_equals_cantools_encode(name, data, counter):
    message = CODEC.estimator_db.get_message_by_name(name)
    physical, si = {}, {}
    for signal_name, *_ in OUTPUT_CONTRACT[name]:
        signal = message.get_signal_by_name(signal_name)
        physical[signal_name] = _physical(signal, data.draw(_raw_strategy(signal), label=signal_name))
        si[signal_name] = physical[signal_name] * _si_factor(signal)
    ours = CODEC.encode_output(name, si, counter)
    expected = bytearray(message.encode({"CHECKSUM": 0, "COUNTER": counter, **physical}, scaling=True))
    expected[0] = compute_profile2_crc(bytes(expected), message.frame_id & 0xFF)
    assert ours == bytes(expected)
    assert message.decode(ours)["COUNTER"] == counter


def _encode_from_outputs(name, outputs, counter):
    """What the cycle kernel sends: the OUT slots, the derived sources, encode_frame (all jitted)."""
    codec = CODEC
    sources = np.zeros(N_SOURCES)
    sources[:N_OUTPUTS] = outputs
    fill_derived_sources(outputs, sources)
    k = OUTPUT_MESSAGES.index(name)
    held = np.zeros((len(OUTPUT_MESSAGES), MAX_SIGNALS), dtype=np.int64)
    out = np.zeros(8, dtype=np.uint8)
    encode_frame(sources, k, codec.enc_msg, codec.enc_sig, codec.enc_scale, counter, held, codec.crc_table, out)
    return out.tobytes()


@pytest.mark.parametrize("front", list(ForceSource))
@pytest.mark.parametrize("rear", list(ForceSource))
def test_diag_from_the_kernel_outputs_equals_cantools_encode(front, rear):
    """EST_DIAG from OUT.FRONT_SOURCE, OUT.REAR_SOURCE and every 4-bit OUT.HUB_FAULTS mask (bit w = WHEELS[w])
    is the frame cantools encodes from the same values, with COUNTER and the E2E CRC."""
    message = CODEC.estimator_db.get_message_by_name("EST_DIAG")
    for mask in range(16):
        counter = (mask + 3 * int(front) + int(rear)) % 16
        outputs = np.zeros(N_OUTPUTS)
        outputs[OUT.FRONT_SOURCE], outputs[OUT.REAR_SOURCE], outputs[OUT.HUB_FAULTS] = front, rear, mask
        ours = _encode_from_outputs("EST_DIAG", outputs, counter)
        values = {"CHECKSUM": 0, "COUNTER": counter, "FRONT_FORCE_SOURCE": int(front), "REAR_FORCE_SOURCE": int(rear),
                  **{f"HUB_FAULT_{w}": mask >> i & 1 for i, w in enumerate(WHEELS)},
                  "INTRUSION_MASK": 0, "INTRUSION_OUTPUT_MASK": 0}
        expected = bytearray(message.encode(values))
        expected[0] = compute_profile2_crc(bytes(expected), message.frame_id & 0xFF)
        assert ours == bytes(expected), (mask, ours.hex(), expected.hex())
        decoded = message.decode(ours)  # with the DBC's choices
        assert str(decoded["FRONT_FORCE_SOURCE"]) == {0: "held", 1: "hub forces", 2: "hub-free model"}[int(front)]
        assert [str(decoded[f"HUB_FAULT_{w}"]) for w in WHEELS] == ["fault" if mask >> i & 1 else "ok"
                                                                    for i in range(4)]


def test_diag_signals_have_units_ranges_comments_and_choices():
    message = CODEC.estimator_db.get_message_by_name("EST_DIAG")
    status = CODEC.estimator_db.get_message_by_name("EST_STATUS")
    assert (message.frame_id, message.length, message.cycle_time) == (0x303, 8, status.cycle_time)
    assert message.comment
    for signal in message.signals:  # unit "" (cantools reads it as None), as EST_STATUS's flags and enums
        assert not signal.unit and signal.comment and signal.minimum == 0, signal.name
        if signal.name.endswith("_MASK"):  # a bit per input or output: the choice names the clean value
            assert signal.choices == {0: "none"} and signal.maximum == 2 ** signal.length - 1, signal.name
        elif signal.name not in ("CHECKSUM", "COUNTER"):
            assert signal.choices and set(signal.choices) == set(range(int(signal.maximum) + 1)), signal.name


def test_diag_intrusion_masks_from_the_kernel_sources_equal_cantools_encode():
    """EST_DIAG's INTRUSION_MASK (bit i = input i) and INTRUSION_OUTPUT_MASK (bit k = output k) carry the
    kernel's masks bit for bit."""
    from estimator.codec import STATUS
    message = CODEC.estimator_db.get_message_by_name("EST_DIAG")
    for input_mask, output_mask in ((0, 0), (1, 0), (0x200, 8), (0x3FF, 15), (0x155, 5)):
        sources = np.zeros(N_SOURCES)
        sources[N_OUTPUTS + STATUS.INTRUSION_MASK] = input_mask
        sources[N_OUTPUTS + STATUS.INTRUSION_OUTPUT_MASK] = output_mask
        out = np.zeros(8, dtype=np.uint8)
        held = np.zeros((len(OUTPUT_MESSAGES), MAX_SIGNALS), dtype=np.int64)
        encode_frame(sources, OUTPUT_MESSAGES.index("EST_DIAG"), CODEC.enc_msg, CODEC.enc_sig, CODEC.enc_scale, 7,
                     held, CODEC.crc_table, out)
        decoded = message.decode(out.tobytes(), decode_choices=False)
        assert (decoded["INTRUSION_MASK"], decoded["INTRUSION_OUTPUT_MASK"]) == (input_mask, output_mask)


def test_encode_clamps_to_the_dbc_range_and_never_emits_nan():
    message = CODEC.estimator_db.get_message_by_name("EST_SIDESLIP")
    frame = CODEC.encode_output("EST_SIDESLIP", {"BETA": 10.0, "BETA_RAW": -10.0, "BETA_STD": math.nan}, 0)
    decoded = message.decode(frame)
    assert decoded["BETA"] == pytest.approx(30.0)  # rad 10 -> 573 deg, clamped to the DBC maximum
    assert decoded["BETA_RAW"] == pytest.approx(-30.0)
    assert decoded["BETA_STD"] == 0.0  # a NaN holds the last raw value (none yet: 0)


@settings(max_examples=300, deadline=None)
@given(payload=st.binary(min_size=8, max_size=8), data_id=st.integers(0, 255))
def test_crc_equals_the_library(payload, data_id):
    ours = int(e2e_crc(np.frombuffer(payload, dtype=np.uint8), data_id, CODEC.crc_table))
    assert ours == compute_profile2_crc(payload, data_id)


def test_decode_converts_degrees_to_radians():
    message = CODEC.vehicle_db.get_message_by_name("STEERING")
    payload = message.encode({"CHECKSUM": 0, "COUNTER": 0, "STEER_WHEEL_ANGLE": 90.0})
    assert CODEC.decode_input(message.frame_id, payload)["STEER_WHEEL_ANGLE"] == pytest.approx(math.pi / 2)


# ------------------------------------------------------------------ bad DBCs raise at load, naming the culprit

def _edited(tmp_path: Path, source: Path, old: str, new: str, count: int = 1) -> Path:
    text = source.read_text()
    assert old in text, old
    path = tmp_path / source.name
    path.write_text(text.replace(old, new, count))
    return path


@pytest.mark.parametrize("old, new, expected", [
    ("BO_ 273 MOTOR_FR", "BO_ 272 MOTOR_FR", "duplicate frame ID 0x110: MOTOR_FL and MOTOR_FR"),
    (' SG_ YAW_RATE : 16|16@1- (0.005,0) [-160|160] "deg/s" ESTIMATOR',
     ' SG_ YAWRATE : 16|16@1- (0.005,0) [-160|160] "deg/s" ESTIMATOR', "IMU: missing contract signal YAW_RATE"),
    ('[-650|650] "deg"', '[-650|650] ""', "STEERING.STEER_WHEEL_ANGLE: missing unit"),
    ('[-650|650] "deg"', '[-650|650] "furlong"', "STEERING.STEER_WHEEL_ANGLE: unit 'furlong'"),
    ('BA_ "GenMsgCycleTime" BO_ 320 10;', "", "IMU: missing GenMsgCycleTime"),
    ("BO_ 304 STEERING", "BO_ 304 STEERING_ANGLE", "missing contract message STEERING"),
    (" SG_ COUNTER : 8|4@1+ (1,0) [0|15] \"\" ESTIMATOR\n SG_ FY : 16|16@1- (0.5,0) [-16000|16000] \"N\" ESTIMATOR\n"
     " SG_ FZ : 32|16@1+ (0.5,0) [0|32000] \"N\" ESTIMATOR\n\nBO_ 289",
     " SG_ COUNTER : 8|8@1+ (1,0) [0|15] \"\" ESTIMATOR\n SG_ FY : 16|16@1- (0.5,0) [-16000|16000] \"N\" ESTIMATOR\n"
     " SG_ FZ : 32|16@1+ (0.5,0) [0|32000] \"N\" ESTIMATOR\n\nBO_ 289", "TIRE_FL.COUNTER: expected AUTOSAR E2E"),
])
def test_bad_vehicle_dbc_raises_naming_message_and_signal(tmp_path, old, new, expected):
    path = _edited(tmp_path, VEHICLE_DBC, old, new)
    with pytest.raises(DbcError, match=expected.replace(".", r"\.").replace("(", r"\(")):
        load_codec_from(path, ESTIMATOR_DBC)


def test_output_id_reusing_an_input_id_raises(tmp_path):
    path = _edited(tmp_path, ESTIMATOR_DBC, " 770 ", " 320 ", count=-1)
    with pytest.raises(DbcError, match="EST_STATUS reuses frame ID 0x140 of vehicle.dbc IMU"):
        load_codec_from(VEHICLE_DBC, path)


def test_unparsable_dbc_raises_dbc_error(tmp_path):
    path = tmp_path / "broken.dbc"
    path.write_text("BO_ this is not a dbc\n")
    with pytest.raises(DbcError, match="broken.dbc: cannot parse DBC"):
        load_codec_from(path, ESTIMATOR_DBC)
