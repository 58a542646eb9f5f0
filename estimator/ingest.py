"""The frame checks of the cycle kernel: flags, DLC, AUTOSAR E2E Profile 2 CRC and counter, raw range, the
input-intrusion checks, and the age and validity of every input message. Jitted, called from
``estimator.core.cycle_kernel``; no I/O.

Intrusion checks (the timing and counter rules of CAN intrusion detection), each raising a flag that clears
``hold`` seconds after its last detection:

- **rate**: every frame on an input ID (valid or not) adds to an exponentially weighted count of that ID's frames
  with the time constant ``window`` (``[estimator] intrusion_window_s``, at least 10 DBC cycle times): a frame
  rate in frames/s, 1/cycle_time plus a ripple of 1/(2 window) for a sender on its DBC schedule. It is flagged at
  ``intrusion_rate_factor`` x 1/cycle_time (a second sender at the same rate takes about window x ln 2 to reach
  1.5x from 1x).
- **counter interleave**: a CRC-valid frame whose counter is no plausible step from the previous readable
  frame's (0 or more than MaxDeltaCounter ahead: the E2E check rejects it) but advances the counter two frames
  back (by 1 .. MaxDeltaCounter) is what two live senders on one ID produce, on a quarter to a half of the ID's
  frames (a copied counter: +1/0, a sender one step behind: -1/+2, two interleaved sequences). Counted over the
  ID's last frames (exponentially weighted per frame, over the frames of one window at the DBC rate: 100), the
  input is flagged at ``intrusion_interleaved_counters`` of them. A stuck counter and a jump are none, a
  repeated frame is one, and a babbling ECU repeating each of its frames tens of times (firmware_sim's
  4 kHz flood: 40) shows one per run of repeats.
- **foreign output**: a frame on an output ID (EST_*): this process never receives its own frames.

While an input's rate or interleave flag stands, its frames are checked (counted, their counters tracked) but not
used (INTRUSION_FRAMES), so the input times out and the outputs that need it hold with VALID = 0.

A queued frame carries the bits :data:`EXTENDED`, :data:`FD`, :data:`ERROR`, :data:`REMOTE` in its flags (what
``Estimator.handle_frame`` sets and ``Estimator.queue_frames`` takes). The checks read the codec's decode tables
and the E2E configuration from an :class:`InputLayout`, and keep their per-input bookkeeping (``TRK`` columns)
and the event counters (``CNT``) in a :class:`Tracking`. Times are in seconds on the caller's clock.
"""
from __future__ import annotations

import math
from collections import namedtuple
from enum import IntEnum, unique

import numpy as np
from numba import njit

from estimator.codec import MAX_SIGNALS, MSG, NO_SLOT, SIG, Codec, decode_values, e2e_crc
from estimator.config import Config
from estimator.kernels.slots import FIRST_OK_SLOT, INPUT_MESSAGES

CAN_ERR_BUSOFF = 0x40  # SocketCAN error class bit in the error frame's ID (linux/can/error.h)
COUNTER_MODULO = 16


@unique
class FLAG(IntEnum):
    """Bits of a queued frame's flags."""

    EXTENDED = 1
    FD = 2
    ERROR = 4
    REMOTE = 8


# the flag bits as plain ints, for callers that build the flags array themselves (the native SocketCAN link)
EXTENDED, FD, ERROR, REMOTE = int(FLAG.EXTENDED), int(FLAG.FD), int(FLAG.ERROR), int(FLAG.REMOTE)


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
    DROPPED_FRAMES = 12  # frames beyond the queue capacity in one cycle
    CYCLES = 13
    ACCEPTED_FRAMES = 14
    CLOCK_JUMPS = 15  # cycles whose time went backwards
    LOST_FRAMES = 16  # frames never received, inferred from counter steps within MaxDeltaCounter (accepted)
    INTRUSION_FRAMES = 17  # frames on a flagged input ID, not used (rate or counter-interleave flag)
    FOREIGN_OUTPUT_FRAMES = 18  # frames received on an output ID (another sender on the estimator's IDs)
    RATE_DETECTIONS = 19  # frames at which an input's rate was at or above its limit (raising or holding the flag)
    INTERLEAVE_DETECTIONS = 20  # frames at which an input's interleaved counters reached their limit


N_COUNTERS = len(CNT)


@unique
class TRK(IntEnum):
    """Columns of the per-input-message tracking array (float64[n_inputs, len(TRK)])."""

    LAST_GOOD_T = 0  # [s] time of the last accepted frame (-inf: none yet)
    LAST_RX_T = 1  # [s] time of the last frame with a valid CRC (counter resync after silence)
    LAST_COUNTER = 2  # [-] last counter seen with a valid CRC (-1: resync)
    BAD_RUN = 3  # [-] consecutive rejected frames (saturates at the invalid limit)
    SKIPPED = 4  # [-] frames rejected before the counter check (FD, DLC, CRC) since the last counter seen
    PREVIOUS_COUNTER = 5  # [-] the counter seen before LAST_COUNTER (-1: none since the last resync)
    RATE = 6  # [1/s] exponentially weighted frame rate of the ID (every frame on it)
    RATE_T = 7  # [s] time of the last frame counted in RATE
    INTERLEAVES = 8  # [-] interleaved counters among the ID's last frames (exponentially weighted per frame)
    FLAGGED_UNTIL = 9  # [s] the intrusion flag (rate or interleave) stands until then


# The received frames of one cycle or one log: t [s] float64[n], ids, dlcs [byte], flags (FLAG bits) int64[n],
# data uint8[n, 8].
Frames = namedtuple("Frames", "t ids dlcs flags data")
# What the checks read: the codec's decode tables (id_to_input, dec_msg, dec_sig, dec_scale, crc_table), the
# E2E Profile 2 DataIDList data_ids int64[n_inputs, 16] and max_delta_counter [-], the timeouts [s] per input,
# bad_limit [-] (consecutive rejected frames that mark an input invalid), and the intrusion checks' output_ids
# int64[n_out], rate_limits [1/s] (inf: off), windows [s] and window_frames [-] (the frames of a window at the
# DBC rate) float64[n_inputs], interleave_limit [-] (inf: off) and hold [s].
InputLayout = namedtuple("InputLayout", "id_to_input dec_msg dec_sig dec_scale crc_table data_ids max_delta_counter "
                                        "timeouts bad_limit output_ids rate_limits windows window_frames "
                                        "interleave_limit hold")
# What the checks write besides the IN array: track float64[n_inputs, len(TRK)], counters int64[N_COUNTERS], the
# decode scratch values [SI] / in_range [0/1] float64[MAX_SIGNALS], and output_flagged_until [s] float64[n_out]
# (the foreign-output flag of each output ID stands until then).
Tracking = namedtuple("Tracking", "track counters values in_range output_flagged_until")


def new_tracking(n_inputs: int, n_outputs: int) -> Tracking:
    """The Tracking before any frame: inputs never received, counters to resync, no intrusion flag."""
    track = np.zeros((n_inputs, len(TRK)))
    for column in (TRK.LAST_GOOD_T, TRK.LAST_RX_T, TRK.RATE_T, TRK.FLAGGED_UNTIL):
        track[:, column] = -np.inf
    track[:, TRK.LAST_COUNTER] = -1.0
    track[:, TRK.PREVIOUS_COUNTER] = -1.0
    return Tracking(track=track, counters=np.zeros(N_COUNTERS, dtype=np.int64), values=np.zeros(MAX_SIGNALS),
                    in_range=np.zeros(MAX_SIGNALS), output_flagged_until=np.full(n_outputs, -np.inf))


def input_layout(config: Config, codec: Codec) -> InputLayout:
    """The InputLayout of a configuration and codec. The intrusion windows are [estimator] intrusion_window_s but
    at least 10 DBC cycle times of the message; a check switched off (0) gets an infinite limit."""
    est = config.estimator
    cycle_s = codec.input_cycle_s
    rate_limits = est.intrusion_rate_factor / cycle_s if est.intrusion_rate_factor else np.full(len(cycle_s), np.inf)
    windows = np.maximum(est.intrusion_window_s, 10.0 * cycle_s)
    return InputLayout(
        id_to_input=codec.id_to_input, dec_msg=codec.dec_msg, dec_sig=codec.dec_sig, dec_scale=codec.dec_scale,
        crc_table=codec.crc_table, data_ids=e2e_data_ids(config, codec),
        max_delta_counter=int(config.can.e2e_max_delta_counter), timeouts=codec.timeouts_s(est.timeout_factor),
        bad_limit=float(est.bad_frames_to_invalid), output_ids=np.array(codec.output_ids, dtype=np.int64),
        rate_limits=rate_limits, windows=windows, window_frames=windows / cycle_s,
        interleave_limit=float(est.intrusion_interleaved_counters) if est.intrusion_interleaved_counters else np.inf,
        hold=float(est.intrusion_hold_s))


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
def _count_rate(m, tf, window, rate_limit, hold, track, counters):
    """One frame on input m's ID at tf [s] into its rate [1/s], weighted over window [s]; flags the input for
    hold [s] at rate_limit [1/s]."""
    since = max(tf - track[m, TRK.RATE_T], 0.0)  # a frame stamped before the last one (clock step): no decay
    rate = track[m, TRK.RATE] * math.exp(-since / window) + 1.0 / window
    track[m, TRK.RATE] = rate
    track[m, TRK.RATE_T] = tf
    if rate >= rate_limit:
        track[m, TRK.FLAGGED_UNTIL] = tf + hold
        counters[CNT.RATE_DETECTIONS] += 1


@njit(cache=True)
def _count_interleave(m, tf, interleaved, window_frames, limit, hold, track, counters):
    """One CRC-valid frame on input m at tf [s] into its count of interleaved counters (interleaved: 1 or 0),
    weighted over its last window_frames [-] frames; flags the input for hold [s] at limit [-]."""
    interleaves = track[m, TRK.INTERLEAVES] * (1.0 - 1.0 / window_frames) + interleaved
    track[m, TRK.INTERLEAVES] = interleaves
    if interleaved and interleaves >= limit:
        track[m, TRK.FLAGGED_UNTIL] = tf + hold
        counters[CNT.INTERLEAVE_DETECTIONS] += 1


@njit(cache=True)
def _flag_foreign_output(ident, tf, output_ids, hold, output_flagged_until):
    """True (and that output's flag raised until tf + hold [s]) when ident is one of the output_ids."""
    for k in range(output_ids.shape[0]):
        if output_ids[k] == ident:
            output_flagged_until[k] = tf + hold
            return True
    return False


@njit(cache=True)
def _input_of(ident, flags, id_to_input):
    """The input index of a frame on ident with these flags, -1 for an error, extended, remote or unknown one."""
    if flags & (FLAG.ERROR | FLAG.EXTENDED | FLAG.REMOTE) or ident < 0 or ident >= id_to_input.shape[0]:
        return -1
    return id_to_input[ident]


@njit(cache=True)
def _count_other_frame(ident, flags, tf, output_ids, hold, counters, output_flagged_until):
    """Count a frame on no input ID, received at tf [s]: an error frame (and bus-off), a foreign frame on one of
    the output_ids (flagged for hold [s]), or an unknown one (extended, remote, not in vehicle.dbc)."""
    if flags & FLAG.ERROR:
        counters[CNT.ERROR_FRAMES] += 1
        if ident & CAN_ERR_BUSOFF:
            counters[CNT.BUS_OFF] += 1
    elif not flags & (FLAG.EXTENDED | FLAG.REMOTE) and _flag_foreign_output(ident, tf, output_ids, hold,
                                                                            output_flagged_until):
        counters[CNT.FOREIGN_OUTPUT_FRAMES] += 1
    else:
        counters[CNT.UNKNOWN_FRAMES] += 1


@njit(cache=True)
def _readable_counter(m, flags, dlc, data, dbc_dlc, data_ids, crc_table, bad_limit, track, counters):
    """The E2E counter of a frame on input m, or -1 (the frame rejected as unreadable) for an FD frame, a DLC
    [byte] other than dbc_dlc or a CRC that does not match (Profile 2: Data ID data_ids[m, counter])."""
    if flags & FLAG.FD:
        _reject_unread(m, CNT.FD_FRAMES, track, counters, bad_limit)
        return -1
    if dlc != dbc_dlc:
        _reject_unread(m, CNT.DLC_ERRORS, track, counters, bad_limit)
        return -1
    counter = data[1] & 0xF
    if e2e_crc(data, data_ids[m, counter], crc_table) != data[0]:
        _reject_unread(m, CNT.CRC_ERRORS, track, counters, bad_limit)
        return -1
    return counter


@njit(cache=True)
def _track_counter(m, tf, counter, max_delta_counter, timeout, window_frames, interleave_limit, hold, track,
                   counters):
    """Step input m's counter tracking to a CRC-valid frame's counter at tf [s] (a resync after a silence of more
    than timeout [s]; the interleave count weighted over window_frames [-], flagged for hold [s] at
    interleave_limit [-]); the frames lost before it (>= 0), or -1 when its counter is no plausible step
    (rejected, once the intrusion flag is checked)."""
    # counter: +1 per frame, counting the unreadable frames since the last one, plus up to
    # max_delta_counter - 1 frames lost; a repeat (stuck) or a bigger step (jump) is rejected. Resync on the
    # first frame after a silence longer than the timeout.
    expected_ok = True
    lost = 0
    if track[m, TRK.LAST_COUNTER] >= 0.0 and tf - track[m, TRK.LAST_RX_T] <= timeout:
        delta = (counter - int(track[m, TRK.LAST_COUNTER])) % COUNTER_MODULO
        unexplained = (delta - int(track[m, TRK.SKIPPED])) % COUNTER_MODULO  # 1: the very next frame
        expected_ok = delta != 0 and 1 <= unexplained <= max_delta_counter
        lost = unexplained - 1
        # interleaved: no plausible step from the previous counter (0 or beyond MaxDeltaCounter, not just
        # unreadable frames between) but a step of 1 .. MaxDeltaCounter from the one two frames back
        delta_two_back = (counter - int(track[m, TRK.PREVIOUS_COUNTER])) % COUNTER_MODULO
        interleaved = (not expected_ok and not 1 <= delta <= max_delta_counter
                       and track[m, TRK.PREVIOUS_COUNTER] >= 0.0 and 1 <= delta_two_back <= max_delta_counter)
        _count_interleave(m, tf, 1.0 if interleaved else 0.0, window_frames, interleave_limit, hold, track,
                          counters)
        track[m, TRK.PREVIOUS_COUNTER] = track[m, TRK.LAST_COUNTER]
    else:
        track[m, TRK.PREVIOUS_COUNTER] = -1.0
    track[m, TRK.LAST_COUNTER] = counter
    track[m, TRK.LAST_RX_T] = tf
    track[m, TRK.SKIPPED] = 0.0
    return lost if expected_ok else -1


@njit(cache=True)
def _accept_values(m, tf, data, dec_msg, dec_sig, dec_scale, bad_limit, track, counters, values, in_range,
                   inputs):
    """Decode an E2E-valid frame on input m, received at tf [s], into inputs; rejected (RANGE_ERRORS) when a raw
    value without a fallback is outside the DBC range, kept minus the out-of-range values that have one."""
    out_of_range = decode_values(data, m, dec_msg, dec_sig, dec_scale, values, in_range)
    for s in range(dec_msg[m, MSG.N_SIGNALS]):
        if in_range[s] == 0.0 and dec_sig[m, s, SIG.OK_SLOT] == NO_SLOT:
            _reject(m, CNT.RANGE_ERRORS, track, counters, bad_limit)
            return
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
def check_frames(t, frames, first, end, layout, tracking, inputs):
    """Check and decode the queued frames first .. end-1 into inputs at cycle time t [s] (values of rejected
    frames are never written; a frame stamped after t counts as received at t).

    E2E Profile 2: the CRC's Data ID is data_ids[m, counter] (the DataIDList, one per counter value). The
    counter may advance by 1 .. max_delta_counter beyond the unreadable frames seen since the last one
    (AUTOSAR MaxDeltaCounter: the steps above 1 are frames lost, counted in LOST_FRAMES); a repeat or a bigger
    jump is rejected, and the next frame resyncs from it.
    """
    # each array unpacked once: a jitted call costs a reference count increment and decrement per array it
    # takes (whole named tuples: every array in them), so the per-frame helpers take only the arrays they use
    track, counters, output_flagged_until = tracking.track, tracking.counters, tracking.output_flagged_until
    values, in_range = tracking.values, tracking.in_range
    id_to_input, dec_msg, dec_sig, dec_scale = layout.id_to_input, layout.dec_msg, layout.dec_sig, layout.dec_scale
    crc_table, data_ids, output_ids = layout.crc_table, layout.data_ids, layout.output_ids
    bad_limit, hold = layout.bad_limit, layout.hold
    frame_t, frame_ids, frame_dlcs, frame_flags, frame_data = (frames.t, frames.ids, frames.dlcs, frames.flags,
                                                               frames.data)
    for i in range(first, end):
        flags = frame_flags[i]
        ident = frame_ids[i]
        tf = min(frame_t[i], t)
        m = _input_of(ident, flags, id_to_input)
        if m < 0:
            _count_other_frame(ident, flags, tf, output_ids, hold, counters, output_flagged_until)
            continue
        data = frame_data[i]
        _count_rate(m, tf, layout.windows[m], layout.rate_limits[m], hold, track, counters)
        counter = _readable_counter(m, flags, frame_dlcs[i], data, dec_msg[m, MSG.DLC], data_ids, crc_table,
                                    bad_limit, track, counters)
        if counter < 0:
            continue
        lost = _track_counter(m, tf, counter, layout.max_delta_counter, layout.timeouts[m], layout.window_frames[m],
                              layout.interleave_limit, hold, track, counters)
        if tf < track[m, TRK.FLAGGED_UNTIL]:
            counters[CNT.INTRUSION_FRAMES] += 1
            continue
        if lost < 0:
            _reject(m, CNT.COUNTER_ERRORS, track, counters, bad_limit)
            continue
        counters[CNT.LOST_FRAMES] += lost
        _accept_values(m, tf, data, dec_msg, dec_sig, dec_scale, bad_limit, track, counters, values, in_range,
                       inputs)


@njit(cache=True)
def restart_ages(t, last_t, layout, tracking):
    """The clock stepped back from last_t to t [s]: a message fresh at last_t counts as received at t, any other
    as never received, and every counter resyncs on its next frame. The intrusion measures go on from t, and a
    standing flag stands for at most hold [s] more."""
    track = tracking.track
    for m in range(track.shape[0]):
        if last_t - track[m, TRK.LAST_GOOD_T] <= layout.timeouts[m]:
            track[m, TRK.LAST_GOOD_T] = t
        else:
            track[m, TRK.LAST_GOOD_T] = -np.inf
        track[m, TRK.LAST_RX_T] = -np.inf
        track[m, TRK.RATE_T] = min(track[m, TRK.RATE_T], t)
        track[m, TRK.FLAGGED_UNTIL] = min(track[m, TRK.FLAGGED_UNTIL], t + layout.hold)
    flagged_until = tracking.output_flagged_until
    for k in range(flagged_until.shape[0]):
        flagged_until[k] = min(flagged_until[k], t + layout.hold)


@njit(cache=True)
def input_validity(t, layout, tracking, inputs):
    """Each input's availability slot at cycle time t [s]: 1 while fresh (an accepted frame within its timeout)
    and not invalid (fewer than bad_limit rejected frames in a row). Returns (timeout_mask, invalid_mask), bit m
    for input m."""
    track = tracking.track
    timeout_mask = 0
    invalid_mask = 0
    for m in range(track.shape[0]):
        fresh = t - track[m, TRK.LAST_GOOD_T] <= layout.timeouts[m]
        invalid = track[m, TRK.BAD_RUN] >= layout.bad_limit
        if not fresh:
            timeout_mask |= 1 << m
        if invalid:
            invalid_mask |= 1 << m
        inputs[FIRST_OK_SLOT + m] = 1.0 if fresh and not invalid else 0.0
    return timeout_mask, invalid_mask


@njit(cache=True)
def intrusion_masks(t, tracking):
    """(input mask: bit m while input m's rate or interleave flag stands, output mask: bit k while output k's
    foreign-frame flag stands) at cycle time t [s]."""
    track, output_flagged_until = tracking.track, tracking.output_flagged_until
    input_mask = 0
    for m in range(track.shape[0]):
        if t < track[m, TRK.FLAGGED_UNTIL]:
            input_mask |= 1 << m
    output_mask = 0
    for k in range(output_flagged_until.shape[0]):
        if t < output_flagged_until[k]:
            output_mask |= 1 << k
    return input_mask, output_mask
