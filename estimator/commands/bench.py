"""``estimator bench``: every speed figure of the project, measured in one run, with the ratios.

Each benchmark module in ``estimator.benchmarks`` returns a dict of figures; this command runs them in
order, derives the ratios and the differences against the floors measured in the same run (issue 12:
``cycle_overhead_us`` = ``cycle_us`` - ``bus_floor_us``; ``*_excess`` = the daemon's figure - the sleep-only
loop's), prints one table (with the goal of each figure) and, with ``--json``, one JSON object. A figure whose
optional dependency is not installed (filterpy: the bench extra; Dask and pyarrow: the fleet extra) is skipped
and named, with what to install, under the table (``"skipped"`` in the JSON).
"""
from __future__ import annotations

import argparse
import importlib
import json
import sys

# module -> what it measures
SUITES = {
    "kernels": "numba kernels: DD1 step, cycle step, batch, compile/cache start-up, numpy and filterpy peers",
    "loop": "daemon cycle on python-can's virtual bus: back-to-back, CPU at 100 Hz, misses at 1 kHz, each against "
            "python-can alone moving the same frames; naive codec",
    "replay": "replay throughput from a pre-parsed log",
    "fleet": "estimator fleet on Dask: 1 and 2 workers, overhead per log against replay, first-log overhead, summary",
}

# figure -> (unit, goal text, check) ; check(figures) -> bool or None when the figure is missing
GOALS = {
    "dd1_step_us": ("us", "<= 5", lambda f: f["dd1_step_us"] <= 5.0),
    "dd1_numpy_over_numba": ("x", ">= 25", lambda f: f["dd1_numpy_over_numba"] >= 25.0),
    "ukf_filterpy_over_dd1": ("x", ">= 40", lambda f: f["ukf_filterpy_over_dd1"] >= 40.0),
    "batch_1h_s": ("s", "<= 2.5", lambda f: f["batch_1h_s"] <= 2.5),
    "cached_first_call_s": ("s", "<= 0.5", lambda f: f["cached_first_call_s"] <= 0.5),
    "cycle_us": ("us", "<= 70", lambda f: f["cycle_us"] <= 70.0),
    "cycle_overhead_us": ("us", "<= 20", lambda f: f["cycle_overhead_us"] <= 20.0),
    "naive_over_hot_cycle": ("x", ">= 2", lambda f: f["naive_over_hot_cycle"] >= 2.0),
    "cpu_pct_100hz": ("%", "<= 4", lambda f: f["cpu_pct_100hz"] <= 4.0),
    "miss_pct_1khz": ("%", "<= 0.5", lambda f: f["miss_pct_1khz"] <= 0.5),
    "cpu_pct_100hz_excess": ("pp", "<= 1", lambda f: f["cpu_pct_100hz_excess"] <= 1.0),
    "miss_pct_1khz_excess": ("pp", "<= 0.2", lambda f: f["miss_pct_1khz_excess"] <= 0.2),
    "replay_cycles_per_s": ("1/s", ">= 35000", lambda f: f["replay_cycles_per_s"] >= 35000.0),
    "fleet_2w_over_1w": ("x", ">= 1.7", lambda f: f["fleet_2w_over_1w"] >= 1.7),
    "fleet_overhead_pct": ("%", "<= 10", lambda f: f["fleet_overhead_pct"] <= 10.0),
    "cycle_step_us": ("us", "", None),
    "cycle_step_robust_us": ("us", "", None),
    "dd1_numpy_step_us": ("us", "", None),
    "ukf_filterpy_step_us": ("us", "", None),
    "cold_compile_s": ("s", "", None),
    "naive_cycle_us": ("us", "", None),
    "bus_floor_us": ("us", "", None),
    "cpu_pct_100hz_floor": ("%", "", None),
    "miss_pct_1khz_floor": ("%", "", None),
}


def add_subparser(sub: argparse._SubParsersAction, name: str) -> None:
    parser = sub.add_parser(name, help="measure the speed figures (medians) and print them with their goals",
                            description=__doc__.splitlines()[0].replace("``", ""))
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    parser.add_argument("--quick", action="store_true", help="fewer repetitions (a smoke run, noisier figures)")
    parser.add_argument("--only", choices=sorted(SUITES), action="append",
                        help="run only this suite (repeatable)")
    parser.set_defaults(func=run)


# ratio -> (slow, fast): derived from two figures of the same run
RATIO_INPUTS = {"dd1_numpy_over_numba": ("dd1_numpy_step_us", "dd1_step_us"),
                "ukf_filterpy_over_dd1": ("ukf_filterpy_step_us", "dd1_step_us"),
                "naive_over_hot_cycle": ("naive_cycle_us", "cycle_us")}
# difference -> (figure, its floor): what the project adds to python-can and the machine, both from this run
DIFFERENCE_INPUTS = {"cycle_overhead_us": ("cycle_us", "bus_floor_us"),
                     "cpu_pct_100hz_excess": ("cpu_pct_100hz", "cpu_pct_100hz_floor"),
                     "miss_pct_1khz_excess": ("miss_pct_1khz", "miss_pct_1khz_floor")}


def add_ratios(figures: dict[str, float]) -> None:
    """Derived ratios and differences, computed from figures measured in this same run."""
    for ratio, (slow, fast) in RATIO_INPUTS.items():
        if slow in figures and fast in figures and figures[fast] > 0:
            figures[ratio] = figures[slow] / figures[fast]
    for difference, (figure, floor) in DIFFERENCE_INPUTS.items():
        if figure in figures and floor in figures:
            figures[difference] = figures[figure] - figures[floor]


def measure(suites: list[str], quick: bool, skipped: dict[str, str] | None = None) -> dict[str, float]:
    """Run the suites; figures that could not be measured go into ``skipped`` (figure -> why, what to install)."""
    from estimator.benchmarks import missing

    skipped = {} if skipped is None else skipped
    figures: dict[str, float] = {}
    for suite in suites:
        module = importlib.import_module(f"estimator.benchmarks.{suite}")
        needs = getattr(module, "NEEDS", {})
        absent = missing(*needs)
        if absent:
            extras = sorted({needs[name] for name in absent})
            reason = (f"needs {', '.join(absent)} (pip install -e '.[{','.join(extras)}]')")
            skipped.update({figure: reason for figure in getattr(module, "FIGURES", (f"{suite} suite",))})
            continue
        result = module.run(quick=quick)
        skipped.update(result.pop("skipped", {}))
        figures.update(result)
    add_ratios(figures)
    for derived, inputs in {**RATIO_INPUTS, **DIFFERENCE_INPUTS}.items():
        for name in inputs:
            if derived not in figures and name in skipped:
                skipped[derived] = skipped[name]
    return figures


def format_skipped(skipped: dict[str, str]) -> str:
    """One line per reason: the figures it skipped."""
    by_reason: dict[str, list[str]] = {}
    for figure, reason in skipped.items():
        by_reason.setdefault(reason, []).append(figure)
    return "\n".join(f"skipped: {', '.join(sorted(names))}: {reason}" for reason, names in by_reason.items())


def format_table(figures: dict[str, float]) -> str:
    lines = [f"{'figure':28} {'value':>12}  {'unit':4} {'goal':>9}  met"]
    for key in sorted(figures):
        value = figures[key]
        unit, goal, check = GOALS.get(key, ("", "", None))
        met = "" if check is None else ("yes" if check(figures) else "NO")
        lines.append(f"{key:28} {value:12.4g}  {unit:4} {goal:>9}  {met}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    suites = args.only or list(SUITES)
    skipped: dict[str, str] = {}
    figures = measure(suites, args.quick, skipped)
    if args.json:
        json.dump({**figures, "skipped": skipped}, sys.stdout, indent=2, sort_keys=True)
        sys.stdout.write("\n")
    else:
        print(format_table(figures))
        if skipped:
            print(format_skipped(skipped))
    return 0
