"""``firmware-sim``: record | run | list | bench | make-test-data."""
from __future__ import annotations

import argparse
import ast
import sys
import time

from .errors import SimError
from .faults import KINDS as FAULT_KINDS

# the ECUs a --fault can name: the input messages of dbc/vehicle.dbc (tests/test_sim_cli.py checks the list)
FAULT_ECUS = ("MOTOR_FL", "MOTOR_FR", "MOTOR_RL", "MOTOR_RR", "TIRE_FL", "TIRE_FR", "TIRE_RL", "TIRE_RR", "STEERING",
              "IMU")


def _value(text: str):
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def _params(items: list[str]) -> dict:
    out = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise SimError(f"{item!r}: expected key=value")
        out[key.strip()] = _value(value.strip())
    return out


def _add_scenario_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", required=True, help="scenario name (see firmware-sim list)")
    p.add_argument("--speed", type=float, default=None, help="speed [km/h] (default: the scenario's)")
    p.add_argument("--seed", type=int, default=0, help="random seed (same seed -> identical log)")
    p.add_argument("--vehicle", default=None, help="vehicle TOML file or shipped name (default, heavy)")
    p.add_argument("--duration", type=float, default=None, help="override the scenario duration [s]")
    p.add_argument("--param", action="append", metavar="KEY=VALUE", help="scenario parameter (repeatable)")
    p.add_argument("--fault", action="append", metavar="SPEC",
                   help="fault kind:ECU[:start-end][:key=value,...] (repeatable), e.g. bad_crc:IMU:2-3 or "
                        "drop:TIRE_FL::p=0.5; kinds: " + ", ".join(FAULT_KINDS) + "; ECUs: "
                        + ", ".join(FAULT_ECUS) + ", or a pattern of them (*, TIRE_*, TIRE_F?)")
    p.add_argument("--gyro-bias", type=float, default=0.0, help="gyro bias [rad/s]")
    p.add_argument("--force-gain-error", type=float, default=0.0,
                   help="lateral-force sensor gain error, relative (0.05 = +5 %%)")
    p.add_argument("--sensor", action="append", metavar="KEY=VALUE",
                   help="whole-run sensor error (repeatable): ay_offset_mps2, ax_offset_mps2, steer_offset_rad, "
                        "gyro_drift_rad_s2, imu_delay_cycles, steering_delay_cycles, gyro_bias_rad_s, "
                        "force_gain_error")
    p.add_argument("--roll", choices=("on", "off"), default=None,
                   help="roll dynamics of the sprung mass (default: the scenario's, else the vehicle file's)")


def _simulate(args, progress=None):
    from .sim import simulate
    return simulate(args.scenario, speed_kmh=args.speed, seed=args.seed, vehicle=args.vehicle,
                    duration_s=args.duration, faults=args.fault or (), gyro_bias_rad_s=args.gyro_bias,
                    force_gain_error=args.force_gain_error, progress=progress, sensor=_params(args.sensor),
                    roll_dynamics=None if args.roll is None else args.roll == "on", **_params(args.param))


class _LazyBar:
    """A rich progress bar that only appears once the run has taken longer than a second."""

    def __init__(self, label: str):
        self.label = label
        self.start = time.monotonic()
        self.bar = None
        self.task = None

    def __call__(self, fraction: float) -> None:
        if self.bar is None and time.monotonic() - self.start > 1.0 and fraction < 1.0:
            from rich.progress import Progress
            self.bar = Progress(transient=True)
            self.bar.start()
            self.task = self.bar.add_task(self.label, total=1.0)
        if self.bar is not None:
            self.bar.update(self.task, completed=fraction)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.stop()


def cmd_record(args) -> int:
    from .sim import write_log, write_truth_csv
    bar = _LazyBar(f"simulating {args.scenario}")
    try:
        result = _simulate(args, progress=bar)
    finally:
        bar.close()
    write_log(args.output, result.frames)
    if args.truth:
        write_truth_csv(args.truth, result.truth, columns=list(result.truth) if args.all_columns else None)
    print(f"{args.output}: {len(result.frames)} frames, {result.duration_s:.2f} s"
          + (f"; truth {args.truth}" if args.truth else ""))
    return 0


def cmd_run(args) -> int:
    import can
    from .sim import run_live
    result = _simulate(args)
    print(f"sending {len(result.frames)} frames of {args.scenario} ({result.duration_s:.1f} s) on "
          f"{args.interface}:{args.channel}", file=sys.stderr)
    try:
        bus = can.Bus(interface=args.interface, channel=args.channel)
    except (can.CanError, OSError, ValueError, ImportError) as exc:
        raise SimError(f"cannot open {args.interface}:{args.channel}: {exc}") from exc
    with bus:
        try:
            for _ in range(args.repeat):
                run_live(bus, result, realtime=not args.fast)
        except KeyboardInterrupt:
            return 130
    return 0


def cmd_list(args) -> int:
    from .scenarios import describe
    for name, description, params, speed in describe():
        print(f"{name:16s} {description}")
        shown = ", ".join(f"{k}={v!r}" for k, v in params.items())
        print(f"{'':16s}   speed_kmh={speed:g}" + (f", {shown}" if shown else ""))
    return 0


def bench(duration_s: float = 10.0) -> dict:
    """Wall time to record a ``duration_s`` lane change at a 1 kHz plant rate (simulate + write log)."""
    import tempfile
    from pathlib import Path

    from .sim import simulate, write_log
    simulate("lane_change", duration_s=1.0)  # warm-up: JIT cache load
    start = time.perf_counter()
    result = simulate("lane_change", speed_kmh=90.0, duration_s=duration_s, plant_hz=1000.0)
    sim_s = time.perf_counter() - start
    with tempfile.TemporaryDirectory() as tmp:
        write_log(Path(tmp) / "bench.log", result.frames)
    total = time.perf_counter() - start
    return {"record_s": total, "simulate_s": sim_s, "manoeuvre_s": duration_s, "frames": len(result.frames),
            "realtime_factor": duration_s / total}


def cmd_bench(args) -> int:
    figures = bench(args.duration)
    print(f"record {args.duration:g} s lane change at 1 kHz: {figures['record_s']:.3f} s "
          f"(simulate {figures['simulate_s']:.3f} s, {figures['frames']} frames, "
          f"{figures['realtime_factor']:.0f}x real time; goal <= 2 s)")
    return 0


def cmd_make_test_data(args) -> int:
    from .testdata import make_test_data
    make_test_data(args.directory, names=args.only)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="firmware-sim", description="Simulated EV and its CAN ECUs")
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("record", help="simulate as fast as possible into a candump -L log and a truth CSV",
                       description="Simulate a scenario as fast as possible and write its ECUs' frames as a "
                                   "candump -L log, and the plant's truth (beta, C_f, C_r, mu, ...) as a CSV.")
    _add_scenario_args(p)
    p.add_argument("--output", "-o", required=True, help="candump -L log to write")
    p.add_argument("--truth", default=None, help="truth CSV to write")
    p.add_argument("--all-columns", action="store_true", help="write every truth column, not the core set")
    p.set_defaults(func=cmd_record)
    p = sub.add_parser("run", help="send a scenario live in real time on a python-can bus",
                       description="Simulate a scenario, then send its frames on a python-can bus in real time "
                                   "(or as fast as possible with --fast), e.g. on vcan0 beside estimator run.")
    _add_scenario_args(p)
    p.add_argument("--interface", default="socketcan", help="python-can interface (virtual, socketcan, ...)")
    p.add_argument("--channel", default="vcan0", help="CAN channel (default vcan0)")
    p.add_argument("--repeat", type=int, default=1, help="send the run this many times")
    p.add_argument("--fast", action="store_true", help="send as fast as possible, not in real time")
    p.set_defaults(func=cmd_run)
    p = sub.add_parser("list", help="list the scenarios and their parameters",
                       description="List every scenario with its description, default speed and parameters "
                                   "(set them with --param KEY=VALUE).")
    p.set_defaults(func=cmd_list)
    p = sub.add_parser("bench", help="time the recording of a 10 s manoeuvre (goal <= 2 s)",
                       description="Time the recording (simulate at a 1 kHz plant rate + write the log) of a "
                                   "lane change; the goal is <= 2 s for 10 s.")
    p.add_argument("--duration", type=float, default=10.0, help="manoeuvre length [s] (default 10)")
    p.set_defaults(func=cmd_bench)
    p = sub.add_parser("make-test-data", help="regenerate the shipped logs + truth (tests/data)",
                       description="Regenerate the shipped test logs and their truth CSVs into DIRECTORY "
                                   "(tests/data in this repository).")
    p.add_argument("directory", help="where to write the logs and truth CSVs")
    p.add_argument("--only", action="append", help="regenerate only this file stem (repeatable)")
    p.set_defaults(func=cmd_make_test_data)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (SimError, OSError) as exc:
        print(f"firmware-sim: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
