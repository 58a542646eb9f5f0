"""The systemd unit, drop-in and network file: systemd-analyze accepts them, and they say what the spec asks."""
from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from estimator import config

ROOT = Path(__file__).resolve().parent.parent
SYSTEMD = ROOT / "systemd"
SHIPPED_BINARY = "/usr/local/bin/estimator"
ANALYZE = shutil.which("systemd-analyze")
needs_analyze = pytest.mark.skipif(ANALYZE is None, reason="systemd-analyze is not installed (apt package: systemd)")


def _directives(path: Path) -> dict[str, list[str]]:
    """key -> every value it is given (units may repeat a key)."""
    found: dict[str, list[str]] = {}
    for line in path.read_text().splitlines():
        line = line.strip()
        if line and not line.startswith(("#", ";", "[")):
            key, _, value = line.partition("=")
            found.setdefault(key.strip(), []).append(value.strip())
    return found


def _installed_binary() -> str:
    binary = Path(sys.executable).parent / "estimator"
    assert binary.exists(), f"{binary} missing: run `pip install -e .`"
    return str(binary)


def _verify(unit_text: str, tmp_path: Path) -> subprocess.CompletedProcess:
    unit = tmp_path / "estimator.service"
    unit.write_text(unit_text)
    env = dict(os.environ, SYSTEMD_LOG_LEVEL="notice")
    return subprocess.run([ANALYZE, "verify", str(unit)], capture_output=True, text=True, timeout=120, env=env,
                          cwd=tmp_path)


@needs_analyze
def test_systemd_analyze_verify_accepts_the_unit(tmp_path):
    text = (SYSTEMD / "estimator.service").read_text()
    assert SHIPPED_BINARY in text
    result = _verify(text.replace(SHIPPED_BINARY, _installed_binary()), tmp_path)
    assert result.returncode == 0, result.stderr
    assert "estimator.service" not in result.stderr, result.stderr  # no warning about our file at all


@needs_analyze
def test_systemd_analyze_verify_accepts_the_unit_with_the_realtime_drop_in(tmp_path):
    text = (SYSTEMD / "estimator.service").read_text().replace(SHIPPED_BINARY, _installed_binary())
    result = _verify(text + "\n" + (SYSTEMD / "realtime.conf").read_text(), tmp_path)
    assert result.returncode == 0, result.stderr
    assert "estimator.service" not in result.stderr, result.stderr


@needs_analyze
def test_systemd_analyze_verify_rejects_a_missing_binary(tmp_path):
    """The check can fail: the shipped path does not exist in the test environment."""
    text = (SYSTEMD / "estimator.service").read_text().replace(SHIPPED_BINARY, "/nonexistent/estimator")
    assert _verify(text, tmp_path).returncode != 0


def test_unit_has_the_service_contract():
    d = _directives(SYSTEMD / "estimator.service")
    assert d["Type"] == ["notify"]
    assert re.fullmatch(r"\d+s", d["WatchdogSec"][0])
    assert d["Restart"] == ["on-failure"]
    assert d["BindsTo"] == ["sys-subsystem-net-devices-can0.device"]
    assert d["After"] == ["sys-subsystem-net-devices-can0.device"]
    assert d["DynamicUser"] == ["yes"]
    assert d["StateDirectory"] == ["estimator"]
    assert set(d["RestrictAddressFamilies"][0].split()) == {"AF_CAN", "AF_UNIX", "AF_NETLINK"}
    assert d["ProtectSystem"] == ["strict"]
    assert d["NoNewPrivileges"] == ["yes"]
    assert "PrivateNetwork" not in d
    assert "--config /etc/estimator/estimator.toml" in d["ExecStart"][0]


def test_realtime_drop_in_only_touches_scheduling():
    d = _directives(SYSTEMD / "realtime.conf")
    assert d["CPUSchedulingPolicy"] == ["fifo"]
    assert 1 <= int(d["CPUSchedulingPriority"][0]) <= 99


def test_network_file_sets_the_configured_bitrate():
    d = _directives(SYSTEMD / "80-can0.network")
    assert d["Name"] == ["can0"]
    bitrate = d["BitRate"][0]
    value = int(bitrate[:-1]) * 1000 if bitrate.endswith("K") else int(bitrate)
    assert value == config.default().can.bitrate


def test_example_config_is_the_shipped_one_and_equals_the_defaults():
    link = SYSTEMD / "estimator.toml"
    assert link.is_symlink() and os.readlink(link) == "../estimator/data/estimator.toml"
    assert config.load(link) == config.default()
