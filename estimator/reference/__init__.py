"""Plain numpy twins of the kernels, straight from the equations; used by tests and benchmarks only."""
