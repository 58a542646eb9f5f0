"""The demo: firmware_sim and the daemon loop in one process on python-can's virtual bus (``estimator demo``).

firmware_sim's ``run_live`` sends the scenario's frames (default: a 90 km/h lane change on dry road, the road
turning wet, a lane change on wet road) in real time; the daemon loop (``estimator.daemon.Daemon``) runs
against it on the same virtual channel, with a live terminal view. A recorder on the channel keeps every
frame. ``run_demo`` writes bus.log (inputs and outputs, candump -L, on the scenario's clock), truth.csv,
report.json and plot.png into its output directory and returns the report.

Fast mode drops the real-time pacing: the loop runs on a simulated clock, and each of its sleeps hands the
frames that fall due to ``run_live``; the run is then deterministic and takes a second or two.
"""
from __future__ import annotations

import json
import logging
import math
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from estimator.errors import EstimatorError, OutputError

CHANNEL = "vcan0"  # name of the in-process virtual channel (and of the channel in bus.log)
TAIL_S = 0.02  # [s] the loop runs on this long after the last frame (less than the input timeouts)
OUTPUT_FILES = ("bus.log", "truth.csv", "report.json", "plot.png")


class DemoUsageError(EstimatorError, ValueError):
    """A demo argument firmware_sim refuses (unknown scenario, speed out of range); the message says which."""


def scenario_names() -> list[str]:
    """firmware_sim's scenarios (imports firmware_sim, numba included: call it only when the demo runs)."""
    from firmware_sim.scenarios import REGISTRY

    return sorted(REGISTRY)


def prepare_output_dir(out: str | Path) -> Path:
    """Create ``out`` and check that it takes new files; OutputError (one line, naming it) if not."""
    out_dir = Path(out)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=out_dir, prefix=".demo.", suffix=".probe"):
            pass
    except OSError as exc:
        raise OutputError(f"--out {out_dir}: cannot write there: {exc.strerror or exc}") from exc
    return out_dir


class _Recorder:
    """Every frame on the channel, stamped on the scenario's clock."""

    def __init__(self, bus, output_ids):
        self.bus = bus
        self.output_ids = set(output_ids)
        self.rows: list[tuple[float, int, bytes, bool]] = []  # (t, id, data, is_estimator_output)

    def drain(self, stamp_outputs: float | None = None) -> None:
        """Take what is queued; outputs get stamp_outputs [s] if given (else their bus timestamp)."""
        while (msg := self.bus.recv(0.0)) is not None:
            is_output = msg.arbitration_id in self.output_ids
            t = stamp_outputs if (is_output and stamp_outputs is not None) else msg.timestamp
            self.rows.append((t, msg.arbitration_id, bytes(msg.data), is_output))


class _Chunk:
    """The slice of a SimResult that run_live sends during one sleep of the loop (fast mode)."""

    def __init__(self, frames):
        self.frames = frames


def _view(state: dict, truth: dict, daemon, estimator) -> object:
    """The live rich table: estimates beside truth, validity, loop stats."""
    from rich.table import Table

    from estimator.kernels.slots import OUT

    t = min(state["sim_time"](), state["duration"])
    o = estimator.outputs
    status = estimator.status
    tt = truth["t"]

    def at(column):
        return float(np.interp(t, tt, truth[column]))

    def flag(value):
        return "[green]valid[/]" if value > 0.5 else "[red]invalid[/]"

    table = Table(title=f"estimator demo: {state['title']}  t = {t:5.2f} / {state['duration']:.2f} s",
                  caption=f"mode {estimator.config.estimator.mode}, {estimator.config.estimator.rate_hz:.0f} Hz "
                          f"on python-can virtual:{CHANNEL}{' (fast)' if state['fast'] else ' (real time)'}")
    table.add_column("signal")
    table.add_column("estimate", justify="right")
    table.add_column("truth", justify="right")
    table.add_column("flag")
    table.add_row("beta [deg]", f"{math.degrees(o[OUT.BETA]):+.3f}", f"{at('beta_deg'):+.3f}", flag(o[OUT.BETA_VALID]))
    table.add_row("beta raw [deg]", f"{math.degrees(o[OUT.BETA_RAW]):+.3f}", "",
                  f"std {math.degrees(o[OUT.BETA_STD]):.3f} deg")
    table.add_row("C_f [N/rad]", f"{o[OUT.CF]:,.0f}", f"{at('cf_n_per_rad'):,.0f}", flag(o[OUT.CF_VALID]))
    table.add_row("C_r [N/rad]", f"{o[OUT.CR]:,.0f}", f"{at('cr_n_per_rad'):,.0f}", flag(o[OUT.CR_VALID]))
    table.add_row("road mu", "", f"{at('mu'):.2f}", "[green]converged[/]" if o[OUT.CONVERGED] > 0.5 else "")
    table.add_row("loop", f"{daemon.cycles} cycles", f"{daemon.overruns} overruns",
                  f"frames {status['accepted_frames']}  e2e {status['e2e_errors']}  "
                  f"timeouts 0x{status['timeout_mask']:03x}")
    return table


def simulate(scenario: str, speed_kmh: float, seed: int):
    """firmware_sim's run of the scenario; what firmware_sim refuses becomes DemoUsageError (one line)."""
    from firmware_sim.errors import SimError
    from firmware_sim.sim import simulate as sim_simulate

    try:
        return sim_simulate(scenario, speed_kmh=speed_kmh, seed=seed)
    except SimError as exc:
        raise DemoUsageError(f"--scenario {scenario} --speed {speed_kmh:g}: {exc}") from exc


def _run_fast(sim_bus, result, daemon_factory, recorder):
    """Lock-step: the loop's clock is simulated; each sleep advances it and run_live sends what fell due."""
    from firmware_sim.sim import run_live

    frames = result.frames
    clock = {"t": 0.0, "next": 0}
    end = frames[-1].timestamp + TAIL_S
    holder = {}

    def now():
        return clock["t"]

    def sleep(delay):
        recorder.drain(stamp_outputs=clock["t"])
        clock["t"] += delay
        start = clock["next"]
        stop = start
        while stop < len(frames) and frames[stop].timestamp <= clock["t"] + 1e-9:
            stop += 1
        if stop > start:
            run_live(sim_bus, _Chunk(frames[start:stop]), realtime=False)
            clock["next"] = stop
        if clock["t"] > end:
            holder["daemon"].request_stop()

    daemon = daemon_factory(now, sleep)
    holder["daemon"] = daemon
    return daemon, now


def _run_realtime(sim_bus, result, daemon_factory, state, stop):
    """Real time: the loop on the wall clock, run_live pacing the frames from a thread; (daemon, thread)."""
    from firmware_sim.sim import run_live

    daemon = daemon_factory(time.monotonic, time.sleep)
    launched = time.monotonic()
    state["sim_time"] = lambda: time.monotonic() - launched

    def drive():
        run_live(sim_bus, result, realtime=True, stop=stop)
        time.sleep(TAIL_S)
        daemon.request_stop()

    sim_thread = threading.Thread(target=drive, name="firmware-sim", daemon=True)
    sim_thread.start()
    return daemon, sim_thread


def _demo_config(config_path: str | None, mode: str | None):
    """The daemon's configuration: the file (else the defaults), the mode if given, on the virtual channel."""
    from estimator import config as config_module

    cfg = config_module.load(config_path) if config_path else config_module.default()
    if mode:
        cfg = cfg.with_mode(mode)
    return cfg.with_values("can", interface="virtual", channel=CHANNEL)


def _run_loop(result, cfg, estimator, codec, state: dict, console):
    """The daemon loop against run_live's frames on the virtual channel, with the live view until it stops;
    (daemon, recorded rows (t, id, data, is_estimator_output)). ``state['fast']`` picks the clock."""
    import can
    from rich.live import Live

    from estimator.commands.run import build_link
    from estimator.daemon import Daemon
    from estimator.sdnotify import Notifier

    fast = state["fast"]
    sim_bus = can.Bus(interface="virtual", channel=CHANNEL, preserve_timestamps=fast)
    recorder = _Recorder(can.Bus(interface="virtual", channel=CHANNEL), codec.output_ids)
    link = build_link(cfg, codec)  # as `estimator run` builds it: the inputs and the EST_* IDs (intrusion check)
    link.open(required=True)

    def daemon_factory(clock, sleep):
        return Daemon(cfg, estimator, link, Notifier(environ={}), clock=clock, sleep=sleep)

    sim_thread = None
    stop = threading.Event()
    try:
        if fast:
            daemon, sim_clock = _run_fast(sim_bus, result, daemon_factory, recorder)
            state["sim_time"] = sim_clock
        else:
            daemon, sim_thread = _run_realtime(sim_bus, result, daemon_factory, state, stop)
        with Live(get_renderable=lambda: _view(state, result.truth, daemon, estimator), console=console,
                  refresh_per_second=8, transient=False):
            daemon.run()
        console.print()
        recorder.drain()
    finally:
        stop.set()
        if sim_thread is not None:
            sim_thread.join(timeout=5.0)
        sim_bus.shutdown()
        recorder.bus.shutdown()
        link.close()
    return daemon, recorder.rows


def _on_scenario_clock(rows: list, frames, fast: bool) -> list:
    """The recorded rows sorted by time on the scenario's clock [s] (frames: what run_live sent)."""
    if not fast:  # wall-clock stamps -> the scenario's clock, from the inputs' earliest delivery
        inputs = [r for r in rows if not r[3]]
        sent = [f.timestamp for f in frames[:len(inputs)]]
        offset = min(r[0] - s for r, s in zip(inputs, sent))
        rows = [(t - offset, i, d, o) for t, i, d, o in rows]
    rows.sort(key=lambda r: r[0])
    return rows


def _frame_arrays(rows: list) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(timestamps [s], IDs, data [n, 8] uint8 zero-padded, is_estimator_output) of the recorded rows."""
    stamps = np.array([r[0] for r in rows])
    ids = np.array([r[1] for r in rows], dtype=np.int64)
    data = np.zeros((len(rows), 8), dtype=np.uint8)
    for k, r in enumerate(rows):
        data[k, :len(r[2])] = np.frombuffer(r[2][:8], dtype=np.uint8)
    is_output = np.array([r[3] for r in rows], dtype=bool)
    return stamps, ids, data, is_output


def run_demo(*, scenario: str = "road_change", speed_kmh: float = 90.0, seed: int = 0, out: str | Path = "demo-out",
             fast: bool = False, config_path: str | None = None, mode: str | None = None, console=None) -> dict:
    """Simulate, run the daemon loop against it with the live view, write OUTPUT_FILES into ``out``; the report.

    DemoUsageError for a scenario or speed firmware_sim refuses, OutputError for an ``out`` that cannot be
    written, each before anything runs (the scenario is checked first, so a bad one leaves no directory)."""
    from rich.console import Console

    from estimator import logio, metrics
    from estimator import plot as plotting
    from estimator.codec import load_codec
    from estimator.core import Estimator

    started = time.monotonic()
    console = console or Console()
    if scenario not in scenario_names():
        raise DemoUsageError(f"--scenario {scenario}: unknown scenario (choices: {', '.join(scenario_names())})")
    cfg = _demo_config(config_path, mode)
    for name in ("estimator.daemon", "estimator.bus"):  # their INFO lines would tear the live view
        logging.getLogger(name).setLevel(logging.WARNING)
    with console.status(f"simulating {scenario} at {speed_kmh:g} km/h (firmware_sim; a first run also "
                        "compiles the numba kernels into their cache)"):
        result = simulate(scenario, speed_kmh, seed)
        out_dir = prepare_output_dir(out)
        codec = load_codec()
        Estimator(cfg, codec).run_cycle(0.0)  # load the compiled kernels before the first real cycle
    estimator = Estimator(cfg, codec)
    truth = result.truth
    duration = result.frames[-1].timestamp
    state = {"title": f"{scenario} {speed_kmh:g} km/h", "duration": duration, "fast": fast}
    daemon, rows = _run_loop(result, cfg, estimator, codec, state, console)

    stamps, ids, data, is_output = _frame_arrays(_on_scenario_clock(rows, result.frames, fast))
    logio.write_candump(out_dir / "bus.log", np.maximum(stamps, 0.0), ids, data, is_rx=~is_output, channel=CHANNEL)
    from firmware_sim.sim import write_truth_csv

    write_truth_csv(out_dir / "truth.csv", truth)
    est = metrics.Estimates.from_frames(stamps[is_output], ids[is_output], data[is_output])
    report_metrics = metrics.evaluate(truth, est)
    report = {
        "scenario": scenario, "speed_kmh": speed_kmh, "seed": seed, "mode": cfg.estimator.mode,
        "realtime": not fast, "duration_s": round(duration, 3), "cycles": daemon.cycles,
        "overruns": daemon.overruns, "cycle_exceptions": daemon.cycle_exceptions,
        "frames_in": int((~is_output).sum()), "frames_out": int(is_output.sum()), "status": estimator.status,
        "metrics": report_metrics,
    }
    plotting.plot_run(out_dir / "plot.png", truth, est,
                      title=f"demo: {scenario} {speed_kmh:g} km/h, mode {cfg.estimator.mode}")
    report["wall_s"] = round(time.monotonic() - started, 2)
    (out_dir / "report.json").write_text(json.dumps(report, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    report["out_dir"] = str(out_dir)  # not in report.json: where the files went
    return report
