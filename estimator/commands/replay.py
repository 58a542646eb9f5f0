"""``estimator replay``: a drive log through the daemon's step code, EST_* frames out, metrics against truth."""
from __future__ import annotations

import argparse


def add_subparser(sub: argparse._SubParsersAction, name: str) -> None:
    parser = sub.add_parser(
        name, help="replay a CAN log through the estimator (as fast as possible, on the log's clock)",
        description="Replay INPUT (candump -L .log, or any python-can format: .asc .blf .mf4 .trc .csv, "
                    "optionally .gz) through the estimator's cycle step at the configured rate, write the "
                    "EST_* frames as a candump -L log, and with --truth compare against firmware_sim truth.")
    parser.add_argument("input", metavar="INPUT", help="the input CAN log")
    parser.add_argument("--config", metavar="FILE", help="estimator TOML config (default: built-in defaults)")
    parser.add_argument("--mode", choices=("paper", "coupled", "robust"), help="override [estimator] mode")
    parser.add_argument("--output", metavar="OUT.log", required=True, help="where to write the EST_* frames")
    parser.add_argument("--truth", metavar="TRUTH.csv", help="firmware_sim truth CSV: compute the metrics")
    parser.add_argument("--report", metavar="R.json", help="write the report (and metrics) as JSON")
    parser.add_argument("--plot", metavar="P.png", help="write a PNG of the estimates (against truth if given)")
    parser.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None,
                        help="progress display (default: only for long inputs)")
    parser.set_defaults(func=run)


def load_config(path: str | None, mode: str | None):
    """The config from FILE (or the defaults), with the mode overridden if given."""
    from estimator import config

    cfg = config.load(path) if path else config.default()
    return cfg.with_mode(mode) if mode else cfg


def run(args: argparse.Namespace) -> int:
    from estimator import metrics
    from estimator.replay import replay

    cfg = load_config(args.config, args.mode)
    result = replay(args.input, cfg, output=args.output, truth=args.truth, report=args.report, plot=args.plot,
                    progress=args.progress)
    if result.report and result.report.get("metrics"):
        metrics.print_table(result.report["metrics"], title=f"{args.input} vs {args.truth} (mode {cfg.estimator.mode})")
    print(result.summary())
    return 0
