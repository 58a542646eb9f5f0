"""Boot ONE virtme-ng VM with a real vcan0 and run every `vcan` test inside it (see conftest.py)."""
from __future__ import annotations

import fcntl
import os
import shlex
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

import vmkit

VM_TIMEOUT_S = 3600  # boot ~30 s + the vcan tests under TCG emulation (~10x slower than the host, ~30x loaded)
VM_LOCK = Path("/tmp/estimator-vcan-vm.lock")  # one VM at a time on this machine
# compiles (into NUMBA_CACHE_DIR) what the guest's daemons load: the cycle kernels and the native link's parser
WARM_UP = ("from estimator import config; from estimator.bus import RxBatch; from estimator.core import Estimator; "
           "Estimator(config.default()).run_cycle(0.0); RxBatch()")
# the guest's clock: TCG's vCPUs fail the kernel's TSC sync check, so it falls back to the HPET, an emulated MMIO
# device (~12 us per time.monotonic(), and a read per skb timestamp in the kernel); the TSC is read in the vDSO
# (~1 us). tests/vcan/profile_cycle.py --rate 50 in the guest, host load ~6-7: hpet 48.0 Hz, 9.0 ms CPU per
# cycle (send 3.3 ms, drain 2.9 ms), 10 overruns in 250 cycles; tsc 50.0 Hz, 6.8 ms (send 1.8, drain 2.2), 0
CLOCK_ARGS = "clocksource=tsc tsc=reliable"
# the emulator is the guest daemon's CPU: on a shared host (other jobs at load ~6 on 2 cores) its vCPU threads got
# a share of the host like any other process and the daemon fell behind however it ran inside (39.7 Hz of 50 in the
# replay at load ~6, tsc); so qemu runs at a higher priority on the host (as systemd/realtime.conf gives the daemon
# its CPU), where this process may raise it (root), else at the default
VM_NICE = -10
CLOCKSOURCE = Path("/sys/devices/system/clocksource/clocksource0/current_clocksource")


def _raise_priority() -> None:
    """In the VM's process (vng, then qemu): nice VM_NICE where allowed."""
    try:
        os.setpriority(os.PRIO_PROCESS, 0, VM_NICE)
    except OSError:
        pass


@pytest.mark.vcan
def test_vcan_tests_inside_one_vm(vcan_access, tmp_path):
    if vcan_access.mode == "native":
        pytest.skip(f"{vmkit.CHANNEL} is available here: the vcan tests run directly, no VM")
    if vcan_access.mode == "missing":
        if vmkit.required():
            pytest.fail(f"REQUIRE_VCAN=1 but no vcan0 and no VM: {vcan_access.reason}")
        pytest.skip(f"no vcan0 and no VM: {vcan_access.reason}")

    # numba's cache, compiled for a generic CPU, is reused by the guest (its emulated CPU differs from ours)
    env = {**os.environ, "NUMBA_CPU_NAME": "generic"}
    subprocess.run([sys.executable, "-c", WARM_UP], cwd=vmkit.ROOT, env=env, check=True, timeout=900)

    junit = tmp_path / "junit.xml"
    guest_env = {vmkit.GUEST_ENV: "1", vmkit.EMULATED_ENV: "1", "NUMBA_CPU_NAME": "generic", "REQUIRE_VCAN": "1",
                 "PYTHONUNBUFFERED": "1", "HOME": str(tmp_path)}
    if os.environ.get("PYTHONPATH"):
        guest_env["PYTHONPATH"] = os.environ["PYTHONPATH"]
    shared = ["--rwdir", str(vmkit.ROOT), "--rwdir", str(tmp_path)]
    if os.environ.get("NUMBA_CACHE_DIR"):  # the cache the warm-up just filled, writable in the guest too
        guest_env["NUMBA_CACHE_DIR"] = os.environ["NUMBA_CACHE_DIR"]
        Path(guest_env["NUMBA_CACHE_DIR"]).mkdir(parents=True, exist_ok=True)
        shared += ["--rwdir", guest_env["NUMBA_CACHE_DIR"]]
    inner = " && ".join([
        f"cat {CLOCKSOURCE} > {tmp_path / 'clocksource'}",
        "modprobe vcan",
        f"ip link add dev {vmkit.CHANNEL} type vcan",
        f"ip link set up {vmkit.CHANNEL}",
        f"cd {shlex.quote(str(vmkit.ROOT))}",
        "env " + " ".join(f"{k}={shlex.quote(v)}" for k, v in guest_env.items()) + " "
        + shlex.join([sys.executable, "-m", "pytest", "-m", "vcan", "tests/vcan", "-p", "no:cacheprovider",
                      "-q", "-ra", f"--basetemp={tmp_path / 'guest'}", f"--junitxml={junit}",
                      "-o", "junit_family=xunit1"]),  # xunit1 keeps per-test <property> (record_property)
    ])
    vng_dir = str(Path(vcan_access.vng).parent)  # vng runs virtme-run from PATH
    command = [vcan_access.vng, "--disable-kvm", "--run", vcan_access.kernel, "--memory", "2G", "--cpus", "2",
               "--append", CLOCK_ARGS, *shared, "--exec", inner]
    VM_LOCK.touch(exist_ok=True)
    with VM_LOCK.open() as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        start = time.monotonic()
        vm = subprocess.run(command, cwd=vmkit.ROOT, capture_output=True, text=True, timeout=VM_TIMEOUT_S,
                            preexec_fn=_raise_priority,
                            env={**env, "PATH": vng_dir + os.pathsep + os.environ.get("PATH", "")})
        wall = time.monotonic() - start
    output = (vm.stdout + vm.stderr)[-6000:]
    assert junit.exists(), f"the guest pytest wrote no JUnit XML (VM exit {vm.returncode}, {wall:.0f} s):\n{output}"
    counts, passed, failed = _summarise(junit, tmp_path, wall, vm.returncode)
    assert vm.returncode == 0 and not failed, f"inside the VM: {counts}, failed {failed}:\n{output}"
    assert passed >= 1, f"inside the VM nothing passed: {counts}\n{output}"


def _summarise(junit: Path, tmp_path: Path, wall: float, returncode: int) -> tuple[dict, int, list]:
    """The guest's JUnit XML as (counts, passed, failed names), and its lines in vmkit.VM_SUMMARY (the wall time,
    the guest clocksource, every skip and every recorded property)."""
    suite = ET.parse(junit).getroot()
    suite = suite if suite.tag == "testsuite" else suite.find("testsuite")
    counts = {key: int(suite.get(key, 0)) for key in ("tests", "failures", "errors", "skipped")}
    passed = counts["tests"] - counts["failures"] - counts["errors"] - counts["skipped"]
    failed = [case.get("name") for case in suite.iter("testcase")
              if case.find("failure") is not None or case.find("error") is not None]
    clock = (tmp_path / "clocksource").read_text().strip() if (tmp_path / "clocksource").exists() else "?"
    vmkit.VM_SUMMARY.append(f"VM wall time {wall:.0f} s (boot + guest pytest), exit {returncode}: {passed} passed, "
                            f"{counts['skipped']} skipped, {len(failed)} failed {failed}; guest clocksource {clock}, "
                            f"host load at the end {os.getloadavg()[0]:.1f}")
    vmkit.VM_SUMMARY.extend(f"  skipped in the VM: {case.get('name')}: {case.find('skipped').get('message')}"
                            for case in suite.iter("testcase") if case.find("skipped") is not None)
    vmkit.VM_SUMMARY.extend(f"  {case.get('name')}: {prop.get('name')} = {prop.get('value')}"
                            for case in suite.iter("testcase") for prop in case.iter("property"))
    return counts, passed, failed
