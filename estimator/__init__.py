"""Vehicle-state estimator for four-in-wheel-motor EVs: cornering stiffness C_f, C_r and sideslip beta."""

__version__ = "0.1.0"
