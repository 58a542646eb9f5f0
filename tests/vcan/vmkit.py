"""Where a real vcan0 comes from: natively (root + vcan module) or one virtme-ng VM (see conftest.py)."""
from __future__ import annotations

import glob
import os
import shutil
import socket
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

CHANNEL = "vcan0"
GUEST_ENV = "ESTIMATOR_VCAN_GUEST"  # set inside the VM by the runner: vcan0 exists, never boot another VM
EMULATED_ENV = "ESTIMATOR_VCAN_EMULATED"  # set inside a TCG VM: `realtime` checks hold 50 Hz (vcankit.RATE_HZ)
RUNNER_NAME = "test_vcan_tests_inside_one_vm"
RUNNER_NODEID = f"tests/vcan/test_vm.py::{RUNNER_NAME}"
ROOT = Path(__file__).resolve().parents[2]
VM_SUMMARY: list[str] = []  # filled by the VM runner, printed in the terminal summary


def required() -> bool:
    return os.environ.get("REQUIRE_VCAN", "") not in ("", "0")


@dataclass(frozen=True)
class Access:
    mode: str  # "native" (vcan0 is up here), "vm" (boot one VM) or "missing"
    reason: str = ""
    vng: str = ""
    kernel: str = ""


def _run(*command: str) -> subprocess.CompletedProcess:
    return subprocess.run(command, capture_output=True, text=True, timeout=60)


def _native_reason() -> str:
    """'' if vcan0 is up here (created if needed), else why not."""
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except (OSError, AttributeError) as exc:
        return f"this kernel has no SocketCAN (socket(AF_CAN) failed: {exc})"
    if os.geteuid() != 0:
        return f"not root (the tests set {CHANNEL} down and up, delete and re-create it)"
    if shutil.which("ip") is None:
        return "no `ip` (iproute2)"
    if _run("ip", "link", "show", CHANNEL).returncode != 0:
        _run("modprobe", "vcan")
        created = _run("ip", "link", "add", "dev", CHANNEL, "type", "vcan")
        if created.returncode != 0:
            return f"`ip link add dev {CHANNEL} type vcan` failed: {created.stderr.strip()}"
    if _run("ip", "link", "set", "up", CHANNEL).returncode != 0:
        return f"cannot set {CHANNEL} up"
    return ""


def find_vng() -> str | None:
    """`vng` on PATH or beside this Python (the venv's bin)."""
    beside = Path(sys.executable).parent / "vng"
    return shutil.which("vng") or (str(beside) if beside.exists() else None)


def find_kernel() -> str | None:
    kernels = sorted(glob.glob("/boot/vmlinuz-*-amd64"))
    return kernels[-1] if kernels else None


def detect() -> Access:
    native = _native_reason()
    if not native:
        return Access("native")
    if os.environ.get(GUEST_ENV):
        return Access("missing", f"inside the VM, but {native}")
    missing = [what for what, found in (("virtme-ng (vng; pip install virtme-ng)", find_vng()),
                                        ("qemu-system-x86_64 (apt qemu-system-x86)",
                                         shutil.which("qemu-system-x86_64")),
                                        ("a kernel /boot/vmlinuz-*-amd64 (apt linux-image-amd64)", find_kernel()),
                                        ("can-utils (canplayer, candump, cangen)", shutil.which("canplayer")))
               if not found]
    if missing:
        return Access("missing", f"{native}; and no VM either: missing {', '.join(missing)}")
    return Access("vm", native, vng=find_vng(), kernel=find_kernel())
