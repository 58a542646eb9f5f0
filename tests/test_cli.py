"""The command surface (issue 14 items 9, 16): light --help and check-config, thin commands, one-line errors."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from estimator import cli

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("numba", "can", "estimator.core", "estimator.codec", "estimator.kernelcache")


def _modules_after(argv: list[str]) -> set[str]:
    code = ("import sys\nfrom estimator import cli\ntry:\n    cli.main(%r)\nexcept SystemExit:\n    pass\n"
            "print(' '.join(sorted(sys.modules)))" % (argv,))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True)
    return set(out.stdout.split())


@pytest.mark.parametrize("argv", [["--help"], ["check-config", "systemd/estimator.toml"], ["-v", "--help"]])
def test_help_and_check_config_import_no_numba_no_python_can(argv):
    loaded = _modules_after(argv)
    assert not [m for m in loaded if m in HEAVY or m.split(".")[0] in ("numba", "can")], argv


def test_stub_summaries_equal_the_modules_own_help():
    full = cli.build_parser([], full=True)
    (action,) = full._subparsers._group_actions
    helps = {choice.dest: choice.help for choice in action._choices_actions}
    assert helps == cli.SUMMARIES


def test_selected_command():
    assert cli.selected_command(["-v", "check-config", "x.toml"]) == "check-config"
    assert cli.selected_command(["--help"]) is None
    assert cli.selected_command(["nosuch"]) is None


def _help(argv: list[str]) -> str:
    out = subprocess.run([sys.executable, "-m", "estimator", *argv, "--help"], capture_output=True, text=True,
                         cwd=ROOT, check=True)
    return out.stdout


@pytest.mark.parametrize("command", ["demo", "paper"])
def test_help_has_no_rst_backticks(command):
    """issue 14 item 16 (bench's help is outside this change)."""
    assert "`" not in _help([command])


def test_choices_are_listed():
    """issue 14 item 16: demo --scenario and run --mode list their choices."""
    from firmware_sim.scenarios import REGISTRY

    demo = " ".join(_help(["demo"]).split())
    assert all(name in demo for name in REGISTRY)
    assert "{paper,coupled,robust}" in _help(["run"])
    with pytest.raises(SystemExit) as info:
        cli.main(["run", "--mode", "magic"])
    assert info.value.code == 2


@pytest.mark.parametrize("argv, message", [
    (["--seeds", "0"], "estimator paper: error: --seeds: expected a whole number >= 1, got 0"),
    (["--seeds", "x"], "estimator paper: error: --seeds: expected a whole number >= 1, got 'x'"),
    (["--out", "/proc/x"], "estimator paper: error: --out /proc/x: cannot write there"),
    (["--docs", "/proc/d.md"], "estimator paper: error: --docs /proc/d.md: cannot write there"),
])
def test_bad_paper_arguments_exit_2_with_one_line(tmp_path, argv, message):
    """issue 14 item 9: --seeds 0 used to exit 1, an unwritable --out or --docs to end in a traceback."""
    result = subprocess.run([sys.executable, "-m", "estimator", "paper", *argv], capture_output=True, text=True,
                            cwd=tmp_path, timeout=600)
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(message), result.stderr


def test_a_fleet_vehicles_map_that_is_not_utf8_exits_2_with_one_line(tmp_path):
    """`estimator fleet --vehicles MAP.toml` used to end in a UnicodeDecodeError traceback on such a file."""
    pytest.importorskip("dask.distributed")
    vehicles = tmp_path / "vehicles.toml"
    text = b'[vehicles.car-017]\nmatch = ["*"]\nconfig = "car.toml"  # \xe9t\xe9\n'
    vehicles.write_bytes(text)
    log = tmp_path / "logs" / "a.log"
    log.parent.mkdir()
    log.write_bytes((ROOT / "tests" / "data" / "lane_change_60.log").read_bytes())
    result = subprocess.run([sys.executable, "-m", "estimator", "fleet", str(log.parent), "--out",
                             str(tmp_path / "out"), "--workers", "1", "--vehicles", str(vehicles)],
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 2 and "Traceback" not in result.stderr, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, lines
    assert lines[0].endswith(f"vehicles.toml: cannot read: not UTF-8 text (byte {text.index(0xE9)})"), lines


def test_a_bad_fleet_signals_map_exits_2_with_one_line_before_any_table(tmp_path):
    """A bad --signals-map used to fail every table alike, one failed row each, exit 1."""
    pytest.importorskip("dask.distributed")
    bad_map = tmp_path / "map.toml"
    bad_map.write_text('[time]\ncolumn = "t_s"\nunit = "s"\n'
                       '[signals]\n"IMU.YAW_RAT" = { column = "r", unit = "rad/s" }\n')
    table = tmp_path / "tables" / "a.csv"
    table.parent.mkdir()
    table.write_text("t_s,r\n0.0,0.0\n0.01,0.0\n")
    out = tmp_path / "out"
    result = subprocess.run([sys.executable, "-m", "estimator", "fleet", str(table.parent), "--signals-map",
                             str(bad_map), "--out", str(out), "--workers", "1"], capture_output=True, text=True,
                            timeout=600)
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, lines
    assert "map.toml: [signals] IMU.YAW_RAT: message IMU has no signal 'YAW_RAT'" in lines[0], lines
    assert not out.exists()


def test_paper_writes_into_the_working_directory_by_default(tmp_path, monkeypatch):
    """issue 14 item 9: the summary defaulted to <package tree>/../docs/paper-results.md (site-packages once
    installed)."""
    from estimator import paper

    calls = []

    def fake_run_paper(**kwargs):
        calls.append(kwargs)
        return {"thresholds": [], "figures": [], "elapsed_s": 0.0, "out": kwargs["out"], "docs": kwargs["docs"]}

    monkeypatch.setattr(paper, "run_paper", fake_run_paper)
    monkeypatch.chdir(tmp_path)
    assert cli.main(["paper", "--seeds", "1"]) == 0
    (call,) = calls
    assert Path(call["out"]) == Path("paper-out") and Path(call["docs"]) == Path("paper-out") / "paper-results.md"
    assert not Path(call["docs"]).is_absolute()
    assert cli.main(["paper", "--seeds", "1", "--docs", ""]) == 0 and calls[-1]["docs"] is None


@pytest.mark.parametrize("name", ["demo", "paper"])
def test_commands_are_thin(name):
    """issue 14 item 9: the library logic lives in estimator.<name>; the command parses and prints."""
    import ast

    source = (ROOT / "estimator" / "commands" / f"{name}.py").read_text()
    functions = [n.name for n in ast.parse(source).body if isinstance(n, (ast.FunctionDef, ast.ClassDef))]
    assert set(functions) <= {"add_subparser", "run", "_seeds"}, functions
    assert len(source.splitlines()) < 80
