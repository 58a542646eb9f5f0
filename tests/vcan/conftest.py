"""The `vcan` harness: a real Linux vcan0, natively, else inside one virtme-ng VM, else a skip with the reason.

- Natively (root, a kernel with CAN and the vcan module, e.g. the VM's guest): vcan0 is created with `ip link`
  and the `vcan` tests run here.
- Else, if virtme-ng (`vng`), qemu and a Debian kernel (/boot/vmlinuz-*-amd64) exist: the one test in
  test_vm.py boots one VM, runs `pytest -m vcan tests/vcan` inside it and reports its result; the host copies of
  the vcan tests skip ("ran inside the VM").
- Else every vcan test skips naming what is missing; REQUIRE_VCAN=1 (set by .ci/run) turns that into a failure.

Tests marked `realtime` judge timing (output rate, learning speed, the flood) against vcankit.RATE_HZ: 100 Hz
natively, 50 Hz inside the emulated (TCG) VM, where 100 Hz is out of reach (issue 12 item 4); they run in both.
"""
from __future__ import annotations

import functools

import pytest

import vmkit


def pytest_configure(config):
    config.addinivalue_line("markers", "realtime: a timing check against vcankit.RATE_HZ (50 Hz in the TCG VM)")


@functools.cache
def _access() -> vmkit.Access:
    return vmkit.detect()


@pytest.fixture(scope="session")
def vcan_access() -> vmkit.Access:
    return _access()


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_setup(item):
    """Run, skip or (REQUIRE_VCAN=1) fail each vcan test by where vcan0 is, before its fixtures start anything."""
    if item.get_closest_marker("vcan") is None or item.name == vmkit.RUNNER_NAME:
        return
    access = _access()
    if access.mode == "vm":
        pytest.skip(f"ran inside the VM (see {vmkit.RUNNER_NODEID})")
    if access.mode == "missing":
        message = f"no vcan0: {access.reason}"
        if vmkit.required():
            pytest.fail(f"REQUIRE_VCAN=1 but {message}")
        pytest.skip(message)


def pytest_terminal_summary(terminalreporter):
    if vmkit.VM_SUMMARY:
        terminalreporter.write_sep("-", "vcan tests inside the VM")
        for line in vmkit.VM_SUMMARY:
            terminalreporter.write_line(line)
