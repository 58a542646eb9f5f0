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

# subcommand -> module in estimator.commands (imported lazily, so `estimator --help` stays fast)
COMMANDS = {
    "run": "run",
    "check-config": "check_config",
    "replay": "replay",
    "demo": "demo",
    "paper": "paper",
    "bench": "bench",
    "fleet": "fleet",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="estimator", description=__doc__.splitlines()[0])
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, module in COMMANDS.items():
        importlib.import_module(f"estimator.commands.{module}").add_subparser(sub, name)
    return parser


def setup_logging(verbose: bool) -> None:
    """journald-friendly: no timestamps (journald adds them), level and logger name first."""
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO, stream=sys.stderr,
                        format="%(levelname)s %(name)s: %(message)s")


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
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
