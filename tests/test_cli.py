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


@pytest.mark.parametrize("command", ["demo"])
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
