"""The estimator core: frames in, one jitted call per cycle, EST_* frames out. No I/O, no clock of its own.

:class:`Estimator` queues received frames (:meth:`~Estimator.handle_frame`, or a batch with
:meth:`~Estimator.queue_frames`) and runs one cycle at a time (:meth:`~Estimator.run_cycle`, or
:meth:`~Estimator.cycle`, which leaves the frames in the preallocated ``out_frames``). The whole cycle is one
numba call, :func:`cycle_kernel`: :mod:`estimator.ingest` checks the queued frames (DLC, E2E CRC, counter, raw
range, and the input-intrusion checks published in EST_DIAG INTRUSION_MASK / INTRUSION_OUTPUT_MASK), tracks the
age of every input message (timeout = timeout_factor x its DBC cycle time) and its run of consecutive bad frames
(``bad_frames_to_invalid`` of them mark the input invalid, as opendbc does) and assembles the IN array; the
kernel then calls :func:`estimator.kernels.step.cycle_step` and encodes EST_STIFFNESS, EST_SIDESLIP, EST_STATUS
and EST_DIAG with COUNTER (+1 mod 16) and CHECKSUM. The kernel takes its arrays in named tuples
(:class:`~estimator.ingest.Frames`, :class:`~estimator.ingest.InputLayout`, :class:`OutputLayout`,
:class:`~estimator.ingest.Tracking`, :class:`Model`, :class:`CycleState`).
:meth:`~Estimator.run_log` replays a whole pre-parsed log through the same kernel on the log's own clock.
"""
from __future__ import annotations

import math
import struct
from collections import namedtuple
from enum import IntEnum, unique

import numpy as np
from numba import njit, typeof, types
from numba.experimental import structref

from estimator import codec as codec_module
from estimator import ingest, kernelcache
from estimator.codec import (FRAME_LENGTH, MAX_SIGNALS, MSG, N_SOURCES, NO_SLOT, OUTPUT_MESSAGES, STATUS, Codec,
                             encode_frame, fill_derived_sources)
from estimator.config import Config
from estimator.errors import EstimatorError, LogError
from estimator.ingest import CNT, COUNTER_MODULO, EXTENDED, ERROR, FD, N_COUNTERS, REMOTE, TRK, Frames
from estimator.ingest import FLAG  # noqa: F401 - the flag bits' home before ingest.py (estimator.replay imports it)
from estimator.kernels import step
from estimator.kernels.slots import (FIRST_OK_SLOT, IN, INPUT_MESSAGES, N_INPUTS, N_OUTPUTS, N_PARAMS, N_STATE, OUT,
                                     WHEELS, ForceSource, P)


class KernelArrayError(EstimatorError, ValueError):
    """An array handed to the jitted kernels has the wrong dtype, shape, layout or index values."""


QUEUE_CAPACITY = 4096  # frames per cycle; more are dropped and counted (a CAN bus carries < 100 per 10 ms)
# STATUS= words for an axle's ForceSource (EST_DIAG FRONT_FORCE_SOURCE / REAR_FORCE_SOURCE)
SOURCE_WORDS = {ForceSource.HELD: "held", ForceSource.HUBS: "hubs", ForceSource.MODEL: "model"}
# slots read by Python every cycle, as plain ints (an IntEnum member costs ~0.2 us to look up and to index with)
_CF, _CF_STD, _CF_VALID, _CF_NOMINAL = int(OUT.CF), int(OUT.CF_STD), int(OUT.CF_VALID), int(OUT.CF_NOMINAL)
_CR, _CR_STD, _CR_VALID, _CR_NOMINAL = int(OUT.CR), int(OUT.CR_STD), int(OUT.CR_VALID), int(OUT.CR_NOMINAL)
_DROPPED_FRAMES, _BUS_FAULT = int(CNT.DROPPED_FRAMES), int(CNT.BUS_FAULT)
_BUS_FAULT_SOURCE = N_OUTPUTS + int(STATUS.BUS_FAULT)
# one queued frame: t [s], id, dlc [byte], flags (FLAG bits), the first 8 data bytes (shorter data zero-padded)
_RECORD = struct.Struct(f"=dqqq{FRAME_LENGTH}s")
_RECORD_SIZE = _RECORD.size  # [byte]


@unique
class CLK(IntEnum):
    """Slots of the clock array."""

    LAST_T = 0  # [s] time of the previous cycle
    STARTED = 1  # [-] 1 after the first cycle


# The encode tables of the codec: enc_msg, enc_sig, enc_scale and the E2E crc_table.
OutputLayout = namedtuple("OutputLayout", "enc_msg enc_sig enc_scale crc_table")
# The kernels' own views: params, inputs [SI], state, outputs [SI] (kernels/slots.py names their slots).
Model = namedtuple("Model", "params inputs state outputs")
# What one cycle carries to the next besides the model: clock float64[len(CLK)], the output COUNTERs
# out_counters int64[n_out], the last raw value sent per output signal held_raw int64[n_out, MAX_SIGNALS], and
# the encode source vector sources float64[N_SOURCES].
CycleState = namedtuple("CycleState", "clock out_counters held_raw sources")


@njit(cache=True)
def cycle_kernel(t, frames, first, end, input_layout, output_layout, tracking, model, cycle_state, out_data):
    """One whole cycle at t [s]: ingest frames first .. end-1, timeouts/validity, cycle_step, encode out_data[4, 8]."""
    params, inputs, outputs = model.params, model.inputs, model.outputs
    clock, counters, sources = cycle_state.clock, tracking.counters, cycle_state.sources
    # time since the previous cycle; a clock that stepped back restarts the ages of fresh messages
    if clock[CLK.STARTED] == 0.0:
        dt = params[P.DT]
    elif t < clock[CLK.LAST_T]:
        counters[CNT.CLOCK_JUMPS] += 1
        ingest.restart_ages(t, clock[CLK.LAST_T], input_layout, tracking)
        dt = params[P.DT]
    else:
        dt = t - clock[CLK.LAST_T]
    clock[CLK.LAST_T] = t
    clock[CLK.STARTED] = 1.0

    ingest.check_frames(t, frames, first, end, input_layout, tracking, inputs)
    timeout_mask, invalid_mask = ingest.input_validity(t, input_layout, tracking, inputs)
    intrusion_mask, intrusion_output_mask = ingest.intrusion_masks(t, tracking)
    inputs[IN.DT] = dt

    step.cycle_step(params, inputs, model.state, outputs)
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
    sources[N_OUTPUTS + STATUS.INTRUSION_MASK] = intrusion_mask
    sources[N_OUTPUTS + STATUS.INTRUSION_OUTPUT_MASK] = intrusion_output_mask
    fill_derived_sources(outputs, sources)  # EST_DIAG's per-tire bits of OUT.HUB_FAULTS
    out_counters = cycle_state.out_counters
    for k in range(out_data.shape[0]):
        encode_frame(sources, k, output_layout.enc_msg, output_layout.enc_sig, output_layout.enc_scale,
                     out_counters[k], cycle_state.held_raw, output_layout.crc_table, out_data[k])
        out_counters[k] = (out_counters[k] + 1) % COUNTER_MODULO
    return timeout_mask, invalid_mask, intrusion_mask, intrusion_output_mask


@njit(cache=True, nogil=True)
def log_kernel(period, frames, input_layout, output_layout, tracking, model, cycle_state, out_t, out_ids, out_data,
               outputs_matrix):
    """Cycles at t0 + k * period [s] over a time-sorted log; frames with timestamp <= t_k feed cycle k."""
    timestamps = frames.t
    n = timestamps.shape[0]
    n_out = out_data.shape[1]
    t0 = timestamps[0]
    start = 0
    masks = (0, 0, 0, 0)
    for k in range(outputs_matrix.shape[0]):
        t = t0 + k * period
        stop = start
        while stop < n and timestamps[stop] <= t + 1e-9:
            stop += 1
        masks = cycle_kernel(t, frames, start, stop, input_layout, output_layout, tracking, model, cycle_state,
                             out_data[k])
        for j in range(n_out):
            out_t[k * n_out + j] = t
            out_ids[k * n_out + j] = output_layout.enc_msg[j, MSG.FRAME_ID]
        outputs_matrix[k] = model.outputs
        start = stop
    return masks


# What the live cycle leaves for the shell besides the model: out_rows, one uint8[8] array per output frame (over
# the payload bytearray the link sends), masks int64[4] (the last cycle's timeout, invalid, intrusion and
# intrusion output masks) and last_valid float64[2, 4] (per axle, front and rear: 1 once valid, then C [N/rad],
# its std [N/rad] and C at the static load [N/rad] of the last cycle it was valid with a finite std, C > 0 and
# the nominal C > 0: what Estimator.learned_stiffness persists).
LiveOutputs = namedtuple("LiveOutputs", "out_rows masks last_valid")
_LAST_VALID_COLUMNS = 4  # valid flag, C, C_std, C_nominal


@structref.register
class HeldArgumentsType(types.StructRef):
    """numba's type of a HeldArguments: one field, arguments, the tuple hold_arguments keeps."""

    def preprocess_fields(self, fields):
        return tuple((name, types.unliteral(typ)) for name, typ in fields)


class HeldArguments(structref.StructRefProxy):
    """cycle_kernel's arguments other than t and the frame range, and the LiveOutputs, in one native struct: a
    call unboxes it with one attribute read (a typed List also unpickles its class to check the type, and its
    getitem increments and decrements the count of every array it holds)."""


structref.define_proxy(HeldArguments, HeldArgumentsType, ["arguments"])


@njit(cache=True)
def hold_arguments(frames, input_layout, output_layout, tracking, model, cycle_state, out_data, live):
    """cycle_kernel's arguments other than t and the frame range, and the LiveOutputs, held in a HeldArguments."""
    return HeldArguments((frames, input_layout, output_layout, tracking, model, cycle_state, out_data, live))


@njit(cache=True)
def _remember_axle(last_valid, axle, valid, stiffness, std, nominal):
    if valid and math.isfinite(std) and stiffness > 0.0 and nominal > 0.0:
        last_valid[axle, 0] = 1.0
        last_valid[axle, 1] = stiffness
        last_valid[axle, 2] = std
        last_valid[axle, 3] = nominal


@njit(cache=True)
def held_cycle_kernel(t, end, held):
    """cycle_kernel at t [s] over queued frames 0 .. end-1, with the arguments hold_arguments keeps in held; the
    EST_* payloads copied into live.out_rows, the masks into live.masks and the valid stiffness into
    live.last_valid."""
    frames, input_layout, output_layout, tracking, model, cycle_state, out_data, live = held.arguments
    masks = cycle_kernel(t, frames, 0, end, input_layout, output_layout, tracking, model, cycle_state, out_data)
    out_rows = live.out_rows
    for k in range(out_data.shape[0]):
        row = out_rows[k]
        for b in range(row.shape[0]):
            row[b] = out_data[k, b]
    live.masks[0], live.masks[1], live.masks[2], live.masks[3] = masks
    o = model.outputs
    _remember_axle(live.last_valid, 0, o[OUT.CF_VALID] != 0.0, o[OUT.CF], o[OUT.CF_STD], o[OUT.CF_NOMINAL])
    _remember_axle(live.last_valid, 1, o[OUT.CR_VALID] != 0.0, o[OUT.CR], o[OUT.CR_STD], o[OUT.CR_NOMINAL])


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


class FrameQueue:
    """The frame queue of the current cycle, as the python-can link writes it (``CanLink.drain_records``).

    ``records``: one ``record_size``-byte record per frame, ``pack(records, k * record_size, t, arbitration_id,
    dlc, flags, data)`` writing record k (t [s], dlc [byte], flags: the ingest.FLAG bits, data: bytes or
    bytearray, its first 8 bytes kept and zero-padded); ``queued`` records are taken, at most ``capacity``;
    ``drop(n)`` counts n frames that did not fit (DROPPED_FRAMES); ``put`` queues one frame (the Estimator's
    per-frame entries).
    """

    __slots__ = ("records", "pack", "record_size", "capacity", "queued", "_counters")

    def __init__(self, capacity: int, counters: np.ndarray):
        self.records = bytearray(capacity * _RECORD_SIZE)
        self.pack = _RECORD.pack_into
        self.record_size = _RECORD_SIZE
        self.capacity = capacity
        self.queued = 0
        self._counters = counters

    def drop(self, n: int) -> None:
        self._counters[_DROPPED_FRAMES] += n

    def put(self, t: float, arbitration_id: int, flags: int, data) -> None:
        """Queue one frame received at t [s] (flags: the ingest.FLAG bits; data: any bytes-like payload, its
        length the DLC), or count it dropped when the queue is full."""
        n = self.queued
        if n >= self.capacity:
            self.drop(1)
            return
        try:
            self.pack(self.records, n * self.record_size, t, arbitration_id, len(data), flags, data)
        except struct.error:  # a payload that is neither bytes nor bytearray
            self.pack(self.records, n * self.record_size, t, arbitration_id, len(data), flags, bytes(data))
        self.queued = n + 1


def _intrusion_words(input_mask: int, output_mask: int) -> str:
    """The flagged inputs and spoofed outputs joined by '+' (STEERING+EST_STATUS), or none."""
    flagged = [name for i, name in enumerate(INPUT_MESSAGES) if input_mask >> i & 1]
    flagged += [name for k, name in enumerate(OUTPUT_MESSAGES) if output_mask >> k & 1]
    return "+".join(flagged) if flagged else "none"


def _check_arrays(expected: tuple, bundles: tuple, records: set[int]) -> None:
    """Every array in the named-tuple bundles is one of expected's (name, array, dtype, shape), and each has its
    dtype, shape and C order (records: the ids of the frame queue's strided views, strided by design)."""
    checked = {id(value) for _name, value, _dtype, _shape in expected}
    for bundle in bundles:
        for field, value in zip(bundle._fields, bundle):
            if isinstance(value, np.ndarray) and id(value) not in checked:
                raise KernelArrayError(f"{type(bundle).__name__}.{field}: an array the kernel boundary "
                                       "does not check")
    for name, value, dtype, shape in expected:
        if not isinstance(value, np.ndarray):
            raise KernelArrayError(f"{name}: expected a numpy array, got {type(value).__name__}")
        contiguous = value.flags.c_contiguous or id(value) in records
        if value.dtype != dtype or value.shape != shape or not contiguous:
            raise KernelArrayError(
                f"{name}: expected {np.dtype(dtype).name}{list(shape)} C-contiguous, got "
                f"{value.dtype.name}{list(value.shape)}{'' if contiguous else ' non-contiguous'}")


def _check_index_values(layout: ingest.InputLayout, c: Codec, n_in: int) -> None:
    """The values the kernels use to address other arrays: Data IDs, MaxDeltaCounter, the intrusion windows (the
    measures divide by them), id_to_input and the codec's signal tables."""
    if layout.data_ids.min() < 0 or layout.data_ids.max() > 255:
        raise KernelArrayError("e2e data_ids: Data IDs must be 0 .. 255")
    if not 1 <= layout.max_delta_counter < COUNTER_MODULO:
        raise KernelArrayError(f"e2e max_delta_counter: expected 1 .. 15, got {layout.max_delta_counter}")
    if not layout.windows.min() > 0.0 or not layout.window_frames.min() >= 1.0:
        raise KernelArrayError("intrusion windows: expected > 0 s and >= 1 frame (the measures divide by them)")
    if c.id_to_input.min() < -1 or c.id_to_input.max() >= n_in:
        raise KernelArrayError(f"codec id_to_input: values must be -1 or 0 .. {n_in - 1}")
    _check_signal_table("dec", c.dec_msg, c.dec_sig, N_INPUTS)
    _check_signal_table("enc", c.enc_msg, c.enc_sig, N_SOURCES)


def _check_signal_table(name: str, msg: np.ndarray, sig: np.ndarray, slots: int) -> None:
    """One codec table pair (name dec or enc): N_SIGNALS within MAX_SIGNALS, every used bit field inside the
    64-bit frame, its SLOT below slots and (dec) its OK_SLOT NO_SLOT or an IN slot."""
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
        c = self.codec
        self._input_layout = ingest.input_layout(config, c)
        self._output_layout = OutputLayout(c.enc_msg, c.enc_sig, c.enc_scale, c.crc_table)
        self._tracking = ingest.new_tracking(n_in, n_out)
        self._model = Model(self.params, self.inputs, self.state, self.outputs)
        self._cycle_state = CycleState(clock=np.zeros(len(CLK)), out_counters=np.zeros(n_out, dtype=np.int64),
                                       held_raw=np.zeros((n_out, MAX_SIGNALS), dtype=np.int64),
                                       sources=np.zeros(N_SOURCES))
        self._counters = self._tracking.counters  # the shell's view: the loop's notes and the status
        self._sources = self._cycle_state.sources
        # the kernel encodes the EST_* frames into out_data and copies each into a bytearray of its own;
        # out_frames are (frame_id, that bytearray) pairs, built once: the frames of the last cycle, rewritten in
        # place by the next one (the python-can link sends a bytes copy of each)
        self._out_data = np.zeros((n_out, FRAME_LENGTH), dtype=np.uint8)
        payloads = tuple(bytearray(FRAME_LENGTH) for _ in range(n_out))
        self.out_frames = tuple(zip(self.codec.output_ids, payloads))
        self._live = LiveOutputs(out_rows=tuple(np.frombuffer(p, dtype=np.uint8) for p in payloads),
                                 masks=np.array([(1 << n_in) - 1, 0, 0, 0], dtype=np.int64),
                                 last_valid=np.zeros((2, _LAST_VALID_COLUMNS)))
        # the frame queue of the current cycle: one record per frame (t, id, dlc, flags, data: _RECORD), written
        # from Python with one struct.pack_into per frame and seen by the kernel through strided numpy views
        self.frame_queue = FrameQueue(QUEUE_CAPACITY, self._counters)
        words = np.frombuffer(self.frame_queue.records, dtype=np.int64).reshape(QUEUE_CAPACITY, _RECORD_SIZE // 8)
        self._queue = Frames(t=words[:, 0].view(np.float64), ids=words[:, 1], dlcs=words[:, 2], flags=words[:, 3],
                             data=words[:, 4:].view(np.uint8))
        self._masks = self._live.masks
        self._last_valid = self._live.last_valid
        self._prior: tuple[float, float, float, float] | None = None
        self._bus_fault_set = False  # counters[BUS_FAULT] != 0 (only note_link_* set it, only status_sent clears it)
        self._check_kernel_boundary()
        # a call unboxes every array argument (~36 here: 2.0 us hot, ~6 us more than one typed List after a
        # 10 ms sleep, measured in the 100 Hz loop): the arrays never change, so they are handed over once, held
        # in a HeldArguments struct (a no-op call taking it: 0.9 us hot, 3.0 in the bench cycle, against 1.8 and
        # 4.5 for a typed List), and the compiled cycle for exactly its type is looked up (or loaded) once
        self._held = hold_arguments(self._queue, self._input_layout, self._output_layout, self._tracking,
                                    self._model, self._cycle_state, self._out_data, self._live)
        self._cycle_entry = held_cycle_kernel.compile((typeof(0.0), typeof(0), typeof(self._held)))

    def _check_kernel_boundary(self) -> None:
        """Check once, at start-up, every array the kernels will index (numba does no bounds checks: a short
        or mistyped array would corrupt memory silently). Raises KernelArrayError naming the array."""
        n_in, n_out = len(INPUT_MESSAGES), len(self.codec.output_ids)
        if n_out != len(OUTPUT_MESSAGES):
            raise KernelArrayError(f"codec: expected {len(OUTPUT_MESSAGES)} output messages, got {n_out}")
        expected = self._kernel_arrays(n_in, n_out)
        if len(self._live.out_rows) != n_out:
            raise KernelArrayError(f"out_rows: expected {n_out} payload rows, got {len(self._live.out_rows)}")
        bundles = (self._queue, self._input_layout, self._output_layout, self._tracking, self._model,
                   self._cycle_state, self._live)
        _check_arrays(expected, bundles, records={id(value) for value in self._queue})
        if FIRST_OK_SLOT + n_in > N_INPUTS:
            raise KernelArrayError(f"inputs: {n_in} availability slots from {FIRST_OK_SLOT} exceed {N_INPUTS}")
        _check_index_values(self._input_layout, self.codec, n_in)

    def _kernel_arrays(self, n_in: int, n_out: int) -> tuple:
        """(name, array, dtype, shape) of every array the kernels take, as _check_kernel_boundary expects it."""
        cols_msg, cols_sig, cols_scale = len(codec_module.MSG), len(codec_module.SIG), len(codec_module.SCALE)
        q, layout, out, tracking, model, cycle = (self._queue, self._input_layout, self._output_layout,
                                                  self._tracking, self._model, self._cycle_state)
        return (
            ("frame queue t", q.t, np.float64, (QUEUE_CAPACITY,)),
            ("frame queue id", q.ids, np.int64, (QUEUE_CAPACITY,)),
            ("frame queue dlc", q.dlcs, np.int64, (QUEUE_CAPACITY,)),
            ("frame queue flags", q.flags, np.int64, (QUEUE_CAPACITY,)),
            ("frame queue data", q.data, np.uint8, (QUEUE_CAPACITY, FRAME_LENGTH)),
            ("codec id_to_input", layout.id_to_input, np.int64, (codec_module.MAX_STANDARD_ID + 1,)),
            ("codec dec_msg", layout.dec_msg, np.int64, (n_in, cols_msg)),
            ("codec dec_sig", layout.dec_sig, np.int64, (n_in, MAX_SIGNALS, cols_sig)),
            ("codec dec_scale", layout.dec_scale, np.float64, (n_in, MAX_SIGNALS, cols_scale)),
            ("codec enc_msg", out.enc_msg, np.int64, (n_out, cols_msg)),
            ("codec enc_sig", out.enc_sig, np.int64, (n_out, MAX_SIGNALS, cols_sig)),
            ("codec enc_scale", out.enc_scale, np.float64, (n_out, MAX_SIGNALS, cols_scale)),
            ("codec crc_table", layout.crc_table, np.uint8, (256,)),
            ("timeouts", layout.timeouts, np.float64, (n_in,)),
            ("e2e data_ids", layout.data_ids, np.int64, (n_in, COUNTER_MODULO)),
            ("intrusion output_ids", layout.output_ids, np.int64, (n_out,)),
            ("intrusion rate_limits", layout.rate_limits, np.float64, (n_in,)),
            ("intrusion windows", layout.windows, np.float64, (n_in,)),
            ("intrusion window_frames", layout.window_frames, np.float64, (n_in,)),
            ("params", model.params, np.float64, (N_PARAMS,)),
            ("inputs", model.inputs, np.float64, (N_INPUTS,)),
            ("state", model.state, np.float64, (N_STATE,)),
            ("outputs", model.outputs, np.float64, (N_OUTPUTS,)),
            ("track", tracking.track, np.float64, (n_in, len(TRK))),
            ("counters", tracking.counters, np.int64, (N_COUNTERS,)),
            ("values", tracking.values, np.float64, (MAX_SIGNALS,)),
            ("in_range", tracking.in_range, np.float64, (MAX_SIGNALS,)),
            ("output_flagged_until", tracking.output_flagged_until, np.float64, (n_out,)),
            ("clock", cycle.clock, np.float64, (len(CLK),)),
            ("out_counters", cycle.out_counters, np.int64, (n_out,)),
            ("held_raw", cycle.held_raw, np.int64, (n_out, MAX_SIGNALS)),
            ("sources", cycle.sources, np.float64, (N_SOURCES,)),
            ("out_data", self._out_data, np.uint8, (n_out, FRAME_LENGTH)),
            ("masks", self._live.masks, np.int64, (4,)),
            ("last_valid", self._live.last_valid, np.float64, (2, _LAST_VALID_COLUMNS)),
            *((f"out_rows[{k}]", row, np.uint8, (FRAME_LENGTH,)) for k, row in enumerate(self._live.out_rows)),
        )

    # ---------------------------------------------------------------- frames and cycles
    def handle_frame(self, t: float, arbitration_id: int, data: bytes, *, is_extended: bool = False,
                     is_fd: bool = False, is_error: bool = False, is_remote: bool = False) -> None:
        """Queue one received frame (checked in the next run_cycle). t [s] on the caller's clock."""
        flags = ((EXTENDED if is_extended else 0) | (FD if is_fd else 0) | (ERROR if is_error else 0)
                 | (REMOTE if is_remote else 0))
        self.frame_queue.put(t, arbitration_id, flags, data)

    def handle_message(self, t: float, message) -> None:
        """Queue one python-can Message (duck-typed: arbitration_id, data, is_* flags) received at t [s]; same as
        handle_frame (``CanLink.drain``'s sink; the daemon drains with ``CanLink.drain_records`` into
        ``frame_queue``, the same records without a call per message)."""
        if message.is_extended_id or message.is_fd or message.is_error_frame or message.is_remote_frame:
            flags = ((EXTENDED if message.is_extended_id else 0) | (FD if message.is_fd else 0)
                     | (ERROR if message.is_error_frame else 0) | (REMOTE if message.is_remote_frame else 0))
        else:
            flags = 0
        self.frame_queue.put(t, message.arbitration_id, flags, message.data)

    def queue_frames(self, t: np.ndarray, ids: np.ndarray, dlcs: np.ndarray, flags: np.ndarray, data: np.ndarray,
                     n: int) -> None:
        """Queue the first n of a batch of received frames, as n handle_frame calls would.

        t [s] float64[>= n], ids int64[>= n], dlcs [byte] int64[>= n], flags int64[>= n] (the ingest.EXTENDED,
        FD, ERROR, REMOTE bits), data uint8[>= n, 8]; the arrays are copied (the caller may reuse them). Frames
        beyond the queue capacity are dropped and counted in DROPPED_FRAMES.
        """
        start = self.frame_queue.queued
        taken = min(n, QUEUE_CAPACITY - start)
        stop = start + taken
        q = self._queue
        q.t[start:stop] = t[:taken]
        q.ids[start:stop] = ids[:taken]
        q.dlcs[start:stop] = dlcs[:taken]
        q.flags[start:stop] = flags[:taken]
        q.data[start:stop] = data[:taken]
        self.frame_queue.drop(n - taken)
        self.frame_queue.queued = stop

    def cycle(self, t: float) -> None:
        """One cycle at time t [s] over the queued frames; its EST_* frames are in ``out_frames`` (rewritten in
        place by the next cycle: the loop sends them before it)."""
        queue = self.frame_queue
        queued, queue.queued = queue.queued, 0
        self._cycle_entry(t, queued, self._held)  # the masks and the valid stiffness too (LiveOutputs)

    def run_cycle(self, t: float) -> list[tuple[int, bytes]]:
        """One cycle at time t [s]; returns the EST_* frames as (frame_id, 8 data bytes), a copy of out_frames."""
        self.cycle(t)
        return [(frame_id, bytes(data)) for frame_id, data in self.out_frames]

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
        self._remember_masks(log_kernel(
            period, Frames(timestamps, ids, dlcs, flags, data), self._input_layout, self._output_layout,
            self._tracking, self._model, self._cycle_state, out_t, out_ids, out_data, outputs_matrix))
        self._remember_valid()
        return out_t, out_ids, out_data.reshape(cycles * n_out, FRAME_LENGTH), outputs_matrix

    def _remember_masks(self, masks: tuple[int, int, int, int]) -> None:
        """The last cycle's (timeout, invalid, intrusion, intrusion output) masks, for status and summary."""
        self._masks[:] = masks

    # ---------------------------------------------------------------- status, set by the loop
    def note_overruns(self, count: int = 1) -> None:
        self._counters[CNT.OVERRUNS] += count

    def note_link_error(self) -> None:
        """The interface went down or away: counted as a bus error, BUS_FAULT until a status frame went out."""
        self._counters[CNT.LINK_ERRORS] += 1
        self._counters[CNT.BUS_FAULT] = 1
        self._bus_fault_set = True

    def note_link_down(self) -> None:
        """The interface is still down: BUS_FAULT stays set."""
        self._counters[CNT.BUS_FAULT] = 1
        self._bus_fault_set = True

    def status_sent(self) -> None:
        """The last EST_STATUS frame reached the bus: the BUS_FAULT it carried has been reported."""
        if self._bus_fault_set and self._sources[_BUS_FAULT_SOURCE]:  # the flag first: no numpy read per cycle
            self._counters[_BUS_FAULT] = 0
            self._bus_fault_set = False

    @property
    def status(self) -> dict[str, int]:
        """Counters since start and the masks of the last cycle (bit order of slots.INPUT_MESSAGES)."""
        status = {name.lower(): int(self._counters[member]) for name, member in CNT.__members__.items()}
        status["bus_fault"] = bool(self._counters[CNT.BUS_FAULT])
        status["bus_errors"] = int(self._counters[CNT.ERROR_FRAMES] + self._counters[CNT.LINK_ERRORS])
        status["timeout_mask"], status["invalid_mask"], status["intrusion_mask"], status["intrusion_output_mask"] = \
            (int(mask) for mask in self._masks)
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
                f"bus_errors={s['bus_errors']} "
                f"intrusion={_intrusion_words(s['intrusion_mask'], s['intrusion_output_mask'])}"
                f"{' BUS_FAULT' if s['bus_fault'] else ''}")

    # ---------------------------------------------------------------- persistence
    def _remember_valid(self) -> None:
        """The last valid stiffness per axle as it is persisted, from the last cycle's outputs (what the live
        cycle's kernel does every cycle: LiveOutputs.last_valid)."""
        o = self.outputs
        _remember_axle(self._last_valid, 0, o[_CF_VALID] != 0.0, o[_CF], o[_CF_STD], o[_CF_NOMINAL])
        _remember_axle(self._last_valid, 1, o[_CR_VALID] != 0.0, o[_CR], o[_CR_STD], o[_CR_NOMINAL])

    def _valid_axle(self, axle: int) -> tuple[float, float] | None:
        """(nominal C [N/rad], variance [(N/rad)^2]) of an axle when last valid (the nominal C, at the static load,
        is the prior a restart needs, with the published relative std), None if never."""
        valid, stiffness, std, nominal = (float(value) for value in self._last_valid[axle])
        if not valid:
            return None
        return nominal, (std * nominal / stiffness) ** 2

    def learned_stiffness(self) -> tuple[float, float, float, float] | None:
        """(C_f, C_r [N/rad], var C_f, var C_r [(N/rad)^2]) as last valid, at the static axle loads (OUT.CF_NOMINAL,
        the prior a restart takes), None if never.

        An axle without a valid estimate in this run gives the restored prior as it was saved (its variance
        not inflated), so restarts without excitation never widen the saved prior.
        """
        front, rear = self._valid_axle(0), self._valid_axle(1)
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
