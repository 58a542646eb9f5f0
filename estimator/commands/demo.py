"""``estimator demo``: firmware_sim and the daemon loop in one process on python-can's virtual bus.

firmware_sim's ``run_live`` sends the scenario's frames (default: a 90 km/h lane change on dry road, the road
turning wet, a lane change on wet road) in real time; the daemon loop (``estimator.daemon.Daemon``) runs
against it on the same virtual channel, with a live terminal view. A recorder on the channel keeps every
frame. At the end: the metrics table, and ``demo-out/`` with bus.log (inputs and outputs, candump -L, on
the scenario's clock), truth.csv, report.json and plot.png.

``--fast`` drops the real-time pacing: the loop runs on a simulated clock, and each of its sleeps hands
the frames that fall due to ``run_live``; the run is then deterministic and takes a second or two.
"""
from __future__ import annotations

import argparse
import json
import logging
import math
import threading
import time
from pathlib import Path

import numpy as np

CHANNEL = "vcan0"  # name of the in-process virtual channel (and of the channel in bus.log)
TAIL_S = 0.02  # [s] the loop runs on this long after the last frame (less than the input timeouts)


def add_subparser(sub: argparse._SubParsersAction, name: str) -> None:
    parser = sub.add_parser(name, help="simulated car + estimator daemon in one process, live view, metrics",
                            description=__doc__.splitlines()[0])
    parser.add_argument("--fast", action="store_true", help="no real-time pacing (simulated clock)")
    parser.add_argument("--out", metavar="DIR", default="demo-out", help="output directory (default demo-out)")
    parser.add_argument("--config", metavar="FILE", help="estimator TOML config (default: built-in defaults)")
    parser.add_argument("--mode", choices=("paper", "coupled", "robust"), help="override [estimator] mode")
    parser.add_argument("--scenario", default="road_change", help="firmware_sim scenario (default road_change)")
    parser.add_argument("--speed", type=float, default=90.0, help="speed [km/h] (default 90)")
    parser.add_argument("--seed", type=int, default=0, help="sensor-noise seed (default 0)")
    parser.set_defaults(func=run)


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
                  f"std {math.degrees(o[OUT.BETA_STD]):.3f}")
    table.add_row("C_f [N/rad]", f"{o[OUT.CF]:,.0f}", f"{at('cf_n_per_rad'):,.0f}", flag(o[OUT.CF_VALID]))
    table.add_row("C_r [N/rad]", f"{o[OUT.CR]:,.0f}", f"{at('cr_n_per_rad'):,.0f}", flag(o[OUT.CR_VALID]))
    table.add_row("road mu", "", f"{at('mu'):.2f}", "[green]converged[/]" if o[OUT.CONVERGED] > 0.5 else "")
    table.add_row("loop", f"{daemon.cycles} cycles", f"{daemon.overruns} overruns",
                  f"frames {status['accepted_frames']}  e2e {status['e2e_errors']}  "
                  f"timeouts 0x{status['timeout_mask']:03x}")
    return table


def _simulate(args):
    import firmware_sim

    simulate = getattr(firmware_sim, "simulate", None)
    if simulate is None:
        from firmware_sim.sim import simulate
    return simulate(args.scenario, speed_kmh=args.speed, seed=args.seed)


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


def run(args: argparse.Namespace) -> int:
    import can
    from rich.console import Console
    from rich.live import Live

    from estimator import logio, metrics
    from estimator import plot as plotting
    from estimator.bus import CanLink
    from estimator.codec import load_codec
    from estimator.commands.replay import load_config
    from estimator.core import Estimator
    from estimator.daemon import Daemon
    from estimator.sdnotify import Notifier

    started = time.monotonic()
    console = Console()
    for name in ("estimator.daemon", "estimator.bus"):  # their INFO lines would tear the live view
        logging.getLogger(name).setLevel(logging.WARNING)
    cfg = load_config(args.config, args.mode).with_values("can", interface="virtual", channel=CHANNEL)
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    with console.status(f"simulating {args.scenario} at {args.speed:g} km/h (firmware_sim; a first run also "
                        "compiles the numba kernels into their cache)"):
        result = _simulate(args)
        codec = load_codec()
        Estimator(cfg, codec).run_cycle(0.0)  # load the compiled kernels before the first real cycle
    estimator = Estimator(cfg, codec)
    truth = result.truth
    duration = result.frames[-1].timestamp

    sim_bus = can.Bus(interface="virtual", channel=CHANNEL, preserve_timestamps=args.fast)
    recorder = _Recorder(can.Bus(interface="virtual", channel=CHANNEL), codec.output_ids)
    link = CanLink("virtual", CHANNEL, codec.input_ids)
    link.open(required=True)

    def daemon_factory(clock, sleep):
        return Daemon(cfg, estimator, link, Notifier(environ={}), clock=clock, sleep=sleep)

    state = {"title": f"{args.scenario} {args.speed:g} km/h", "duration": duration, "fast": args.fast}
    sim_thread = None
    stop = threading.Event()
    try:
        if args.fast:
            daemon, sim_clock = _run_fast(sim_bus, result, daemon_factory, recorder)
            state["sim_time"] = sim_clock
        else:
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
        with Live(get_renderable=lambda: _view(state, truth, daemon, estimator), console=console,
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

    rows = recorder.rows
    if not args.fast:  # wall-clock stamps -> the scenario's clock, from the inputs' earliest delivery
        inputs = [r for r in rows if not r[3]]
        sent = [f.timestamp for f in result.frames[:len(inputs)]]
        offset = min(r[0] - s for r, s in zip(inputs, sent))
        rows = [(t - offset, i, d, o) for t, i, d, o in rows]
    rows.sort(key=lambda r: r[0])
    stamps = np.array([r[0] for r in rows])
    ids = np.array([r[1] for r in rows], dtype=np.int64)
    data = np.zeros((len(rows), 8), dtype=np.uint8)
    for k, r in enumerate(rows):
        data[k, :len(r[2])] = np.frombuffer(r[2][:8], dtype=np.uint8)
    is_output = np.array([r[3] for r in rows], dtype=bool)
    logio.write_candump(out_dir / "bus.log", np.maximum(stamps, 0.0), ids, data, is_rx=~is_output, channel=CHANNEL)
    from firmware_sim.sim import write_truth_csv

    write_truth_csv(out_dir / "truth.csv", truth)
    est = metrics.Estimates.from_frames(stamps[is_output], ids[is_output], data[is_output])
    report_metrics = metrics.evaluate(truth, est)
    report = {
        "scenario": args.scenario, "speed_kmh": args.speed, "seed": args.seed, "mode": cfg.estimator.mode,
        "realtime": not args.fast, "duration_s": round(duration, 3), "cycles": daemon.cycles,
        "overruns": daemon.overruns, "cycle_exceptions": daemon.cycle_exceptions,
        "frames_in": int((~is_output).sum()), "frames_out": int(is_output.sum()), "status": estimator.status,
        "metrics": report_metrics,
    }
    plotting.plot_run(out_dir / "plot.png", truth, est,
                      title=f"demo: {args.scenario} {args.speed:g} km/h, mode {cfg.estimator.mode}")
    report["wall_s"] = round(time.monotonic() - started, 2)
    (out_dir / "report.json").write_text(json.dumps(report, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    metrics.print_table(report_metrics, title=f"demo accuracy against truth (mode {cfg.estimator.mode})",
                        console=console)
    console.print(f"demo: {daemon.cycles} cycles, {daemon.overruns} overruns, {report['frames_in']} frames in, "
                  f"{report['frames_out']} out, e2e errors {estimator.status['e2e_errors']}; wrote "
                  f"{out_dir}/bus.log, truth.csv, report.json, plot.png in {report['wall_s']:.1f} s")
    return 0
