"""`estimator bench` derives its ratios from figures of the same run and checks them against the goals."""
import pytest

from estimator.commands import bench


def test_ratios_come_from_the_measured_figures():
    figures = {"dd1_step_us": 4.0, "dd1_numpy_step_us": 400.0, "ukf_filterpy_step_us": 100.0,
               "naive_cycle_us": 150.0, "cycle_us": 60.0}
    bench.add_ratios(figures)
    assert figures["dd1_numpy_over_numba"] == 100.0
    assert figures["ukf_filterpy_over_dd1"] == 25.0
    assert figures["naive_over_hot_cycle"] == 2.5


def test_table_flags_missed_goals():
    figures = {"dd1_step_us": 4.0, "ukf_filterpy_step_us": 100.0}
    bench.add_ratios(figures)
    rows = {line.split()[0]: line for line in bench.format_table(figures).splitlines()[1:]}
    assert rows["dd1_step_us"].endswith("yes")
    assert rows["ukf_filterpy_over_dd1"].endswith("NO")  # 25x < 40x


def test_every_suite_module_exists():
    import importlib.util

    for suite in bench.SUITES:
        assert importlib.util.find_spec(f"estimator.benchmarks.{suite}") is not None, suite


def _fake_suite(monkeypatch, name: str, **attributes) -> None:
    import sys
    import types

    module = types.ModuleType(f"estimator.benchmarks.{name}")
    for key, value in attributes.items():
        setattr(module, key, value)
    monkeypatch.setitem(sys.modules, module.__name__, module)
    monkeypatch.setitem(bench.SUITES, name, "a fake suite")


def test_without_filterpy_the_bench_runs_and_names_the_skipped_figures(monkeypatch, capsys):
    """`pip install -e .` without the bench extra: no filterpy; `estimator bench` must not crash (issue 14 item 6)."""
    import sys

    from estimator import config
    from estimator.benchmarks import kernels

    monkeypatch.setitem(sys.modules, "filterpy", None)  # import filterpy -> ImportError, find_spec -> None
    figures: dict = {}
    skipped = kernels.filterpy_figure(figures, config.default_params(), 5)
    assert figures == {} and set(skipped) == {"ukf_filterpy_step_us"} and "[bench]" in skipped["ukf_filterpy_step_us"]

    def run(quick=False):  # the kernel suite's shape, its other figures cut short
        figures = {"dd1_step_us": 3.0}
        return {**figures, "skipped": kernels.filterpy_figure(figures, config.default_params(), 5)}

    _fake_suite(monkeypatch, "fakekernels", run=run)
    _fake_suite(monkeypatch, "fakefleet", NEEDS={"no_such_module_for_the_test": "fleet"},
                FIGURES=("fleet_2w_over_1w",), run=lambda quick=False: pytest.fail("ran without its needs"))
    from estimator import cli

    assert cli.main(["bench", "--only", "fakekernels", "--only", "fakefleet"]) == 0
    out = capsys.readouterr().out
    rows = {line.split()[0]: line for line in out.splitlines()[1:] if not line.startswith("skipped")}
    assert "dd1_step_us" in rows and "ukf_filterpy_step_us" not in rows
    assert ("skipped: ukf_filterpy_over_dd1, ukf_filterpy_step_us: needs filterpy (the bench extra: "
            "pip install -e '.[bench]')") in out
    assert "skipped: fleet_2w_over_1w: needs no_such_module_for_the_test (pip install -e '.[fleet]')" in out

    assert cli.main(["bench", "--only", "fakekernels", "--json"]) == 0
    import json

    report = json.loads(capsys.readouterr().out)
    assert report["dd1_step_us"] == 3.0 and set(report["skipped"]) == {"ukf_filterpy_step_us",
                                                                        "ukf_filterpy_over_dd1"}


def test_floor_differences_come_from_the_measured_figures():
    """Issue 12: the loop figures are reported against floors measured in the same run."""
    figures = {"cycle_us": 208.0, "bus_floor_us": 125.0, "cpu_pct_100hz": 3.5, "cpu_pct_100hz_floor": 2.75,
               "miss_pct_1khz": 1.5, "miss_pct_1khz_floor": 1.25}
    bench.add_ratios(figures)
    assert figures["cycle_overhead_us"] == 83.0
    assert figures["cpu_pct_100hz_excess"] == 0.75
    assert figures["miss_pct_1khz_excess"] == 0.25
    rows = {line.split()[0]: line.split() for line in bench.format_table(figures).splitlines()[1:]}
    assert rows["cycle_overhead_us"][-1] == "NO" and rows["cycle_overhead_us"][-2] == "20"  # goal <= 20 us
    assert rows["cpu_pct_100hz_excess"][2:] == ["pp", "<=", "1", "yes"]
    assert rows["miss_pct_1khz_excess"][2:] == ["pp", "<=", "0.2", "NO"]
    assert rows["bus_floor_us"][2:] == ["us"]  # a floor has no goal of its own


LOOP_FIGURES = ("cycle_us", "bus_floor_us", "cycle_overhead_us", "naive_cycle_us", "naive_over_hot_cycle",
                "cpu_pct_100hz", "cpu_pct_100hz_floor", "cpu_pct_100hz_excess",
                "miss_pct_1khz", "miss_pct_1khz_floor", "miss_pct_1khz_excess")


def test_the_loop_suite_reports_its_floors(monkeypatch, capsys):
    """The real loop suite, cut short (figures of a few cycles: present, finite and consistent, never timed)."""
    import json
    import math

    from estimator import cli
    from estimator.benchmarks import loop

    monkeypatch.setitem(loop.SIZES, True, loop.Sizes(iterations=20, repeats=2, paced_s=0.2))
    assert cli.main(["bench", "--only", "loop", "--quick", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["skipped"] == {}
    assert set(LOOP_FIGURES) <= set(report)
    assert all(math.isfinite(report[name]) for name in LOOP_FIGURES)
    assert report["bus_floor_us"] > 0.0 and report["cycle_us"] > 0.0
    assert report["cycle_overhead_us"] == report["cycle_us"] - report["bus_floor_us"]
    assert report["cpu_pct_100hz_excess"] == report["cpu_pct_100hz"] - report["cpu_pct_100hz_floor"]
    assert report["miss_pct_1khz_excess"] == report["miss_pct_1khz"] - report["miss_pct_1khz_floor"]
    for name in ("miss_pct_1khz", "miss_pct_1khz_floor"):  # missed deadlines per 100 cycles: a late cycle
        assert report[name] >= 0.0  # may miss several, so no upper bound


def test_the_sleep_only_loop_keeps_the_daemons_schedule():
    """The floor loop moves the same frames on the same deadlines: 15 in and 4 out per cycle, misses counted."""
    import time

    from estimator.benchmarks import loop
    from estimator.codec import load_codec

    codec = load_codec()
    floor = loop._Floor(codec, rate_hz=1000.0)
    try:
        floor.feed()
        assert floor.cycle() == loop.FRAMES_PER_CYCLE == 15
        assert floor.drain_car() == loop.FRAMES_OUT == len(codec.output_ids) == 4
        sleeps = []

        def oversleep(delay: float) -> None:  # wakes 2.5 ms late: the next cycle misses at least 2 deadlines
            sleeps.append(delay)
            time.sleep(delay + 2.5e-3)

        floor.set_sleep(oversleep)
        floor.run(max_cycles=5)
        cycles, overruns = floor.counts()
        assert cycles == 5 and all(delay > 0.0 for delay in sleeps)
        assert overruns >= 2 * (len(sleeps) - 1)  # every oversleep but the last is followed by a cycle
    finally:
        floor.close()
