"""Benchmarks behind ``estimator bench``: each module has ``run(quick: bool) -> dict`` of figures."""
