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
