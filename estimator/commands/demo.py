"""estimator demo: firmware_sim and the daemon loop in one process on python-can's virtual bus.

A simulated car drives the scenario (default: a 90 km/h lane change on dry road, the road turning wet, a lane
change on wet road) and sends its ECUs' frames on python-can's in-process virtual bus; the daemon loop runs
against it with a live terminal view. At the end: the metrics table, and the output directory (default
demo-out/) with bus.log (inputs and outputs, candump -L, on the scenario's clock), truth.csv, report.json and
plot.png. The work is done by estimator.demo.

--fast drops the real-time pacing: the loop runs on a simulated clock and the run is deterministic (a second
or two once the kernels are compiled).
"""
from __future__ import annotations

import argparse
import sys

# firmware_sim's scenarios (tests/test_cli.py checks this list against firmware_sim.scenarios.REGISTRY; it is
# spelt out here because importing firmware_sim takes numba and over a second)
SCENARIOS = ("constant_radius", "corner_brake", "faulty_lane_change", "lane_change", "mu_split", "paper_case",
             "road_change", "sine_with_dwell", "slalom", "step_steer", "straight_cruise", "track")
MODES = ("paper", "coupled", "robust")


def add_subparser(sub: argparse._SubParsersAction, name: str) -> None:
    parser = sub.add_parser(name, help="simulated car + estimator daemon in one process, live view, metrics",
                            description=__doc__.splitlines()[0],
                            epilog="Exit codes: 0 ok, 1 runtime failure, 2 a bad argument or an unwritable --out.")
    parser.add_argument("--fast", action="store_true", help="no real-time pacing (simulated clock)")
    parser.add_argument("--out", metavar="DIR", default="demo-out", help="output directory (default demo-out)")
    parser.add_argument("--config", metavar="FILE", help="estimator TOML config (default: built-in defaults)")
    parser.add_argument("--mode", choices=MODES, help="override [estimator] mode: " + ", ".join(MODES))
    parser.add_argument("--scenario", default="road_change", metavar="NAME",
                        help="firmware_sim scenario, one of: " + ", ".join(SCENARIOS) + " (default road_change)")
    parser.add_argument("--speed", type=float, default=90.0,
                        help="speed [km/h], 3.6 to 360 (default 90)")
    parser.add_argument("--seed", type=int, default=0, help="sensor-noise seed (default 0)")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from rich.console import Console

    from estimator import metrics
    from estimator.demo import DemoUsageError, run_demo
    from estimator.errors import OutputError

    console = Console()
    try:
        report = run_demo(scenario=args.scenario, speed_kmh=args.speed, seed=args.seed, out=args.out,
                          fast=args.fast, config_path=args.config, mode=args.mode, console=console)
    except (DemoUsageError, OutputError) as exc:  # bad usage: one line, exit 2
        print(f"estimator demo: error: {exc}", file=sys.stderr)
        return 2
    metrics.print_table(report["metrics"], title=f"demo accuracy against truth (mode {report['mode']})",
                        console=console)
    console.print(f"demo: {report['cycles']} cycles, {report['overruns']} overruns, {report['frames_in']} frames "
                  f"in, {report['frames_out']} out, e2e errors {report['status']['e2e_errors']}; wrote "
                  f"{report['out_dir']}/bus.log, truth.csv, report.json, plot.png in {report['wall_s']:.1f} s")
    return 0
