"""Kernel speed figures: DD1 step (numba, numpy reference, filterpy UKF), cycle step, 1 h batch, start-up.

``run(quick=False)`` returns, all measured in this one run (medians):
  dd1_step_us           one DD1 step of the 6-state (31)/(32), inside a jitted loop
  cycle_step_us         the full per-cycle step called from Python (paper mode, as the figures above)
  cycle_step_robust_us  the same in the default robust mode (hub forces in the rows)
  dd1_numpy_step_us     the plain numpy reference DD1 on the same model
  ukf_filterpy_step_us  filterpy's UnscentedKalmanFilter (predict + update) on the same model
  batch_1h_s            360,000 full steps (1 h at 100 Hz) in run_batch
  cold_compile_s        fresh subprocess, empty NUMBA_CACHE_DIR: import + first cycle (compiles everything)
  cached_first_call_s   fresh subprocess, warm cache: import + first cycle
  cached_first_call_without_scipy_s   the same with scipy hidden: numba's BLAS probe imports scipy.linalg
                        (about 0.25 s here) whenever scipy is installed, which only the bench extra (filterpy)
                        brings; a deployed daemon without it starts this fast
"""
from __future__ import annotations

import math
import os
import subprocess
import sys
import tempfile
import time

import numpy as np
from numba import njit

from estimator import config
from estimator import kernelcache
from estimator.kernels import step
from estimator.kernels.dd1 import dd1_step
from estimator.kernels.model import VEHICLE_MODEL
from estimator.kernels.slots import IN, N_INPUTS, N_OUTPUTS, Mode, P
from estimator.reference import dd1 as ref

NX, NY = 6, 5
_SQ = np.array([0.01, 0.05, 500.0, 500.0, 2000.0, 2000.0]) * 0.1
_SR = np.array([0.005, 150.0, 150.0, 1000.0, 1000.0])
_X0 = np.array([0.0, 0.0, 0.0, 0.0, 30000.0, 30000.0])
_S0 = np.diag([0.05, 0.05, 1500.0, 1500.0, 10000.0, 10000.0])

# Run in a fresh interpreter: import the kernels, build a state and run one cycle; print the seconds.
_STARTUP_SCRIPT = """
import time
t0 = time.perf_counter()
{prelude}
import numpy as np
from estimator import config
from estimator.kernels import step
from estimator.kernels.slots import N_INPUTS, N_OUTPUTS, IN, Mode
params = config.default_params(Mode.{mode})
state = step.new_state(params)
inputs = np.zeros(N_INPUTS)
inputs[IN.DT] = params[1]
outputs = np.zeros(N_OUTPUTS)
step.cycle_step(params, inputs, state, outputs)
step.run_batch(params, inputs.reshape(1, -1), state, outputs.reshape(1, -1))
print(time.perf_counter() - t0)
"""
_HIDE_SCIPY = """
import importlib.abc, sys
class _HideScipy(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name == "scipy" or name.startswith("scipy."):
            raise ImportError("scipy hidden for the start-up figure")
sys.meta_path.insert(0, _HideScipy())
"""


def _measurement_sequence(n: int, seed: int = 0):
    """Plausible per-step model inputs [v_x, delta, F_x * 4] and measurements for a lane change."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 0.01
    inputs = np.zeros((n, 6))
    inputs[:, 0] = 25.0
    inputs[:, 1] = 0.03 * np.sin(2 * math.pi * 0.5 * t)
    inputs[:, 2:] = rng.normal(0.0, 100.0, size=(n, 4))
    ys = np.zeros((n, NY))
    ys[:, 0] = 0.2 * np.sin(2 * math.pi * 0.5 * t - 0.3)
    ys[:, 1] = 2500.0 * np.sin(2 * math.pi * 0.5 * t - 0.2) + rng.normal(0, 150, n)
    ys[:, 2] = 2000.0 * np.sin(2 * math.pi * 0.5 * t - 0.4) + rng.normal(0, 150, n)
    ys[:, 3] = 40000.0
    ys[:, 4] = 50000.0
    return inputs, ys


@njit(cache=True)
def _dd1_loop(params, inputs, ys, dt, x, sqrt_cov, sq, sr, compound, syx, gain, point, value, innovation):
    """dd1_step over the rows of inputs/ys (the timed loop of dd1_step_us)."""
    for k in range(inputs.shape[0]):
        dd1_step(VEHICLE_MODEL, params, inputs[k], dt, ys[k], x, sqrt_cov, sq, sr, compound, syx, gain,
                 point, value, innovation)


kernelcache.refresh_stale_caches([_dd1_loop, *kernelcache.loaded_dispatchers()])


def _median_time(fn, repeats: int, setup=None) -> float:
    """Median wall time [s] of fn() over repeats (short samples, so a preempted one is an outlier)."""
    samples = []
    for _ in range(repeats):
        if setup is not None:
            setup()
        t0 = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - t0)
    return float(np.median(samples))


def dd1_numba_us(params, chunk: int, repeats: int) -> float:
    """Median us per DD1 step, timed over chunks of ``chunk`` steps of a jitted loop."""
    inputs, ys = _measurement_sequence(chunk)
    buffers = (np.zeros((NX, 2 * NX)), np.zeros((NY, NX)), np.zeros((NX, NY)), np.zeros(NX), np.zeros(NX),
               np.zeros(NY))
    x, s = _X0.copy(), _S0.copy()

    def setup():
        x[:] = _X0
        s[:] = _S0

    def once():
        _dd1_loop(params, inputs, ys, 0.01, x, s, _SQ, _SR, *buffers)

    once()  # compile / load
    return _median_time(once, repeats, setup) / chunk * 1e6


def dd1_numpy_us(params, n: int) -> float:
    inputs, ys = _measurement_sequence(n)
    x, s = _X0.copy(), _S0.copy()
    sq, sr = np.diag(_SQ), np.diag(_SR)
    samples = []
    for k in range(n):
        t0 = time.perf_counter()
        f, g, constrain = ref.vehicle_model(params, inputs[k, 0], inputs[k, 1], inputs[k, 2:], 0.01)
        x, s = ref.dd1_step(f, g, x, s, sq, sr, ys[k], constrain)
        samples.append(time.perf_counter() - t0)
    return float(np.median(samples)) * 1e6


def ukf_filterpy_us(params, n: int) -> float:
    """filterpy's UKF (Merwe sigma points) on the same model, transition and measurement of the reference."""
    from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter

    inputs, ys = _measurement_sequence(n)
    points = MerweScaledSigmaPoints(NX, alpha=1e-3, beta=2.0, kappa=0.0)
    model = {}

    def fx(x, dt):
        return model["f"](x)

    def hx(x):
        return model["g"](x)

    ukf = UnscentedKalmanFilter(dim_x=NX, dim_z=NY, dt=0.01, fx=fx, hx=hx, points=points)
    ukf.x = _X0.copy()
    ukf.P = _S0 @ _S0.T
    ukf.Q = np.diag(_SQ**2)
    ukf.R = np.diag(_SR**2)
    samples = []
    for k in range(n):
        t0 = time.perf_counter()
        f, g, _ = ref.vehicle_model(params, inputs[k, 0], inputs[k, 1], inputs[k, 2:], 0.01)
        model["f"], model["g"] = f, g
        ukf.predict()
        ukf.update(ys[k])
        samples.append(time.perf_counter() - t0)
    return float(np.median(samples)) * 1e6


def _cycle_rows(params, n: int) -> np.ndarray:
    """n cycles of a driving pattern (lane changes at 25 m/s) as inputs rows."""
    rng = np.random.default_rng(1)
    t = np.arange(n) * params[P.DT]
    rows = np.zeros((n, N_INPUTS))
    rows[:, IN.DT] = params[P.DT]
    rows[:, IN.MOTOR_FL_OK:IN.TORQUE_OK_RR + 1] = 1.0
    rows[:, IN.WHEEL_SPEED_FL:IN.WHEEL_SPEED_RR + 1] = 25.0 / params[P.WHEEL_RADIUS] + rng.normal(0, 0.1, (n, 4))
    rows[:, IN.MOTOR_TORQUE_FL:IN.MOTOR_TORQUE_RR + 1] = 60.0 + rng.normal(0, 5, (n, 4))
    delta = 0.03 * np.sin(2 * math.pi * 0.5 * t)
    rows[:, IN.STEER_WHEEL_ANGLE] = delta * params[P.STEERING_RATIO]
    rows[:, IN.YAW_RATE] = 0.2 * np.sin(2 * math.pi * 0.5 * t - 0.3)
    rows[:, IN.LAT_ACCEL] = 5.0 * np.sin(2 * math.pi * 0.5 * t - 0.3)
    for w, amplitude in enumerate((1300.0, 1300.0, 1000.0, 1000.0)):
        rows[:, IN.FY_FL + w] = amplitude * np.sin(2 * math.pi * 0.5 * t - 0.2) + rng.normal(0, 30, n)
    rows[:, IN.FZ_FL:IN.FZ_RR + 1] = 2800.0
    return rows


def cycle_step_us(params, n: int, repeats: int) -> float:
    """Median us per cycle_step called from Python, timed over chunks of n calls."""
    rows = _cycle_rows(params, n)
    state = step.new_state(params)
    out = np.zeros(N_OUTPUTS)
    cycle = step.cycle_step
    cycle(params, rows[0], state, out)

    def once():
        for k in range(n):
            cycle(params, rows[k], state, out)

    return _median_time(once, repeats) / n * 1e6


def batch_s(params, n: int, repeats: int) -> float:
    rows = _cycle_rows(params, n)
    out = np.zeros((n, N_OUTPUTS))
    step.run_batch(params, rows[:10], step.new_state(params), out[:10])
    return _median_time(lambda: step.run_batch(params, rows, step.new_state(params), out), repeats)


def startup_s(cache_dir: str | None, mode: str = "PAPER", hide_scipy: bool = False) -> float:
    """Seconds from import to the end of the first cycle in a fresh interpreter."""
    env = dict(os.environ)
    if cache_dir is not None:
        env["NUMBA_CACHE_DIR"] = cache_dir
    script = _STARTUP_SCRIPT.format(mode=mode, prelude=_HIDE_SCIPY if hide_scipy else "")
    result = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True)
    if result.returncode != 0:
        raise RuntimeError(f"start-up subprocess failed:\n{result.stderr[-2000:]}")
    return float(result.stdout.strip().splitlines()[-1])


def run(quick: bool = False) -> dict[str, float]:
    """All kernel figures of one run (medians); quick=True for a short smoke run."""
    params = config.default_params(Mode.PAPER)
    figures: dict[str, float] = {}
    with tempfile.TemporaryDirectory(prefix="numba-cold-") as cold:
        figures["cold_compile_s"] = startup_s(cold)
    startup_s(None)  # make sure the regular cache is warm for this interpreter and these sources
    repeats = 1 if quick else 5
    figures["cached_first_call_s"] = float(np.median([startup_s(None) for _ in range(repeats)]))
    figures["cached_first_call_without_scipy_s"] = float(np.median([startup_s(None, hide_scipy=True)
                                                                    for _ in range(repeats)]))
    figures["dd1_step_us"] = dd1_numba_us(params, 1_000, 11 if quick else 51)
    figures["cycle_step_us"] = cycle_step_us(params, 1_000, 5 if quick else 21)
    figures["cycle_step_robust_us"] = cycle_step_us(config.default_params(Mode.ROBUST), 1_000, 5 if quick else 21)
    figures["dd1_numpy_step_us"] = dd1_numpy_us(params, 100 if quick else 1_000)
    skipped = filterpy_figure(figures, params, 100 if quick else 1_000)
    figures["batch_1h_s"] = batch_s(params, 360_000, 1 if quick else 3)
    if skipped:
        figures["skipped"] = skipped
    return figures


FILTERPY_REASON = "needs filterpy (the bench extra: pip install -e '.[bench]')"


def filterpy_figure(figures: dict, params, n: int) -> dict[str, str]:
    """ukf_filterpy_step_us into figures, or {figure: reason} when filterpy is not installed."""
    from estimator.benchmarks import missing

    if missing("filterpy"):
        return {"ukf_filterpy_step_us": FILTERPY_REASON}
    figures["ukf_filterpy_step_us"] = ukf_filterpy_us(params, n)
    return {}


if __name__ == "__main__":
    for key, value in run(quick="--quick" in sys.argv).items():
        print(f"{key:24} {value:10.4g}")
