"""DBC-driven CAN codec: cantools parses the DBCs once, the hot path runs on fixed layout tables in numba.

At start-up :func:`load_codec` reads ``dbc/vehicle.dbc`` (inputs) and ``dbc/estimator.dbc`` (outputs) with
cantools, checks them against the frame contract (every contract message and signal present, 11-bit IDs, no
duplicate IDs, classic 8-byte frames, a unit on every physical signal, a ``GenMsgCycleTime``, the AUTOSAR E2E
Profile 2 layout of CHECKSUM/COUNTER) and compiles them into small integer/float tables. A DBC that breaks the
contract raises :class:`~estimator.errors.DbcError` naming the message and signal.

The jitted primitives (:func:`e2e_crc`, :func:`decode_values`, :func:`encode_frame`) take those tables as
arguments, so ``estimator.core`` can inline them into its one-call-per-cycle kernel. Units: decoded values are
SI (angles in rad, from the DBC unit strings); output values are SI and converted to the DBC unit on encode.

E2E Profile 2: CHECKSUM (byte 0) = CRC-8H2F over bytes 1..7 followed by the Data-ID byte ``frame_id & 0xFF``;
COUNTER = low 4 bits of byte 1. The table-driven CRC here is cross-checked against
``cantools.autosar.end_to_end.compute_profile2_crc`` when the codec loads.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from enum import IntEnum, unique
from pathlib import Path

import cantools
import numpy as np
from cantools.autosar.end_to_end import compute_profile2_crc
from numba import njit

from estimator.dbc import ESTIMATOR_DBC, VEHICLE_DBC
from estimator.errors import DbcError
from estimator.kernels.slots import IN, INPUT_MESSAGES, N_OUTPUTS, OUT, WHEELS

FRAME_LENGTH = 8  # [byte] classic CAN, every contract frame
MAX_STANDARD_ID = 0x7FF
MAX_SIGNALS = 8  # per message, in the layout tables
NO_SLOT = -1

# unit string -> (SI unit, factor: SI value = DBC value * factor)
UNIT_TO_SI: dict[str, tuple[str, float]] = {
    "deg": ("rad", math.pi / 180.0),
    "rad": ("rad", 1.0),
    "deg/s": ("rad/s", math.pi / 180.0),
    "rad/s": ("rad/s", 1.0),
    "N.m": ("N.m", 1.0),
    "Nm": ("N.m", 1.0),
    "A": ("A", 1.0),
    "N": ("N", 1.0),
    "kN": ("N", 1000.0),
    "m/s^2": ("m/s^2", 1.0),
    "m/s2": ("m/s^2", 1.0),
    "N/rad": ("N/rad", 1.0),
    "N/deg": ("N/rad", 180.0 / math.pi),
    "": ("", 1.0),
}


def _motor(wheel: str) -> tuple[tuple[str, int, str, int], ...]:
    return (("MOTOR_TORQUE", IN[f"MOTOR_TORQUE_{wheel}"], "N.m", IN[f"TORQUE_OK_{wheel}"]),
            ("MOTOR_CURRENT", IN[f"MOTOR_CURRENT_{wheel}"], "A", NO_SLOT),
            ("WHEEL_SPEED", IN[f"WHEEL_SPEED_{wheel}"], "rad/s", NO_SLOT))


def _tire(wheel: str) -> tuple[tuple[str, int, str, int], ...]:
    return (("FY", IN[f"FY_{wheel}"], "N", NO_SLOT), ("FZ", IN[f"FZ_{wheel}"], "N", NO_SLOT))


# Input contract, in EST_STATUS mask-bit order: message -> (signal, IN slot, SI unit, availability slot).
# A signal with an availability slot may be out of range without rejecting its frame (MOTOR_TORQUE: the
# kernel then uses MOTOR_CURRENT * k_t); any other out-of-range value rejects the frame.
INPUT_CONTRACT: dict[str, tuple[tuple[str, int, str, int], ...]] = {
    **{f"MOTOR_{w}": _motor(w) for w in WHEELS},
    **{f"TIRE_{w}": _tire(w) for w in WHEELS},
    "STEERING": (("STEER_WHEEL_ANGLE", IN.STEER_WHEEL_ANGLE, "rad", NO_SLOT),),
    "IMU": (("YAW_RATE", IN.YAW_RATE, "rad/s", NO_SLOT), ("LAT_ACCEL", IN.LAT_ACCEL, "m/s^2", NO_SLOT),
            ("LONG_ACCEL", IN.LONG_ACCEL, "m/s^2", NO_SLOT)),
}
assert tuple(INPUT_CONTRACT) == INPUT_MESSAGES


@unique
class STATUS(IntEnum):
    """Encode sources that are not an OUT slot as is (placed after OUT in the encode source vector): the
    EST_STATUS fields the shell and the cycle kernel count, and the per-tire bits of OUT.HUB_FAULTS for EST_DIAG
    (filled by :func:`fill_derived_sources`)."""

    MODE = 0  # [-] params[P.MODE]
    BUS_FAULT = 1  # [-] interface down/removed since the last status frame sent
    TIMEOUT_MASK = 2  # [-] bit i: input message i timed out
    INVALID_MASK = 3  # [-] bit i: input message i invalid (consecutive bad frames)
    E2E_ERRORS = 4  # [-] rejected frames since start
    OVERRUNS = 5  # [-] missed deadlines since start
    BUS_ERRORS = 6  # [-] error frames + bus-off events since start
    HUB_FAULT_FL = 7  # [-] bit 0 of OUT.HUB_FAULTS (the wheels in WHEELS order from here)
    HUB_FAULT_FR = 8  # [-] bit 1
    HUB_FAULT_RL = 9  # [-] bit 2
    HUB_FAULT_RR = 10  # [-] bit 3
    INTRUSION_MASK = 11  # [-] bit i: input message i flagged by the rate or the counter-interleave check
    INTRUSION_OUTPUT_MASK = 12  # [-] bit k: a frame on output message k's ID was received (not ours)


N_STATUS = len(STATUS)
N_SOURCES = N_OUTPUTS + N_STATUS  # encode source vector: outputs, then status


def _status(field: STATUS) -> int:
    return N_OUTPUTS + int(field)


# Output contract: message -> (signal, source slot, SI unit of the source value).
OUTPUT_CONTRACT: dict[str, tuple[tuple[str, int, str], ...]] = {
    "EST_STIFFNESS": (("CF_VALID", OUT.CF_VALID, ""), ("CR_VALID", OUT.CR_VALID, ""),
                      ("CF", OUT.CF, "N/rad"), ("CR", OUT.CR, "N/rad"),
                      ("CF_STD", OUT.CF_STD, "N/rad"), ("CR_STD", OUT.CR_STD, "N/rad")),
    "EST_SIDESLIP": (("BETA_VALID", OUT.BETA_VALID, ""), ("BETA", OUT.BETA, "rad"),
                     ("BETA_RAW", OUT.BETA_RAW, "rad"), ("BETA_STD", OUT.BETA_STD, "rad")),
    "EST_STATUS": (("MODE", _status(STATUS.MODE), ""), ("CONVERGED", OUT.CONVERGED, ""),
                   ("BUS_FAULT", _status(STATUS.BUS_FAULT), ""),
                   ("TIMEOUT_MASK", _status(STATUS.TIMEOUT_MASK), ""),
                   ("INVALID_MASK", _status(STATUS.INVALID_MASK), ""),
                   ("E2E_ERRORS", _status(STATUS.E2E_ERRORS), ""),
                   ("OVERRUNS", _status(STATUS.OVERRUNS), ""),
                   ("BUS_ERRORS", _status(STATUS.BUS_ERRORS), "")),
    "EST_DIAG": (("FRONT_FORCE_SOURCE", OUT.FRONT_SOURCE, ""), ("REAR_FORCE_SOURCE", OUT.REAR_SOURCE, ""),
                 *((f"HUB_FAULT_{w}", _status(STATUS[f"HUB_FAULT_{w}"]), "") for w in WHEELS),
                 ("INTRUSION_MASK", _status(STATUS.INTRUSION_MASK), ""),
                 ("INTRUSION_OUTPUT_MASK", _status(STATUS.INTRUSION_OUTPUT_MASK), "")),
}
OUTPUT_MESSAGES = tuple(OUTPUT_CONTRACT)
E2E_SIGNALS = ("CHECKSUM", "COUNTER")


@unique
class MSG(IntEnum):
    """Columns of the per-message integer tables."""

    FRAME_ID = 0
    DLC = 1  # [byte]
    N_SIGNALS = 2
    DATA_ID = 3  # E2E Profile 2 Data-ID = frame_id & 0xFF


@unique
class SIG(IntEnum):
    """Columns of the per-signal integer tables."""

    START = 0  # [bit] little-endian start bit
    LENGTH = 1  # [bit]
    SIGNED = 2  # [-] 1 = two's complement
    SLOT = 3  # IN slot (decode) or source slot (encode)
    OK_SLOT = 4  # IN availability slot or NO_SLOT (decode only)


@unique
class SCALE(IntEnum):
    """Columns of the per-signal float tables."""

    SCALE = 0  # [DBC unit / raw]
    OFFSET = 1  # [DBC unit]
    MINIMUM = 2  # [DBC unit]
    MAXIMUM = 3  # [DBC unit]
    SI_FACTOR = 4  # [SI / DBC unit]
    RAW_MIN = 5  # [raw] lowest raw value the bit field holds
    RAW_MAX = 6  # [raw]


# --------------------------------------------------------------------------------------------------------
# E2E Profile 2 CRC (CRC-8H2F: polynomial 0x2F, init 0xFF, final xor 0xFF)

def _crc8h2f_table() -> np.ndarray:
    table = np.zeros(256, dtype=np.uint8)
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x2F) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table[byte] = crc
    return table


@njit(cache=True)
def e2e_crc(data, data_id, table):
    """CRC-8H2F over data[1:8] then the Data-ID byte (AUTOSAR E2E Profile 2); data is uint8[8]."""
    crc = 0xFF
    for i in range(1, 8):
        crc = table[(crc ^ data[i]) & 0xFF]
    crc = table[(crc ^ data_id) & 0xFF]
    return crc ^ 0xFF


def _checked_crc_table() -> np.ndarray:
    """The CRC table, verified against the library's compute_profile2_crc (raises if they ever differ)."""
    table = _crc8h2f_table()
    rng = np.random.default_rng(0x2F)
    payloads = [bytes(8), bytes([0xFF] * 8)] + [bytes(rng.integers(0, 256, 8, dtype=np.uint8)) for _ in range(64)]
    for k, payload in enumerate(payloads):
        for data_id in range(256) if k < 2 else (int(rng.integers(0, 256)),):
            ours = int(e2e_crc(np.frombuffer(payload, dtype=np.uint8), data_id, table))
            if ours != compute_profile2_crc(payload, data_id):
                raise RuntimeError(f"CRC-8H2F table disagrees with cantools for {payload.hex()} id {data_id}")
    return table


# --------------------------------------------------------------------------------------------------------
# hot decode / encode on the layout tables

@njit(cache=True)
def _word(data):
    """The 8 data bytes as one little-endian uint64."""
    word = np.uint64(0)
    for i in range(8):
        word |= np.uint64(data[i]) << np.uint64(8 * i)
    return word


@njit(cache=True)
def _raw(word, start, length, signed):
    """One little-endian (Intel) bit field as an integer."""
    mask = (np.uint64(1) << np.uint64(length)) - np.uint64(1)
    value = np.int64((word >> np.uint64(start)) & mask)
    if signed and value >= (np.int64(1) << np.int64(length - 1)):
        value -= np.int64(1) << np.int64(length)
    return value


@njit(cache=True)
def decode_values(data, m, msg_int, sig_int, sig_float, values, in_range):
    """Decode the contract signals of input message m from data uint8[8] into values [SI] and in_range [0/1].

    Returns the number of out-of-range signals. Writes nothing else; the caller decides what to keep.
    """
    word = _word(data)
    out_of_range = 0
    for s in range(msg_int[m, MSG.N_SIGNALS]):
        raw = _raw(word, sig_int[m, s, SIG.START], sig_int[m, s, SIG.LENGTH], sig_int[m, s, SIG.SIGNED])
        physical = raw * sig_float[m, s, SCALE.SCALE] + sig_float[m, s, SCALE.OFFSET]
        values[s] = physical * sig_float[m, s, SCALE.SI_FACTOR]
        if sig_float[m, s, SCALE.MINIMUM] <= physical <= sig_float[m, s, SCALE.MAXIMUM]:
            in_range[s] = 1.0
        else:
            in_range[s] = 0.0
            out_of_range += 1
    return out_of_range


@njit(cache=True)
def encode_frame(sources, k, msg_int, sig_int, sig_float, counter, held_raw, crc_table, out):
    """Encode output message k from sources [SI] into out uint8[8], with COUNTER and CHECKSUM.

    Values are clamped to the DBC range; a non-finite value keeps the last raw value sent (held_raw[k, s]),
    so no NaN ever reaches the bus.
    """
    word = np.uint64(counter & 0xF) << np.uint64(8)
    for s in range(msg_int[k, MSG.N_SIGNALS]):
        value = sources[sig_int[k, s, SIG.SLOT]]
        if math.isfinite(value):
            physical = value / sig_float[k, s, SCALE.SI_FACTOR]
            physical = min(max(physical, sig_float[k, s, SCALE.MINIMUM]), sig_float[k, s, SCALE.MAXIMUM])
            raw = np.rint((physical - sig_float[k, s, SCALE.OFFSET]) / sig_float[k, s, SCALE.SCALE])
            raw = min(max(raw, sig_float[k, s, SCALE.RAW_MIN]), sig_float[k, s, SCALE.RAW_MAX])
            held_raw[k, s] = np.int64(raw)
        length = sig_int[k, s, SIG.LENGTH]
        mask = (np.uint64(1) << np.uint64(length)) - np.uint64(1)
        field = np.uint64(held_raw[k, s] & np.int64(mask))
        word |= field << np.uint64(sig_int[k, s, SIG.START])
    for i in range(8):
        out[i] = np.uint8((word >> np.uint64(8 * i)) & np.uint64(0xFF))
    out[0] = np.uint8(e2e_crc(out, msg_int[k, MSG.DATA_ID], crc_table))


_HUB_FAULT_FIRST = N_OUTPUTS + int(STATUS.HUB_FAULT_FL)
_N_WHEELS = len(WHEELS)


@njit(cache=True)
def fill_derived_sources(outputs, sources):
    """The encode sources computed from the kernel outputs: one 0/1 per tire from the OUT.HUB_FAULTS mask."""
    mask = outputs[OUT.HUB_FAULTS]
    faults = np.int64(mask) if math.isfinite(mask) and mask >= 0.0 else np.int64(0)
    for w in range(_N_WHEELS):
        sources[_HUB_FAULT_FIRST + w] = float((faults >> w) & 1)


# --------------------------------------------------------------------------------------------------------
# DBC -> tables

@dataclass(frozen=True)
class Codec:
    """The compiled frame contract: layout tables for the jitted decode/encode plus the cantools databases."""

    vehicle_db: cantools.database.Database
    estimator_db: cantools.database.Database
    input_ids: tuple[int, ...]  # frame IDs in INPUT_MESSAGES order
    output_ids: tuple[int, ...]  # frame IDs in OUTPUT_MESSAGES order
    input_cycle_s: np.ndarray  # [s] GenMsgCycleTime per input message
    id_to_input: np.ndarray  # int64[2048]: 11-bit ID -> input message index or -1
    dec_msg: np.ndarray  # int64[n_in, len(MSG)]
    dec_sig: np.ndarray  # int64[n_in, MAX_SIGNALS, len(SIG)]
    dec_scale: np.ndarray  # float64[n_in, MAX_SIGNALS, len(SCALE)]
    enc_msg: np.ndarray  # int64[n_out, len(MSG)]
    enc_sig: np.ndarray  # int64[n_out, MAX_SIGNALS, len(SIG)]
    enc_scale: np.ndarray  # float64[n_out, MAX_SIGNALS, len(SCALE)]
    crc_table: np.ndarray  # uint8[256]

    def input_signal_names(self, m: int) -> tuple[str, ...]:
        return tuple(name for name, *_ in INPUT_CONTRACT[INPUT_MESSAGES[m]])

    def decode_input(self, frame_id: int, data: bytes) -> dict[str, float]:
        """Hot-decode one input frame (no E2E check) to {signal: SI value}; for tests and tools."""
        m = int(self.id_to_input[frame_id])
        if m < 0:
            raise KeyError(f"frame 0x{frame_id:03X} is not an input message")
        values = np.zeros(MAX_SIGNALS)
        in_range = np.zeros(MAX_SIGNALS)
        decode_values(np.frombuffer(bytes(data).ljust(8, b"\0"), dtype=np.uint8), m, self.dec_msg,
                      self.dec_sig, self.dec_scale, values, in_range)
        return dict(zip(self.input_signal_names(m), values.tolist()))

    def encode_output(self, name: str, values_si: dict[str, float], counter: int) -> bytes:
        """Hot-encode one output message from {signal: SI value} (missing signals are 0); for tests and tools."""
        k = OUTPUT_MESSAGES.index(name)
        sources = np.zeros(N_SOURCES)
        for signal, slot, _unit in OUTPUT_CONTRACT[name]:
            sources[slot] = values_si.get(signal, 0.0)
        held = np.zeros((len(OUTPUT_MESSAGES), MAX_SIGNALS), dtype=np.int64)
        out = np.zeros(FRAME_LENGTH, dtype=np.uint8)
        encode_frame(sources, k, self.enc_msg, self.enc_sig, self.enc_scale, counter, held, self.crc_table, out)
        return out.tobytes()

    def timeouts_s(self, timeout_factor: float) -> np.ndarray:
        """[s] per input message: timeout_factor x its DBC cycle time."""
        return self.input_cycle_s * timeout_factor


def _load_db(path: Path) -> cantools.database.Database:
    try:
        return cantools.database.load_file(str(path), database_format="dbc", strict=True)
    except Exception as exc:  # cantools raises several unrelated types for a bad file
        raise DbcError(f"{path}: cannot parse DBC: {' '.join(str(exc).split())}") from exc


def _check_ids(path: Path, db: cantools.database.Database) -> None:
    seen: dict[int, str] = {}
    for message in db.messages:
        if message.frame_id in seen:
            raise DbcError(f"{path}: duplicate frame ID 0x{message.frame_id:03X}: "
                           f"{seen[message.frame_id]} and {message.name}")
        seen[message.frame_id] = message.name


def _contract_message(path: Path, db: cantools.database.Database, name: str):
    try:
        message = db.get_message_by_name(name)
    except KeyError:
        raise DbcError(f"{path}: missing contract message {name}") from None
    where = f"{path}: {name}"
    if message.is_extended_frame or message.frame_id > MAX_STANDARD_ID:
        raise DbcError(f"{where}: expected an 11-bit standard ID, got 0x{message.frame_id:X}")
    if message.is_fd or message.length != FRAME_LENGTH:
        raise DbcError(f"{where}: expected a classic CAN frame of {FRAME_LENGTH} bytes, got {message.length}")
    if not message.cycle_time or message.cycle_time <= 0:
        raise DbcError(f"{where}: missing GenMsgCycleTime (cycle time) attribute")
    for signal_name, start, length in (("CHECKSUM", 0, 8), ("COUNTER", 8, 4)):
        signal = _contract_signal(where, message, signal_name)
        if (signal.start, signal.length, signal.byte_order, signal.is_signed) != (start, length, "little_endian",
                                                                                False):
            raise DbcError(f"{where}.{signal_name}: expected AUTOSAR E2E Profile 2 layout "
                           f"(unsigned, little-endian, start bit {start}, {length} bits)")
    return message


def _contract_signal(where: str, message, name: str):
    try:
        return message.get_signal_by_name(name)
    except KeyError:
        raise DbcError(f"{where}: missing contract signal {name}") from None


def _signal_row(where: str, message, signal_name: str, si_unit: str):
    """(int row, float row) of one contract signal, checked."""
    signal = _contract_signal(where, message, signal_name)
    where = f"{where}.{signal_name}"
    if signal.byte_order != "little_endian":
        raise DbcError(f"{where}: big-endian signals are not supported by the codec")
    if signal.is_float or signal.is_multiplexer or signal.multiplexer_ids:
        raise DbcError(f"{where}: expected a plain integer signal")
    if signal.minimum is None or signal.maximum is None:
        raise DbcError(f"{where}: missing range [min|max]")
    unit = signal.unit if signal.unit is not None else ""
    if si_unit and not unit:
        raise DbcError(f"{where}: missing unit (expected a unit convertible to {si_unit})")
    if UNIT_TO_SI.get(unit, (None,))[0] != si_unit:
        raise DbcError(f"{where}: unit {unit!r} is not convertible to {si_unit or 'a dimensionless value'}")
    if signal.is_signed:
        raw_min, raw_max = -(1 << (signal.length - 1)), (1 << (signal.length - 1)) - 1
    else:
        raw_min, raw_max = 0, (1 << signal.length) - 1
    ints = (signal.start, signal.length, int(signal.is_signed))
    floats = (signal.scale, signal.offset, signal.minimum, signal.maximum, UNIT_TO_SI[unit][1], raw_min, raw_max)
    return ints, floats


def _compile(path: Path, db, contract: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray, list]:
    n = len(contract)
    msg = np.zeros((n, len(MSG)), dtype=np.int64)
    sig = np.full((n, MAX_SIGNALS, len(SIG)), NO_SLOT, dtype=np.int64)
    scale = np.zeros((n, MAX_SIGNALS, len(SCALE)), dtype=np.float64)
    messages = []
    for m, (name, signals) in enumerate(contract.items()):
        message = _contract_message(path, db, name)
        messages.append(message)
        msg[m] = (message.frame_id, message.length, len(signals), message.frame_id & 0xFF)
        for s, (signal_name, slot, si_unit, *ok_slot) in enumerate(signals):
            ints, floats = _signal_row(f"{path}: {name}", message, signal_name, si_unit)
            sig[m, s, :3] = ints
            sig[m, s, SIG.SLOT] = slot
            sig[m, s, SIG.OK_SLOT] = ok_slot[0] if ok_slot else NO_SLOT
            scale[m, s] = floats
    return msg, sig, scale, messages


def load_codec_from(vehicle_dbc: str | Path, estimator_dbc: str | Path) -> Codec:
    """Parse and check both DBCs and compile the layout tables (raises DbcError naming message/signal)."""
    vehicle_dbc, estimator_dbc = Path(vehicle_dbc), Path(estimator_dbc)
    vehicle_db, estimator_db = _load_db(vehicle_dbc), _load_db(estimator_dbc)
    _check_ids(vehicle_dbc, vehicle_db)
    _check_ids(estimator_dbc, estimator_db)
    dec_msg, dec_sig, dec_scale, inputs = _compile(vehicle_dbc, vehicle_db, INPUT_CONTRACT)
    enc_msg, enc_sig, enc_scale, outputs = _compile(estimator_dbc, estimator_db, OUTPUT_CONTRACT)
    for output in outputs:
        for message in vehicle_db.messages:
            if message.frame_id == output.frame_id:
                raise DbcError(f"{estimator_dbc}: {output.name} reuses frame ID 0x{output.frame_id:03X} of "
                               f"{vehicle_dbc.name} {message.name}")
    id_to_input = np.full(MAX_STANDARD_ID + 1, NO_SLOT, dtype=np.int64)
    for m, message in enumerate(inputs):
        id_to_input[message.frame_id] = m
    return Codec(vehicle_db=vehicle_db, estimator_db=estimator_db,
                 input_ids=tuple(m.frame_id for m in inputs), output_ids=tuple(m.frame_id for m in outputs),
                 input_cycle_s=np.array([m.cycle_time / 1000.0 for m in inputs]), id_to_input=id_to_input,
                 dec_msg=dec_msg, dec_sig=dec_sig, dec_scale=dec_scale,
                 enc_msg=enc_msg, enc_sig=enc_sig, enc_scale=enc_scale, crc_table=_checked_crc_table())


@functools.lru_cache(maxsize=1)
def load_codec() -> Codec:
    """The codec of the shipped DBCs (parsed once per process)."""
    return load_codec_from(VEHICLE_DBC, ESTIMATOR_DBC)
