"""``estimator check-config FILE``: validate a config file; prints OK, or the one-line error and exits 2."""
from __future__ import annotations

import argparse

from estimator import config as config_module


def add_subparser(sub: argparse._SubParsersAction, name: str) -> None:
    parser = sub.add_parser(name, help="validate a TOML config file",
                            description="Validate a config file: prints OK, or the one-line error and exits 2.")
    parser.add_argument("file", metavar="FILE", help="the TOML config to check")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    config_module.load(args.file)  # a ConfigError becomes one line on stderr and exit code 2 (estimator.cli)
    print("OK")
    return 0
