"""``estimator fleet``: many drive logs through the replay path on Dask; one Parquet table per log, one summary.

Each log runs through the same code as ``estimator replay`` (``Estimator.run_log``) in a Dask worker: on an
embedded LocalCluster (``--workers N``, default one per core) or on a running Dask scheduler (``--scheduler``).
A log that cannot be used becomes one failed row with its error; the run goes on and exits 1 at the end.
A rerun skips the logs whose table is complete (``--force`` redoes them). Needs the ``fleet`` extra.
"""
from __future__ import annotations

import argparse
import sys


def add_subparser(sub: argparse._SubParsersAction, name: str) -> None:
    parser = sub.add_parser(
        name, help="replay many logs on Dask (local or a cluster): a Parquet table per log, a fleet summary",
        description=__doc__.splitlines()[0] + " Logs: files of any python-can format, or folders (searched for "
                    ".log .candump .asc .blf .mf4 .trc .csv, optionally .gz; truth files are not logs).")
    parser.add_argument("inputs", nargs="+", metavar="LOG_OR_DIR", help="logs, or folders of logs")
    parser.add_argument("--out", metavar="DIR", required=True,
                        help="output folder: logs/*.parquet, summary.parquet, summary.md, trends/*.png")
    which = parser.add_mutually_exclusive_group()
    which.add_argument("--config", metavar="FILE", help="estimator TOML config for every log (default: built-in)")
    which.add_argument("--vehicles", metavar="MAP.toml",
                       help="[vehicles.NAME] tables with match = [globs on folder or file names] and config = "
                            "FILE: a vehicle and its config per log (first match wins)")
    parser.add_argument("--signals-map", metavar="MAP.toml",
                        help="the inputs are signal tables (.csv, .csv.gz, .parquet) with this map, as "
                             "estimator replay --signals TABLE --map MAP.toml")
    parser.add_argument("--mode", choices=("paper", "coupled", "robust"), help="override [estimator] mode")
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--workers", type=int, metavar="N",
                       help="workers of the embedded LocalCluster (default: one per core)")
    where.add_argument("--scheduler", metavar="tcp://HOST:8786", help="use this running Dask scheduler instead")
    parser.add_argument("--truth-suffix", default=".truth.csv", metavar="SUFFIX",
                        help="truth file beside a log: x.log -> x SUFFIX (default .truth.csv; '' for none)")
    parser.add_argument("--every", type=int, default=1, metavar="K",
                        help="keep every K-th cycle in the per-log tables (default 1: all)")
    parser.add_argument("--force", action="store_true", help="redo logs whose table is already complete")
    parser.add_argument("--no-plots", action="store_true", help="skip the per-vehicle trend plots")
    parser.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None,
                        help="progress bar (default: on a terminal)")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from estimator.errors import ConfigError, EstimatorError

    try:
        import distributed  # noqa: F401
        import pyarrow  # noqa: F401
    except ImportError as exc:
        raise EstimatorError(f"estimator fleet needs the fleet extra (pip install 'ev-state-estimator[fleet]'): "
                             f"{exc}") from exc
    import logging

    from estimator import fleet
    from estimator.commands.replay import load_config

    if not logging.getLogger().isEnabledFor(logging.DEBUG):  # Dask's start/stop chatter only with -v
        fleet.quiet_dask()

    if args.workers is not None and args.workers < 1:
        raise ConfigError("--workers must be >= 1")
    if args.signals_map:  # a bad map would fail every table alike, one row each: say it once, before any worker
        from estimator.errors import SignalTableError
        from estimator.signals import load_map

        try:
            load_map(args.signals_map)
        except SignalTableError as exc:
            print(f"estimator: error: {exc}", file=sys.stderr)
            return 2
    vehicles = fleet.load_vehicle_map(args.vehicles, args.mode) if args.vehicles else None
    cfg = None if vehicles else load_config(args.config, args.mode)
    progress = sys.stderr.isatty() if args.progress is None else args.progress
    result = fleet.run_fleet(args.inputs, args.out, config=cfg, vehicles=vehicles, workers=args.workers,
                             scheduler=args.scheduler, force=args.force, signals_map=args.signals_map,
                             every=args.every,
                             truth_suffix=args.truth_suffix or None, progress=progress, plots=not args.no_plots)
    ok = len(result.rows) - len(result.failed)
    cycles = sum(int(r.get("cycles") or 0) for r in result.rows if r["status"] == "ok" and not r.get("skipped"))
    print(f"{len(result.rows)} logs: {ok} ok, {len(result.failed)} failed, {result.skipped} complete from before; "
          f"{result.ran} run in {result.wall_s:.1f} s ({cycles:,} cycles); summary {result.paths['summary_md']}")
    for row in result.failed:
        print(f"failed: {row['log']}: {row['error']}", file=sys.stderr)
    return 1 if result.failed else 0
