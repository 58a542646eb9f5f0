"""estimator paper: the seed paper's scenarios through firmware_sim, in the paper, coupled and robust modes.

Writes into the output directory (default paper-out/ in the working directory): results.md (a metrics table
per mode per scenario, worst case over the seeds), results.json, figures analogous to the paper's Figs 7-14
and 23-24, and the short summary paper-results.md (the repository's committed docs/paper-results.md is
regenerated with --docs docs/paper-results.md). The work is done by estimator.paper.
"""
from __future__ import annotations

import argparse
import sys


def _seeds(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {value}")
    return value


def add_subparser(sub: argparse._SubParsersAction, name: str) -> None:
    parser = sub.add_parser(name, help="reproduce the paper's scenarios in all modes; tables, figures, docs",
                            description=__doc__.splitlines()[0],
                            epilog="Exit codes: 0 ok, 1 runtime failure, 2 a bad argument or an unwritable "
                                   "--out or --docs.")
    parser.add_argument("--seeds", default="5", metavar="N",
                        help="sensor-noise seeds per scenario, >= 1 (default 5)")
    parser.add_argument("--out", metavar="DIR", default="paper-out",
                        help="output directory (default paper-out, in the working directory)")
    parser.add_argument("--docs", metavar="FILE", default=None,
                        help="where to write the short summary (default DIR/paper-results.md; '' for none; "
                             "docs/paper-results.md regenerates the repository's)")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from rich.console import Console

    from estimator.errors import OutputError
    from estimator.paper import CASES, MODES, run_paper

    try:
        seeds = _seeds(args.seeds)
    except argparse.ArgumentTypeError as exc:  # one line, not argparse's usage block
        print(f"estimator paper: error: --seeds: {exc}", file=sys.stderr)
        return 2
    docs = Path(args.out) / "paper-results.md" if args.docs is None else (args.docs or None)
    console = Console()
    try:
        result = run_paper(seeds=seeds, out=args.out, docs=docs, console=console)
    except OutputError as exc:  # bad usage: one line, exit 2
        print(f"estimator paper: error: {exc}", file=sys.stderr)
        return 2
    met = sum(1 for r in result["thresholds"] if r[3])
    console.print(f"paper: {len(CASES)} scenarios x {seeds} seeds x {len(MODES)} modes in "
                  f"{result['elapsed_s']:.0f} s; default mode meets {met}/{len(result['thresholds'])} thresholds; "
                  f"wrote {result['out']}/results.md, results.json, {len(result['figures'])} figures"
                  + (f", {result['docs']}" if result["docs"] else ""))
    return 0
