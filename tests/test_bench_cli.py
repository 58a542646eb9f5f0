"""`estimator bench` derives its ratios from figures of the same run and checks them against the goals."""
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
