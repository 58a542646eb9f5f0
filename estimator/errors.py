"""The estimator's error tree.

    EstimatorError
     +-- ConfigError (ValueError)   a bad config key or value; the message names the key
     +-- DbcError (ValueError)      a DBC that breaks the frame contract; the message names message/signal
     +-- BusError (OSError)         the CAN interface could not be opened or used
     +-- LogError (ValueError)      an unreadable input log
     +-- SignalTableError (ValueError)  a bad signal table or map (replay --signals); names column and row
     +-- OutputError (OSError)      an output file that cannot be written, or would overwrite an input

Each is also a subclass of the matching built-in, and is raised ``from`` its cause.
"""


class EstimatorError(Exception):
    """Root of every error this package raises on purpose."""


class ConfigError(EstimatorError, ValueError):
    """A configuration key or value is wrong."""


class DbcError(EstimatorError, ValueError):
    """A DBC file does not satisfy the frame contract."""


class BusError(EstimatorError, OSError):
    """The CAN bus could not be opened or used."""


class LogError(EstimatorError, ValueError):
    """An input log could not be read."""


class SignalTableError(EstimatorError, ValueError):
    """A signal table or its map (``estimator replay --signals``) is wrong; the message names column and row."""


class OutputError(EstimatorError, OSError):
    """An output path cannot be written, or names one of the inputs; the message names the path."""
