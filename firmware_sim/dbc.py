"""Locate and load the vehicle DBC (the frame contract) without importing any estimator module.

Search order: the repository checkout's ``dbc/vehicle.dbc`` next to the ``firmware_sim`` package, then the
installed data package ``estimator.dbc`` read as plain data through importlib.resources (no code import).
"""
from __future__ import annotations

import functools
from importlib import resources
from pathlib import Path

import cantools

from .errors import DbcContractError


def vehicle_dbc_path() -> Path:
    """Path of ``vehicle.dbc``; raises :class:`DbcContractError` if neither location has it."""
    checkout = Path(__file__).resolve().parent.parent / "dbc" / "vehicle.dbc"
    if checkout.is_file():
        return checkout
    try:
        installed = resources.files("estimator.dbc") / "vehicle.dbc"
        if installed.is_file():
            return Path(str(installed))
    except ModuleNotFoundError:
        pass
    raise DbcContractError(f"vehicle.dbc not found: looked in {checkout} and the estimator.dbc data package")


@functools.lru_cache(maxsize=4)
def load_vehicle_dbc(path: str | None = None) -> cantools.database.can.Database:
    """Parsed vehicle DBC (cached)."""
    return cantools.database.load_file(str(path or vehicle_dbc_path()))
