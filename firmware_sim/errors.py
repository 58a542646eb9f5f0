"""Errors raised by the simulator (firmware_sim never imports the estimator, so it has its own root)."""


class SimError(Exception):
    """Root of every firmware_sim error."""


class VehicleFileError(SimError, ValueError):
    """A vehicle TOML file is missing, unreadable, or has a bad key or value."""


class ScenarioError(SimError, ValueError):
    """Unknown scenario or a bad scenario parameter."""


class FaultSpecError(SimError, ValueError):
    """A fault-injection spec that cannot be parsed or names an unknown ECU/signal."""


class DbcContractError(SimError, ValueError):
    """The vehicle DBC lacks a frame or signal the simulated ECUs need, or uses an unsupported layout."""
