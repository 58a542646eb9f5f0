"""firmware_sim: the outside world for the estimator - a nonlinear two-track EV with four in-wheel motors,
its simulated ECUs on CAN (frames from ``dbc/vehicle.dbc``), and the ground truth.

Never imports the estimator; finds the DBC through :mod:`firmware_sim.dbc`.
"""
from .faults import Fault, parse_fault
from .scenarios import REGISTRY
from .sim import (CORE_COLUMNS, SimResult, read_truth_csv, run_live, simulate, truth_dict, write_log,
                  write_truth_csv)
from .vehicle import Vehicle, load_vehicle

__all__ = ["simulate", "SimResult", "write_log", "write_truth_csv", "read_truth_csv", "run_live", "REGISTRY",
           "Fault", "parse_fault", "Vehicle", "load_vehicle", "CORE_COLUMNS", "truth_dict"]
