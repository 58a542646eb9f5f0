"""``estimator replay``: a drive log (or a signal table) through the daemon's step code, EST_* frames out,
metrics against truth."""
from __future__ import annotations

import argparse
import sys


def add_subparser(sub: argparse._SubParsersAction, name: str) -> None:
    parser = sub.add_parser(
        name, help="replay a CAN log (or a table of signals) through the estimator (as fast as possible, on the "
                   "input's clock)",
        description="Replay INPUT (candump -L .log, or any python-can format: .asc .blf .mf4 .trc .csv, "
                    "optionally .gz) through the estimator's cycle step at the configured rate, write the "
                    "EST_* frames as a candump -L log, and with --truth compare against firmware_sim truth. "
                    "Or, instead of INPUT, --signals TABLE --map MAP.toml: a table of physical signals (CSV, "
                    ".csv.gz, Parquet) becomes the frames of dbc/vehicle.dbc at their DBC cycle times (E2E "
                    "protected, as the ECUs send them) and takes the same path; --truth-column compares BETA "
                    "with a column of the table.")
    parser.add_argument("input", metavar="INPUT", nargs="?", help="the input CAN log (or use --signals)")
    parser.add_argument("--signals", metavar="TABLE", help="a table of signals (.csv, .csv.gz, .parquet) instead "
                                                          "of INPUT; needs --map")
    parser.add_argument("--map", metavar="MAP.toml", help="with --signals: which column feeds which DBC signal, "
                                                          "in which unit, and the stand-in derivations")
    parser.add_argument("--truth-column", metavar="NAME", help="with --signals: the table's true sideslip column; "
                                                               "compute the real-data metrics")
    parser.add_argument("--truth-unit", choices=("rad", "deg"), default="rad",
                        help="unit of --truth-column (default rad)")
    parser.add_argument("--config", metavar="FILE", help="estimator TOML config (default: built-in defaults)")
    parser.add_argument("--mode", choices=("paper", "coupled", "robust"), help="override [estimator] mode")
    parser.add_argument("--output", metavar="OUT.log", required=True, help="where to write the EST_* frames")
    parser.add_argument("--truth", metavar="TRUTH.csv", help="firmware_sim truth CSV: compute the metrics")
    parser.add_argument("--report", metavar="R.json", help="write the report (and metrics) as JSON")
    parser.add_argument("--plot", metavar="P.png", help="write a PNG of the estimates (against truth if given)")
    parser.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None,
                        help="progress display (default: only for long inputs)")
    parser.set_defaults(func=run, parser=parser)


def load_config(path: str | None, mode: str | None):
    """The config from FILE (or the defaults), with the mode overridden if given."""
    from estimator import config

    cfg = config.load(path) if path else config.default()
    return cfg.with_mode(mode) if mode else cfg


def _check_usage(args: argparse.Namespace) -> None:
    parser = args.parser
    if (args.input is None) == (args.signals is None):
        parser.error("give exactly one of INPUT (a CAN log) or --signals TABLE")
    if args.signals is not None:
        if args.map is None:
            parser.error("--signals needs --map MAP.toml")
        if args.truth is not None:
            parser.error("--truth is for CAN logs (a firmware_sim truth CSV); with --signals use --truth-column")
    else:
        for flag, value in (("--map", args.map), ("--truth-column", args.truth_column)):
            if value is not None:
                parser.error(f"{flag} needs --signals")


def run(args: argparse.Namespace) -> int:
    from estimator.errors import OutputError, SignalTableError
    from estimator.metrics import TruthError

    _check_usage(args)
    cfg = load_config(args.config, args.mode)
    try:
        return _run(args, cfg)
    except (SignalTableError, TruthError, OutputError) as exc:  # bad usage: one line, exit 2
        print(f"estimator: error: {exc}", file=sys.stderr)
        return 2


def _run(args: argparse.Namespace, cfg) -> int:
    from estimator import metrics
    from estimator.replay import replay, replay_signals

    if args.signals is not None:
        result = replay_signals(args.signals, args.map, cfg, output=args.output, truth_column=args.truth_column,
                                truth_unit=args.truth_unit, report=args.report, plot=args.plot)
        if result.report.get("real_data"):
            metrics.print_real_data_table(result.report["real_data"],
                                          title=f"{args.signals} vs column {args.truth_column} "
                                                f"(mode {cfg.estimator.mode})")
        print(result.summary())
        return 0
    result = replay(args.input, cfg, output=args.output, truth=args.truth, report=args.report, plot=args.plot,
                    progress=args.progress)
    if result.report and result.report.get("metrics"):
        metrics.print_table(result.report["metrics"], title=f"{args.input} vs {args.truth} (mode {cfg.estimator.mode})")
    print(result.summary())
    return 0
