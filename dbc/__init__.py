"""The CAN database files: the single source of truth for every frame on the bus.

``vehicle.dbc`` holds the inputs (motors, load-sensing hubs, steering, IMU); ``estimator.dbc``
the estimator's outputs. Installed as the data package ``estimator.dbc``.
"""
from pathlib import Path

DBC_DIR = Path(__file__).resolve().parent
VEHICLE_DBC = DBC_DIR / "vehicle.dbc"
ESTIMATOR_DBC = DBC_DIR / "estimator.dbc"
