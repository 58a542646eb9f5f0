"""The EST_* frames of a replay as signal columns: the fleet's decoder, generated from the DBC layout
(estimator.fleet.decode_plan) and checked against cantools in tests/test_fleet_decode.py."""
import numpy as np
from numba import njit


@njit(cache=True)
def decode_kernel(ids, words, per_cycle, slots, frame_ids, message, start, mask, sign_bit, integral, row, int_scale,
                  int_offset, scale, offset, ints, floats, payloads):
    """Every EST_* signal of every cycle as cantools decodes it: raw * scale + offset, raw two's complement when
    signed (the arrays of estimator.fleet.SIGNAL_ARRAYS, one entry per signal).

    ids, words: the output frames' IDs and payloads (little-endian uint64), per_cycle frames per cycle; message m
    is frame slots[m] of each cycle. Writes ints[row, cycle] (integral signals), floats[row, cycle] (the others)
    and payloads[m, cycle]; returns the first m whose frame ID is not at its slot in some cycle, else -1.
    """
    cycles = payloads.shape[1]
    for m in range(slots.size):
        for c in range(cycles):
            j = c * per_cycle + slots[m]
            if ids[j] != frame_ids[m]:
                return m
            payloads[m, c] = words[j]
    for k in range(message.size):  # one signal at a time: contiguous loops over the cycles
        source, shift, bits, sign = payloads[message[k]], start[k], mask[k], sign_bit[k]
        if integral[k]:
            target, int_factor, int_shift = ints[row[k]], int_scale[k], int_offset[k]
            for c in range(cycles):
                raw = np.int64((source[c] >> shift) & bits)
                target[c] = (raw - 2 * sign if sign != 0 and raw >= sign else raw) * int_factor + int_shift
        else:
            values, factor, bias = floats[row[k]], scale[k], offset[k]
            for c in range(cycles):
                raw = np.int64((source[c] >> shift) & bits)
                values[c] = (raw - 2 * sign if sign != 0 and raw >= sign else raw) * factor + bias
    return -1
