"""The estimator core: frames in, one jitted call per cycle, EST_* frames out. No I/O, no clock of its own.

:class:`Estimator` queues received frames (:meth:`~Estimator.handle_frame`) and runs one cycle at a time
(:meth:`~Estimator.run_cycle`). The whole cycle is one numba call, :func:`cycle_kernel`: it ingests the queued
frames (DLC, E2E CRC, counter, raw range), tracks the age of every input message (timeout = timeout_factor x
its DBC cycle time) and its run of consecutive bad frames (``bad_frames_to_invalid`` of them mark the input
invalid, as opendbc does), assembles the IN array, calls :func:`estimator.kernels.step.cycle_step` and encodes
EST_STIFFNESS, EST_SIDESLIP, EST_STATUS and EST_DIAG with COUNTER (+1 mod 16) and CHECKSUM.
:meth:`~Estimator.run_log` replays a whole pre-parsed log through the same kernel on the log's own clock.
"""
from __future__ import annotations

import math
from array import array
from enum import IntEnum, unique

import numpy as np
from numba import njit

from estimator import codec as codec_module
from estimator import kernelcache
from estimator.codec import (FRAME_LENGTH, MAX_SIGNALS, MSG, N_SOURCES, NO_SLOT, OUTPUT_MESSAGES, SIG, STATUS, Codec,
                             decode_values, e2e_crc, encode_frame, fill_derived_sources)
from estimator.config import Config
from estimator.errors import EstimatorError, LogError
from estimator.kernels import step
from estimator.kernels.slots import (FIRST_OK_SLOT, IN, INPUT_MESSAGES, N_INPUTS, N_OUTPUTS, N_PARAMS, N_STATE, OUT,
                                     WHEELS, ForceSource, P)

class KernelArrayError(EstimatorError, ValueError):
    """An array handed to the jitted kernels has the wrong dtype, shape, layout or index values."""


QUEUE_CAPACITY = 4096  # frames per cycle; more are dropped and counted (a CAN bus carries < 100 per 10 ms)
CAN_ERR_BUSOFF = 0x40  # SocketCAN error class bit in the error frame's ID (linux/can/error.h)
COUNTER_MODULO = 16
# STATUS= words for an axle's ForceSource (EST_DIAG FRONT_FORCE_SOURCE / REAR_FORCE_SOURCE)
SOURCE_WORDS = {ForceSource.HELD: "held", ForceSource.HUBS: "hubs", ForceSource.MODEL: "model"}


@unique
class FLAG(IntEnum):
    """Bits of a queued frame's flags."""

    EXTENDED = 1
    FD = 2
    ERROR = 4
    REMOTE = 8


@unique
class CNT(IntEnum):
    """Event counters since start (int64 array shared by the kernel and the shell)."""

    E2E_ERRORS = 0  # frames on an input ID rejected (CRC, counter, DLC, FD, raw range) or kept minus a value
    CRC_ERRORS = 1
    COUNTER_ERRORS = 2  # stuck (repeated) or jumping counter
    DLC_ERRORS = 3
    FD_FRAMES = 4  # CAN FD frames on an input ID (the contract is classic CAN)
    RANGE_ERRORS = 5  # raw values outside the DBC range
    UNKNOWN_FRAMES = 6  # IDs not in vehicle.dbc, extended IDs, remote frames (ignored)
    ERROR_FRAMES = 7  # CAN error frames received
    BUS_OFF = 8  # error frames reporting bus-off
    LINK_ERRORS = 9  # interface errors reported by the bus layer (counted as bus errors)
    OVERRUNS = 10  # missed deadlines (set by the loop)
    BUS_FAULT = 11  # 1 while an interface fault has not yet been reported in a sent status frame
    DROPPED_FRAMES = 12  # frames beyond QUEUE_CAPACITY in one cycle
    CYCLES = 13
    ACCEPTED_FRAMES = 14
    CLOCK_JUMPS = 15  # cycles whose time went backwards
    LOST_FRAMES = 16  # frames never received, inferred from counter steps within MaxDeltaCounter (accepted)


N_COUNTERS = len(CNT)
_EXTENDED, _FD, _ERROR, _REMOTE = int(FLAG.EXTENDED), int(FLAG.FD), int(FLAG.ERROR), int(FLAG.REMOTE)


@unique
class TRK(IntEnum):
    """Columns of the per-input-message tracking array (float64[n_inputs, len(TRK)])."""

    LAST_GOOD_T = 0  # [s] time of the last accepted frame (-inf: none yet)
    LAST_RX_T = 1  # [s] time of the last frame with a valid CRC (counter resync after silence)
    LAST_COUNTER = 2  # [-] last counter seen with a valid CRC (-1: resync)
    BAD_RUN = 3  # [-] consecutive rejected frames (saturates at the invalid limit)
    SKIPPED = 4  # [-] frames rejected before the counter check (FD, DLC, CRC) since the last counter seen


@unique
class CLK(IntEnum):
    """Slots of the clock array."""

    LAST_T = 0  # [s] time of the previous cycle
    STARTED = 1  # [-] 1 after the first cycle


@njit(cache=True)
def _reject(m, reason, track, counters, bad_limit):
    counters[CNT.E2E_ERRORS] += 1
    counters[reason] += 1
    track[m, TRK.BAD_RUN] = min(track[m, TRK.BAD_RUN] + 1.0, bad_limit)


@njit(cache=True)
def _reject_unread(m, reason, track, counters, bad_limit):
    """Reject a frame whose counter cannot be trusted: it still used up one counter value of the sender."""
    _reject(m, reason, track, counters, bad_limit)
    track[m, TRK.SKIPPED] += 1.0


@njit(cache=True)
def _ingest(t, n_frames, frame_t, frame_id, frame_dlc, frame_flags, frame_data, id_to_input, dec_msg, dec_sig,
            dec_scale, crc_table, data_ids, max_delta_counter, timeouts, bad_limit, inputs, track, counters, values,
            in_range):
    """Check and decode queued frames into inputs (values of rejected frames are never written).

    E2E Profile 2: the CRC's Data ID is data_ids[m, counter] (the DataIDList, one per counter value). The
    counter may advance by 1 .. max_delta_counter beyond the unreadable frames seen since the last one
    (AUTOSAR MaxDeltaCounter: the steps above 1 are frames lost, counted in LOST_FRAMES); a repeat or a bigger
    jump is rejected, and the next frame resyncs from it.
    """
    for i in range(n_frames):
        flags = frame_flags[i]
        ident = frame_id[i]
        if flags & FLAG.ERROR:
            counters[CNT.ERROR_FRAMES] += 1
            if ident & CAN_ERR_BUSOFF:
                counters[CNT.BUS_OFF] += 1
            continue
        if (flags & (FLAG.EXTENDED | FLAG.REMOTE)) or ident < 0 or ident >= id_to_input.shape[0] \
                or id_to_input[ident] < 0:
            counters[CNT.UNKNOWN_FRAMES] += 1
            continue
        m = id_to_input[ident]
        tf = min(frame_t[i], t)
        data = frame_data[i]
        if flags & FLAG.FD:
            _reject_unread(m, CNT.FD_FRAMES, track, counters, bad_limit)
            continue
        if frame_dlc[i] != dec_msg[m, MSG.DLC]:
            _reject_unread(m, CNT.DLC_ERRORS, track, counters, bad_limit)
            continue
        counter = data[1] & 0xF
        if e2e_crc(data, data_ids[m, counter], crc_table) != data[0]:
            _reject_unread(m, CNT.CRC_ERRORS, track, counters, bad_limit)
            continue
        # counter: +1 per frame, counting the unreadable frames since the last one, plus up to
        # max_delta_counter - 1 frames lost; a repeat (stuck) or a bigger step (jump) is rejected. Resync on the
        # first frame after a silence longer than the timeout.
        expected_ok = True
        lost = 0
        if track[m, TRK.LAST_COUNTER] >= 0.0 and tf - track[m, TRK.LAST_RX_T] <= timeouts[m]:
            delta = (counter - int(track[m, TRK.LAST_COUNTER])) % COUNTER_MODULO
            unexplained = (delta - int(track[m, TRK.SKIPPED])) % COUNTER_MODULO  # 1: the very next frame
            expected_ok = delta != 0 and 1 <= unexplained <= max_delta_counter
            lost = unexplained - 1
        track[m, TRK.LAST_COUNTER] = counter
        track[m, TRK.LAST_RX_T] = tf
        track[m, TRK.SKIPPED] = 0.0
        if not expected_ok:
            _reject(m, CNT.COUNTER_ERRORS, track, counters, bad_limit)
            continue
        counters[CNT.LOST_FRAMES] += lost
        out_of_range = decode_values(data, m, dec_msg, dec_sig, dec_scale, values, in_range)
        rejected = False
        for s in range(dec_msg[m, MSG.N_SIGNALS]):
            if in_range[s] == 0.0 and dec_sig[m, s, SIG.OK_SLOT] == NO_SLOT:
                rejected = True
        if rejected:
            _reject(m, CNT.RANGE_ERRORS, track, counters, bad_limit)
            continue
        if out_of_range:  # only values with a fallback are out of range: the frame is kept, they are not
            counters[CNT.E2E_ERRORS] += 1
            counters[CNT.RANGE_ERRORS] += 1
        for s in range(dec_msg[m, MSG.N_SIGNALS]):
            ok_slot = dec_sig[m, s, SIG.OK_SLOT]
            if ok_slot != NO_SLOT:
                inputs[ok_slot] = in_range[s]
            if in_range[s] != 0.0:
                inputs[dec_sig[m, s, SIG.SLOT]] = values[s]
        track[m, TRK.LAST_GOOD_T] = tf
        track[m, TRK.BAD_RUN] = 0.0
        counters[CNT.ACCEPTED_FRAMES] += 1


@njit(cache=True)
def cycle_kernel(t, n_frames, frame_t, frame_id, frame_dlc, frame_flags, frame_data,
                 id_to_input, dec_msg, dec_sig, dec_scale, enc_msg, enc_sig, enc_scale, crc_table, data_ids,
                 max_delta_counter, timeouts, bad_limit, params, inputs, state, outputs,
                 track, counters, clock, out_counters, held_raw, sources, values, in_range, out_data):
    """One whole cycle at time t [s]: ingest frames, timeouts/validity, cycle_step, encode out_data[4, 8]."""
    n_messages = track.shape[0]
    # time since the previous cycle; a clock that stepped back restarts the ages of fresh messages
    if clock[CLK.STARTED] == 0.0:
        dt = params[P.DT]
    elif t < clock[CLK.LAST_T]:
        counters[CNT.CLOCK_JUMPS] += 1
        for m in range(n_messages):
            if clock[CLK.LAST_T] - track[m, TRK.LAST_GOOD_T] <= timeouts[m]:
                track[m, TRK.LAST_GOOD_T] = t
            else:
                track[m, TRK.LAST_GOOD_T] = -np.inf
            track[m, TRK.LAST_RX_T] = -np.inf
        dt = params[P.DT]
    else:
        dt = t - clock[CLK.LAST_T]
    clock[CLK.LAST_T] = t
    clock[CLK.STARTED] = 1.0

    _ingest(t, n_frames, frame_t, frame_id, frame_dlc, frame_flags, frame_data, id_to_input, dec_msg, dec_sig,
            dec_scale, crc_table, data_ids, max_delta_counter, timeouts, bad_limit, inputs, track, counters, values,
            in_range)

    timeout_mask = 0
    invalid_mask = 0
    for m in range(n_messages):
        fresh = t - track[m, TRK.LAST_GOOD_T] <= timeouts[m]
        invalid = track[m, TRK.BAD_RUN] >= bad_limit
        if not fresh:
            timeout_mask |= 1 << m
        if invalid:
            invalid_mask |= 1 << m
        inputs[FIRST_OK_SLOT + m] = 1.0 if fresh and not invalid else 0.0
    inputs[IN.DT] = dt

    step.cycle_step(params, inputs, state, outputs)
    counters[CNT.CYCLES] += 1

    for j in range(N_OUTPUTS):
        sources[j] = outputs[j]
    sources[N_OUTPUTS + STATUS.MODE] = params[P.MODE]
    sources[N_OUTPUTS + STATUS.BUS_FAULT] = 1.0 if counters[CNT.BUS_FAULT] else 0.0
    sources[N_OUTPUTS + STATUS.TIMEOUT_MASK] = timeout_mask
    sources[N_OUTPUTS + STATUS.INVALID_MASK] = invalid_mask
    sources[N_OUTPUTS + STATUS.E2E_ERRORS] = counters[CNT.E2E_ERRORS]
    sources[N_OUTPUTS + STATUS.OVERRUNS] = counters[CNT.OVERRUNS]
    sources[N_OUTPUTS + STATUS.BUS_ERRORS] = counters[CNT.ERROR_FRAMES] + counters[CNT.LINK_ERRORS]
    fill_derived_sources(outputs, sources)  # EST_DIAG's per-tire bits of OUT.HUB_FAULTS
    for k in range(out_data.shape[0]):
        encode_frame(sources, k, enc_msg, enc_sig, enc_scale, out_counters[k], held_raw, crc_table, out_data[k])
        out_counters[k] = (out_counters[k] + 1) % COUNTER_MODULO
    return timeout_mask, invalid_mask


@njit(cache=True)
def log_kernel(period, timestamps, ids, dlcs, flags, data,
               id_to_input, dec_msg, dec_sig, dec_scale, enc_msg, enc_sig, enc_scale, crc_table, data_ids,
               max_delta_counter, timeouts, bad_limit, params, inputs, state, outputs,
               track, counters, clock, out_counters, held_raw, sources, values, in_range,
               out_t, out_ids, out_data, outputs_matrix):
    """Cycles at t0 + k * period over a time-sorted log; frames with timestamp <= t_k feed cycle k."""
    n = timestamps.shape[0]
    n_out = out_data.shape[1]
    t0 = timestamps[0]
    start = 0
    timeout_mask, invalid_mask = 0, 0
    for k in range(outputs_matrix.shape[0]):
        t = t0 + k * period
        stop = start
        while stop < n and timestamps[stop] <= t + 1e-9:
            stop += 1
        timeout_mask, invalid_mask = cycle_kernel(
            t, stop - start, timestamps[start:stop], ids[start:stop], dlcs[start:stop], flags[start:stop],
            data[start:stop], id_to_input, dec_msg, dec_sig, dec_scale, enc_msg, enc_sig, enc_scale, crc_table,
            data_ids, max_delta_counter, timeouts, bad_limit, params, inputs, state, outputs,
            track, counters, clock, out_counters, held_raw, sources, values, in_range, out_data[k])
        for j in range(n_out):
            out_t[k * n_out + j] = t
            out_ids[k * n_out + j] = enc_msg[j, MSG.FRAME_ID]
        outputs_matrix[k] = outputs
        start = stop
    return timeout_mask, invalid_mask


def e2e_data_ids(config: Config, codec: Codec) -> np.ndarray:
    """int64[n_inputs, 16]: the E2E Profile 2 DataIDList of each input message, indexed by counter value.

    [can] e2e_data_id_lists gives it per message name; a message not listed uses frame_id & 0xFF for every
    counter value (what the shipped ECUs, firmware_sim and the logs use).
    """
    table = np.zeros((len(INPUT_MESSAGES), COUNTER_MODULO), dtype=np.int64)
    lists = dict(config.can.e2e_data_id_lists)
    for m, (name, frame_id) in enumerate(zip(INPUT_MESSAGES, codec.input_ids)):
        table[m] = lists.get(name, (frame_id & 0xFF,) * COUNTER_MODULO)
    return table


kernelcache.refresh_estimator_caches()  # numba tracks only each function's own file


def _source_word(value: float) -> str:
    """held | hubs | model (as EST_DIAG's *_FORCE_SOURCE), or the raw value if the kernel wrote another."""
    try:
        return SOURCE_WORDS[ForceSource(int(value))]
    except ValueError:
        return f"{value:g}"


def _hub_fault_words(mask: float) -> str:
    """The flagged tires of OUT.HUB_FAULTS joined by '+' (FL+RR), or none."""
    bits = int(mask) if math.isfinite(mask) else 0
    flagged = [w for i, w in enumerate(WHEELS) if bits >> i & 1]
    return "+".join(flagged) if flagged else "none"


class Estimator:
    """Frames in, EST_* frames out, one jitted call per cycle (see the module docstring).

    Times are in seconds on any monotonic clock the caller chooses (the loop's, or a log's).
    """

    def __init__(self, config: Config, codec: Codec | None = None):
        self.config = config
        self.codec = codec if codec is not None else codec_module.load_codec()
        self.params = config.to_params()
        self.state = step.new_state(self.params)
        self.inputs = np.zeros(N_INPUTS)
        self.outputs = np.zeros(N_OUTPUTS)
        n_in, n_out = len(INPUT_MESSAGES), len(self.codec.output_ids)
        self._timeouts = self.codec.timeouts_s(config.estimator.timeout_factor)
        self._bad_limit = float(config.estimator.bad_frames_to_invalid)
        self._data_ids = e2e_data_ids(config, self.codec)
        self._max_delta_counter = int(config.can.e2e_max_delta_counter)
        self._track = np.zeros((n_in, len(TRK)))
        self._track[:, TRK.LAST_GOOD_T] = -np.inf
        self._track[:, TRK.LAST_RX_T] = -np.inf
        self._track[:, TRK.LAST_COUNTER] = -1.0
        self._counters = np.zeros(N_COUNTERS, dtype=np.int64)
        self._clock = np.zeros(len(CLK))
        self._out_counters = np.zeros(n_out, dtype=np.int64)
        self._held_raw = np.zeros((n_out, MAX_SIGNALS), dtype=np.int64)
        self._sources = np.zeros(N_SOURCES)
        self._values = np.zeros(MAX_SIGNALS)
        self._in_range = np.zeros(MAX_SIGNALS)
        self._out_data = np.zeros((n_out, FRAME_LENGTH), dtype=np.uint8)
        # the frame queue of the current cycle: stdlib arrays (cheap item writes from Python) seen by the
        # kernel through zero-copy numpy views
        self._a_t = array("d", bytes(8 * QUEUE_CAPACITY))
        self._a_id = array("q", bytes(8 * QUEUE_CAPACITY))
        self._a_dlc = array("q", bytes(8 * QUEUE_CAPACITY))
        self._a_flags = array("q", bytes(8 * QUEUE_CAPACITY))
        self._q_bytes = bytearray(QUEUE_CAPACITY * FRAME_LENGTH)
        self._q_t = np.frombuffer(self._a_t, dtype=np.float64)
        self._q_id = np.frombuffer(self._a_id, dtype=np.int64)
        self._q_dlc = np.frombuffer(self._a_dlc, dtype=np.int64)
        self._q_flags = np.frombuffer(self._a_flags, dtype=np.int64)
        self._q_data = np.frombuffer(self._q_bytes, dtype=np.uint8).reshape(QUEUE_CAPACITY, FRAME_LENGTH)
        self._queued = 0
        self._timeout_mask = (1 << n_in) - 1
        self._invalid_mask = 0
        self._last_valid = {"front": None, "rear": None}  # (C [N/rad], variance [(N/rad)^2]) when last valid
        self._prior: tuple[float, float, float, float] | None = None
        self._check_kernel_boundary()

    def _check_kernel_boundary(self) -> None:
        """Check once, at start-up, every array the kernels will index (numba does no bounds checks: a short
        or mistyped array would corrupt memory silently). Raises KernelArrayError naming the array."""
        c = self.codec
        n_in, n_out = len(INPUT_MESSAGES), len(c.output_ids)
        if n_out != len(OUTPUT_MESSAGES):
            raise KernelArrayError(f"codec: expected {len(OUTPUT_MESSAGES)} output messages, got {n_out}")
        cols_msg, cols_sig, cols_scale = len(codec_module.MSG), len(codec_module.SIG), len(codec_module.SCALE)
        expected = (
            ("frame queue t", self._q_t, np.float64, (QUEUE_CAPACITY,)),
            ("frame queue id", self._q_id, np.int64, (QUEUE_CAPACITY,)),
            ("frame queue dlc", self._q_dlc, np.int64, (QUEUE_CAPACITY,)),
            ("frame queue flags", self._q_flags, np.int64, (QUEUE_CAPACITY,)),
            ("frame queue data", self._q_data, np.uint8, (QUEUE_CAPACITY, FRAME_LENGTH)),
            ("codec id_to_input", c.id_to_input, np.int64, (codec_module.MAX_STANDARD_ID + 1,)),
            ("codec dec_msg", c.dec_msg, np.int64, (n_in, cols_msg)),
            ("codec dec_sig", c.dec_sig, np.int64, (n_in, MAX_SIGNALS, cols_sig)),
            ("codec dec_scale", c.dec_scale, np.float64, (n_in, MAX_SIGNALS, cols_scale)),
            ("codec enc_msg", c.enc_msg, np.int64, (n_out, cols_msg)),
            ("codec enc_sig", c.enc_sig, np.int64, (n_out, MAX_SIGNALS, cols_sig)),
            ("codec enc_scale", c.enc_scale, np.float64, (n_out, MAX_SIGNALS, cols_scale)),
            ("codec crc_table", c.crc_table, np.uint8, (256,)),
            ("timeouts", self._timeouts, np.float64, (n_in,)),
            ("e2e data_ids", self._data_ids, np.int64, (n_in, COUNTER_MODULO)),
            ("params", self.params, np.float64, (N_PARAMS,)),
            ("inputs", self.inputs, np.float64, (N_INPUTS,)),
            ("state", self.state, np.float64, (N_STATE,)),
            ("outputs", self.outputs, np.float64, (N_OUTPUTS,)),
            ("track", self._track, np.float64, (n_in, len(TRK))),
            ("counters", self._counters, np.int64, (N_COUNTERS,)),
            ("clock", self._clock, np.float64, (len(CLK),)),
            ("out_counters", self._out_counters, np.int64, (n_out,)),
            ("held_raw", self._held_raw, np.int64, (n_out, MAX_SIGNALS)),
            ("sources", self._sources, np.float64, (N_SOURCES,)),
            ("values", self._values, np.float64, (MAX_SIGNALS,)),
            ("in_range", self._in_range, np.float64, (MAX_SIGNALS,)),
            ("out_data", self._out_data, np.uint8, (n_out, FRAME_LENGTH)),
        )
        for name, value, dtype, shape in expected:
            if not isinstance(value, np.ndarray):
                raise KernelArrayError(f"{name}: expected a numpy array, got {type(value).__name__}")
            if value.dtype != dtype or value.shape != shape or not value.flags.c_contiguous:
                raise KernelArrayError(
                    f"{name}: expected {np.dtype(dtype).name}{list(shape)} C-contiguous, got "
                    f"{value.dtype.name}{list(value.shape)}{'' if value.flags.c_contiguous else ' non-contiguous'}")
        if FIRST_OK_SLOT + n_in > N_INPUTS:
            raise KernelArrayError(f"inputs: {n_in} availability slots from {FIRST_OK_SLOT} exceed {N_INPUTS}")
        # the index values the kernels use to address other arrays
        if self._data_ids.min() < 0 or self._data_ids.max() > 255:
            raise KernelArrayError("e2e data_ids: Data IDs must be 0 .. 255")
        if not 1 <= self._max_delta_counter < COUNTER_MODULO:
            raise KernelArrayError(f"e2e max_delta_counter: expected 1 .. 15, got {self._max_delta_counter}")
        if c.id_to_input.min() < -1 or c.id_to_input.max() >= n_in:
            raise KernelArrayError(f"codec id_to_input: values must be -1 or 0 .. {n_in - 1}")
        for name, msg, sig, slots in (("dec", c.dec_msg, c.dec_sig, N_INPUTS), ("enc", c.enc_msg, c.enc_sig,
                                                                                 N_SOURCES)):
            n_signals = msg[:, codec_module.MSG.N_SIGNALS]
            if n_signals.min() < 0 or n_signals.max() > MAX_SIGNALS:
                raise KernelArrayError(f"codec {name}_msg: N_SIGNALS must be 0 .. {MAX_SIGNALS}")
            for k in range(msg.shape[0]):
                used = sig[k, :n_signals[k]]
                start, length = used[:, codec_module.SIG.START], used[:, codec_module.SIG.LENGTH]
                slot, ok_slot = used[:, codec_module.SIG.SLOT], used[:, codec_module.SIG.OK_SLOT]
                if used.size and (start.min() < 0 or length.min() < 1 or (start + length).max() > 64):
                    raise KernelArrayError(f"codec {name}_sig[{k}]: bit field outside the 64-bit frame")
                if used.size and (slot.min() < 0 or slot.max() >= slots):
                    raise KernelArrayError(f"codec {name}_sig[{k}]: SLOT outside 0 .. {slots - 1}")
                if name == "dec" and used.size and ((ok_slot != NO_SLOT) & ((ok_slot < 0) | (ok_slot >= N_INPUTS))).any():
                    raise KernelArrayError(f"codec dec_sig[{k}]: OK_SLOT outside 0 .. {N_INPUTS - 1}")

    # ---------------------------------------------------------------- frames and cycles
    def handle_frame(self, t: float, arbitration_id: int, data: bytes, *, is_extended: bool = False,
                     is_fd: bool = False, is_error: bool = False, is_remote: bool = False) -> None:
        """Queue one received frame (checked in the next run_cycle). t [s] on the caller's clock."""
        n = self._queued
        if n >= QUEUE_CAPACITY:
            self._counters[CNT.DROPPED_FRAMES] += 1
            return
        self._a_t[n] = t
        self._a_id[n] = arbitration_id
        length = len(data)
        self._a_dlc[n] = length
        self._a_flags[n] = ((_EXTENDED if is_extended else 0) | (_FD if is_fd else 0)
                            | (_ERROR if is_error else 0) | (_REMOTE if is_remote else 0))
        offset = n * FRAME_LENGTH
        if length >= FRAME_LENGTH:
            self._q_bytes[offset:offset + FRAME_LENGTH] = data[:FRAME_LENGTH]
        else:
            self._q_bytes[offset:offset + FRAME_LENGTH] = bytes(data).ljust(FRAME_LENGTH, b"\0")
        self._queued = n + 1

    def handle_message(self, t: float, message) -> None:
        """Queue one python-can Message (duck-typed: arbitration_id, data, is_* flags); same as handle_frame."""
        n = self._queued
        if n >= QUEUE_CAPACITY:
            self._counters[CNT.DROPPED_FRAMES] += 1
            return
        data = message.data
        self._a_t[n] = t
        self._a_id[n] = message.arbitration_id
        length = len(data)
        self._a_dlc[n] = length
        self._a_flags[n] = ((_EXTENDED if message.is_extended_id else 0) | (_FD if message.is_fd else 0)
                            | (_ERROR if message.is_error_frame else 0)
                            | (_REMOTE if message.is_remote_frame else 0))
        offset = n * FRAME_LENGTH
        if length == FRAME_LENGTH:
            self._q_bytes[offset:offset + FRAME_LENGTH] = data
        elif length > FRAME_LENGTH:
            self._q_bytes[offset:offset + FRAME_LENGTH] = data[:FRAME_LENGTH]
        else:
            self._q_bytes[offset:offset + FRAME_LENGTH] = bytes(data).ljust(FRAME_LENGTH, b"\0")
        self._queued = n + 1

    def run_cycle(self, t: float) -> list[tuple[int, bytes]]:
        """One cycle at time t [s]; returns the EST_* frames as (frame_id, 8 data bytes)."""
        c = self.codec
        n = self._queued
        self._queued = 0
        self._timeout_mask, self._invalid_mask = cycle_kernel(
            t, n, self._q_t, self._q_id, self._q_dlc, self._q_flags, self._q_data,
            c.id_to_input, c.dec_msg, c.dec_sig, c.dec_scale, c.enc_msg, c.enc_sig, c.enc_scale, c.crc_table,
            self._data_ids, self._max_delta_counter, self._timeouts, self._bad_limit, self.params, self.inputs,
            self.state, self.outputs,
            self._track, self._counters, self._clock, self._out_counters, self._held_raw, self._sources,
            self._values, self._in_range, self._out_data)
        self._remember_valid()
        data = self._out_data
        ids = c.output_ids
        return [(ids[0], data[0].tobytes()), (ids[1], data[1].tobytes()), (ids[2], data[2].tobytes()),
                (ids[3], data[3].tobytes())]

    def run_log(self, timestamps, ids, dlcs, data, flags=None):
        """Replay a time-sorted log through the cycle kernel at the configured rate, on the log's clock.

        timestamps [s] float64[n], ids int[n], dlcs int[n], data uint8[n, 8], flags int[n] (FLAG bits) or None.
        Returns (out_timestamps [s] float64[4m], out_ids int64[4m], out_data uint8[4m, 8],
        outputs_matrix float64[m, N_OUTPUTS]) for the m cycles t0 + k * period, k = 0 .. m-1, that cover the log
        (t0 = the first timestamp). The estimator's state and counters carry on afterwards.
        """
        timestamps = np.ascontiguousarray(timestamps, dtype=np.float64)
        n = timestamps.shape[0]
        if n == 0:
            raise LogError("empty log: no frames to replay")
        if np.any(np.diff(timestamps) < 0.0) or not np.all(np.isfinite(timestamps)):
            raise LogError("log timestamps must be finite and sorted")
        ids = np.ascontiguousarray(ids, dtype=np.int64)
        dlcs = np.ascontiguousarray(dlcs, dtype=np.int64)
        data = np.ascontiguousarray(data, dtype=np.uint8)
        if data.shape != (n, FRAME_LENGTH) or ids.shape != (n,) or dlcs.shape != (n,):
            raise LogError(f"log arrays disagree: {n} timestamps, ids {ids.shape}, dlcs {dlcs.shape}, "
                           f"data {data.shape} (expected ({n}, 8))")
        flags = np.zeros(n, dtype=np.int64) if flags is None else np.ascontiguousarray(flags, dtype=np.int64)
        period = self.config.period_s
        cycles = int(math.ceil((timestamps[-1] - timestamps[0]) / period - 1e-9)) + 1  # the last covers the end
        c = self.codec
        n_out = len(c.output_ids)
        out_t = np.zeros(cycles * n_out)
        out_ids = np.zeros(cycles * n_out, dtype=np.int64)
        out_data = np.zeros((cycles, n_out, FRAME_LENGTH), dtype=np.uint8)
        outputs_matrix = np.zeros((cycles, N_OUTPUTS))
        self._timeout_mask, self._invalid_mask = log_kernel(period, timestamps, ids, dlcs, flags, data,
                   c.id_to_input, c.dec_msg, c.dec_sig, c.dec_scale, c.enc_msg, c.enc_sig, c.enc_scale, c.crc_table,
                   self._data_ids, self._max_delta_counter, self._timeouts, self._bad_limit, self.params,
                   self.inputs, self.state, self.outputs,
                   self._track, self._counters, self._clock, self._out_counters, self._held_raw, self._sources,
                   self._values, self._in_range, out_t, out_ids, out_data, outputs_matrix)
        self._remember_valid()
        return out_t, out_ids, out_data.reshape(cycles * n_out, FRAME_LENGTH), outputs_matrix

    # ---------------------------------------------------------------- status, set by the loop
    def note_overruns(self, count: int = 1) -> None:
        self._counters[CNT.OVERRUNS] += count

    def note_link_error(self) -> None:
        """The interface went down or away: counted as a bus error, BUS_FAULT until a status frame went out."""
        self._counters[CNT.LINK_ERRORS] += 1
        self._counters[CNT.BUS_FAULT] = 1

    def note_link_down(self) -> None:
        """The interface is still down: BUS_FAULT stays set."""
        self._counters[CNT.BUS_FAULT] = 1

    def status_sent(self) -> None:
        """The last EST_STATUS frame reached the bus: the BUS_FAULT it carried has been reported."""
        if self._sources[N_OUTPUTS + STATUS.BUS_FAULT]:
            self._counters[CNT.BUS_FAULT] = 0

    @property
    def status(self) -> dict[str, int]:
        """Counters since start and the masks of the last cycle (bit order of slots.INPUT_MESSAGES)."""
        status = {name.lower(): int(self._counters[member]) for name, member in CNT.__members__.items()}
        status["bus_fault"] = bool(self._counters[CNT.BUS_FAULT])
        status["bus_errors"] = int(self._counters[CNT.ERROR_FRAMES] + self._counters[CNT.LINK_ERRORS])
        status["timeout_mask"] = int(self._timeout_mask)
        status["invalid_mask"] = int(self._invalid_mask)
        return status

    def summary(self) -> str:
        """One line for sd_notify STATUS= and the log."""
        s, o = self.status, self.outputs
        return (f"mode={self.config.estimator.mode} cycles={s['cycles']} "
                f"cf={o[OUT.CF]:.0f}{'' if o[OUT.CF_VALID] else '?'} cr={o[OUT.CR]:.0f}"
                f"{'' if o[OUT.CR_VALID] else '?'} beta_deg={math.degrees(o[OUT.BETA]):.2f}"
                f"{'' if o[OUT.BETA_VALID] else '?'} front={_source_word(o[OUT.FRONT_SOURCE])} "
                f"rear={_source_word(o[OUT.REAR_SOURCE])} hub_faults={_hub_fault_words(o[OUT.HUB_FAULTS])} "
                f"timeout=0x{s['timeout_mask']:03x} "
                f"invalid=0x{s['invalid_mask']:03x} e2e={s['e2e_errors']} overruns={s['overruns']} "
                f"bus_errors={s['bus_errors']}{' BUS_FAULT' if s['bus_fault'] else ''}")

    # ---------------------------------------------------------------- persistence
    def _remember_valid(self) -> None:
        o = self.outputs
        if o[OUT.CF_VALID] and math.isfinite(o[OUT.CF]) and math.isfinite(o[OUT.CF_STD]):
            self._last_valid["front"] = (float(o[OUT.CF]), float(o[OUT.CF_STD]) ** 2)
        if o[OUT.CR_VALID] and math.isfinite(o[OUT.CR]) and math.isfinite(o[OUT.CR_STD]):
            self._last_valid["rear"] = (float(o[OUT.CR]), float(o[OUT.CR_STD]) ** 2)

    def learned_stiffness(self) -> tuple[float, float, float, float] | None:
        """(C_f, C_r [N/rad], var C_f, var C_r [(N/rad)^2]) as last valid, None if never.

        An axle without a valid estimate in this run gives the restored prior as it was saved (its variance
        not inflated), so restarts without excitation never widen the saved prior.
        """
        front, rear = self._last_valid["front"], self._last_valid["rear"]
        if self._prior is not None:
            front = front or (self._prior[0], self._prior[2])
            rear = rear or (self._prior[1], self._prior[3])
        if front is None or rear is None:
            return None
        return front[0], rear[0], front[1], rear[1]

    def restore(self, front_stiffness: float, rear_stiffness: float, front_variance: float,
                rear_variance: float, inflation: float = 1.0) -> None:
        """Use persisted C_f, C_r [N/rad] with their variances [(N/rad)^2] as the prior.

        The filters start from the variances x inflation (the road may have changed since the save); what is
        saved again is the filters' own learned variance, or, for an axle never valid in this run, the
        variance as given here (never the inflated one).
        """
        self._prior = (front_stiffness, rear_stiffness, front_variance, rear_variance)
        step.restore_prior(self.params, self.state, front_stiffness, rear_stiffness, front_variance * inflation,
                           rear_variance * inflation)
