"""Cornering-stiffness and sideslip estimator for four-in-wheel-motor EVs: daemon, replay, demo, paper, bench.

A thin dispatcher over the ``estimator.commands.<name>`` modules.

Exit codes: 0 ok, 1 runtime failure, 2 bad usage or configuration.
"""
from __future__ import annotations

import argparse
import importlib
import logging
import sys

from estimator.errors import ConfigError, EstimatorError

# subcommand -> module in estimator.commands. Only the module of the subcommand named on the command line is
# imported (some import python-can, numba and the jitted core, which hashes the kernel sources): the others get
# a stub parser carrying their one-line help, so `estimator --help` and `check-config` stay light.
COMMANDS = {
    "run": "run",
    "check-config": "check_config",
    "replay": "replay",
    "demo": "demo",
    "paper": "paper",
    "bench": "bench",
    "fleet": "fleet",
}
# the one-line help of each subcommand as `estimator --help` lists it (tests/test_cli.py checks it equals the
# help= the module's add_subparser gives)
SUMMARIES = {
    "run": "run the estimator daemon on a CAN interface",
    "check-config": "validate a TOML config file",
    "replay": "replay a CAN log (or a table of signals) through the estimator (as fast as possible, on the "
              "input's clock)",
    "demo": "simulated car + estimator daemon in one process, live view, metrics",
    "paper": "reproduce the paper's scenarios in all modes; tables, figures, docs",
    "bench": "measure the speed figures (medians) and print them with their goals",
    "fleet": "replay many logs on Dask (local or a cluster): a Parquet table per log, a fleet summary",
}


def selected_command(argv: list[str]) -> str | None:
    """The subcommand named on the command line: the first argument that is not an option (the top-level
    options take no value)."""
    for arg in argv:
        if arg == "--":
            continue
        if not arg.startswith("-"):
            return arg if arg in COMMANDS else None
    return None


def build_parser(argv: list[str] | None = None, full: bool = False) -> argparse.ArgumentParser:
    """The parser; only the subcommand named in ``argv`` (every one if ``full``) gets its real sub-parser."""
    chosen = selected_command(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(prog="estimator", description=__doc__.splitlines()[0])
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, module in COMMANDS.items():
        if full or name == chosen:
            importlib.import_module(f"estimator.commands.{module}").add_subparser(sub, name)
        else:
            sub.add_parser(name, help=SUMMARIES[name])
    return parser


def setup_logging(verbose: bool) -> None:
    """journald-friendly: no timestamps (journald adds them), level and logger name first."""
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO, stream=sys.stderr,
                        format="%(levelname)s %(name)s: %(message)s")
    logging.getLogger("numexpr").setLevel(logging.WARNING)  # "NumExpr defaulting to N threads" (via pandas)


def main(argv: list[str] | None = None) -> int:
    args = build_parser(argv).parse_args(argv)
    setup_logging(args.verbose)
    try:
        return int(args.func(args) or 0)
    except ConfigError as exc:
        print(f"estimator: config error: {exc}", file=sys.stderr)
        return 2
    except EstimatorError as exc:
        print(f"estimator: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
