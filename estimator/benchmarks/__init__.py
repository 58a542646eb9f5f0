"""Benchmarks behind ``estimator bench``: each module has ``run(quick: bool) -> dict`` of figures.

A module may declare ``NEEDS`` ({importable name: extra}) and ``FIGURES`` (what it measures): without its
needs, ``estimator bench`` skips it and names those figures. ``run`` may also return ``"skipped"``:
{figure: reason} for single figures it could not measure.
"""
from __future__ import annotations

import importlib.util


def missing(*modules: str) -> list[str]:
    """The names among ``modules`` that cannot be imported here."""
    absent = []
    for name in modules:
        try:
            found = importlib.util.find_spec(name) is not None
        except (ImportError, ValueError):
            found = False
        if not found:
            absent.append(name)
    return absent
