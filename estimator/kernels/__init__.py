"""Pure numba kernels: fixed-size arrays in, fixed-size arrays out, no I/O, no hidden state.

Only numpy, numba and math are imported here. Slot names live in ``slots``.
"""
