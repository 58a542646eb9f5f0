"""The `vcan` harness: a real Linux vcan0, natively, else inside one virtme-ng VM, else a skip with the reason.

- Natively (root, a kernel with CAN and the vcan module, e.g. the VM's guest): vcan0 is created with `ip link`
  and the `vcan` tests run here.
- Else, if virtme-ng (`vng`), qemu and a Debian kernel (/boot/vmlinuz-*-amd64) exist: the one test in
  test_vm.py boots one VM, runs `pytest -m vcan tests/vcan` inside it and reports its result; the host copies of
  the vcan tests skip ("ran inside the VM").
- Else every vcan test skips naming what is missing; REQUIRE_VCAN=1 (set by .ci/run) turns that into a failure.

Tests marked `realtime` judge timing (output rate, learning speed); they skip inside an emulated (TCG) VM, where
the daemon cannot hold real time.
"""
from __future__ import annotations

import functools
import os

import pytest

import vmkit


def pytest_configure(config):
    config.addinivalue_line("markers", "realtime: a timing check; skipped inside an emulated (TCG) VM")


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
    if item.get_closest_marker("realtime") is not None and os.environ.get(vmkit.EMULATED_ENV):
        pytest.skip("realtime check: the daemon cannot hold real time inside an emulated (TCG) VM")


def pytest_terminal_summary(terminalreporter):
    if vmkit.VM_SUMMARY:
        terminalreporter.write_sep("-", "vcan tests inside the VM")
        for line in vmkit.VM_SUMMARY:
            terminalreporter.write_line(line)
