"""Locate and load the vehicle DBC (the frame contract) without importing any estimator module.

Search order: the repository checkout's ``dbc/vehicle.dbc`` next to the ``firmware_sim`` package, then the
``dbc/vehicle.dbc`` data file of the installed ``estimator`` distribution, found through
``importlib.util.find_spec`` (which locates the package on disk without executing any of its code).
"""
from __future__ import annotations

import functools
import importlib.util
from pathlib import Path

import cantools

from .errors import DbcContractError

_CHECKOUT = Path(__file__).resolve().parent.parent / "dbc" / "vehicle.dbc"


def installed_vehicle_dbc() -> Path | None:
    """``vehicle.dbc`` inside the installed estimator package (data only), or None."""
    try:
        spec = importlib.util.find_spec("estimator")
    except (ImportError, ValueError):
        return None
    for location in (spec.submodule_search_locations or []) if spec else []:
        candidate = Path(location) / "dbc" / "vehicle.dbc"
        if candidate.is_file():
            return candidate
    return None


def vehicle_dbc_path() -> Path:
    """Path of ``vehicle.dbc``; raises :class:`DbcContractError` if neither location has it."""
    if _CHECKOUT.is_file():
        return _CHECKOUT
    installed = installed_vehicle_dbc()
    if installed is not None:
        return installed
    raise DbcContractError(f"vehicle.dbc not found: looked in {_CHECKOUT} and the installed estimator package")


@functools.lru_cache(maxsize=4)
def load_vehicle_dbc(path: str | None = None) -> cantools.database.can.Database:
    """Parsed vehicle DBC (cached)."""
    try:
        return cantools.database.load_file(str(path or vehicle_dbc_path()))
    except (OSError, cantools.database.UnsupportedDatabaseFormatError) as exc:
        raise DbcContractError(f"cannot load the vehicle DBC {path or vehicle_dbc_path()}: {exc}") from exc
