"""Real processes on vcan0 for the end-to-end tests: the daemon, candump, canplayer, cangen, a notify socket."""
from __future__ import annotations

import itertools
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from cantools.autosar.end_to_end import compute_profile2_crc

from estimator import config

from vmkit import CHANNEL, ROOT

OUTPUT_IDS = (0x300, 0x301, 0x302, 0x303)  # EST_STIFFNESS, EST_SIDESLIP, EST_STATUS, EST_DIAG (dbc/estimator.dbc)
STIFFNESS_ID, SIDESLIP_ID, STATUS_ID, DIAG_ID = OUTPUT_IDS
LOG = ROOT / "tests" / "data" / "lane_change_90.log"
TRUTH = ROOT / "tests" / "data" / "lane_change_90.truth.csv"
RATE_HZ = 25.0  # headroom for the emulated VM (a 100 Hz cycle there takes longer than 10 ms)
# import + kernel load of the daemon: ~30 s under TCG emulation, ~6 min when the host is loaded (load 5 on 2 cores)
START_TIMEOUT_S = 900.0
_names = itertools.count()
_LINE = re.compile(r"^\((\d+\.\d+)\)\s+\S+\s+([0-9A-Fa-f]{3})#([0-9A-Fa-f]*)")


@dataclass(frozen=True)
class Frame:
    t: float  # [s] candump timestamp (wall clock)
    frame_id: int
    data: bytes


def read_capture(path: Path) -> list[Frame]:
    """Classic standard-ID frames of a candump -L file."""
    frames = []
    for line in path.read_text().splitlines():
        match = _LINE.match(line)
        if match:
            frames.append(Frame(float(match[1]), int(match[2], 16), bytes.fromhex(match[3])))
    return frames


def capture_drops(path: Path) -> list[str]:
    """candump's own report of frames its socket lost (then the capture cannot judge the counters)."""
    return [line for line in path.read_text().splitlines() if "DROPCOUNT" in line]


def outputs(frames: list[Frame], frame_id: int | None = None) -> list[Frame]:
    wanted = OUTPUT_IDS if frame_id is None else (frame_id,)
    return [f for f in frames if f.frame_id in wanted]


def e2e_problems(frames: list[Frame]) -> list[str]:
    """Every EST_* frame: AUTOSAR E2E Profile 2 CRC (Data-ID = id & 0xFF) valid, COUNTER +1 mod 16 per ID."""
    problems, last = [], {}
    for f in outputs(frames):
        if len(f.data) != 8 or f.data[0] != compute_profile2_crc(f.data, f.frame_id & 0xFF):
            problems.append(f"bad CRC/DLC {f.frame_id:X}#{f.data.hex()} at {f.t:.3f}")
        counter = f.data[1] & 0x0F
        if f.frame_id in last and counter != (last[f.frame_id] + 1) % 16:
            problems.append(f"{f.frame_id:X} counter {last[f.frame_id]} -> {counter} at {f.t:.3f}")
        last[f.frame_id] = counter
    return problems


def write_config(directory: Path, *, state_file: Path) -> Path:
    path = directory / "estimator.toml"
    path.write_text(config.vehicle_table() + f'[estimator]\nrate_hz = {RATE_HZ}\nstate_file = "{state_file}"\n')
    return path


class NotifyListener:
    """A real AF_UNIX datagram socket (abstract namespace) for the daemon's sd_notify; collects (time, text)."""

    def __init__(self):
        self.address = f"@estimator-vcan-{os.getpid()}-{next(_names)}"
        self._socket = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self._socket.bind("\0" + self.address[1:])
        self._socket.settimeout(0.2)
        self.notes: list[tuple[float, str]] = []  # (time.time() [s], datagram)
        self._closed = threading.Event()
        self._thread = threading.Thread(target=self._listen, daemon=True)
        self._thread.start()

    def _listen(self):
        while not self._closed.is_set():
            try:
                self.notes.append((time.time(), self._socket.recv(4096).decode()))
            except socket.timeout:
                continue
            except OSError:
                return

    def texts(self) -> list[str]:
        return [text for _, text in self.notes]

    def close(self):
        self._closed.set()
        self._thread.join(timeout=5)
        self._socket.close()


class Process:
    """A child process with its output in a file; stop() sends a signal and waits."""

    def __init__(self, command: list[str], output: Path, *, errors: Path | None = None, **kwargs):
        self.command, self.output_path = command, output
        self._output = output.open("w")
        self._errors = errors.open("w") if errors is not None else None
        self.popen = subprocess.Popen(command, stdout=self._output, stderr=self._errors or subprocess.STDOUT,
                                      **kwargs)

    def alive(self) -> bool:
        return self.popen.poll() is None

    def stop(self, signum=signal.SIGTERM, timeout: float = 60.0) -> int:
        if self.alive():
            self.popen.send_signal(signum)
        try:
            code = self.popen.wait(timeout)
        except subprocess.TimeoutExpired:
            self.popen.kill()
            code = self.popen.wait()
        self._output.close()
        if self._errors is not None:
            self._errors.close()
        return code

    def text(self) -> str:
        if not self._output.closed:
            self._output.flush()
        return self.output_path.read_text(errors="replace")


def estimator_command() -> list[str]:
    script = Path(sys.executable).parent / "estimator"  # the installed console script, as systemd runs it
    return [str(script)] if script.exists() else [sys.executable, "-m", "estimator"]


def start_daemon(directory: Path, notify: NotifyListener, config: Path, name: str = "daemon") -> Process:
    env = {**os.environ, "NOTIFY_SOCKET": notify.address, "WATCHDOG_USEC": "2000000"}
    command = estimator_command() + ["run", "--config", str(config), "--interface", "socketcan",
                                     "--channel", CHANNEL]
    return Process(command, directory / f"{name}.out", env=env, cwd=directory)


def wait_for(predicate, timeout: float, what: str, process: Process | None = None) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if process is not None and not process.alive():
            raise AssertionError(f"{what}: the process exited ({process.popen.returncode}):\n{process.text()[-3000:]}")
        if time.monotonic() > deadline:
            detail = f":\n{process.text()[-3000:]}" if process is not None else ""
            raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}{detail}")
        time.sleep(0.05)


def wait_ready(daemon: Process, notify: NotifyListener) -> None:
    wait_for(lambda: any(text.startswith("READY=1") for text in notify.texts()), START_TIMEOUT_S, "READY=1",
             daemon)


def candump(directory: Path, name: str, *extra: str) -> Process:
    """candump -L vcan0 into <name>.log; give it a moment to bind before traffic starts.

    -r: an 8 MB socket buffer, so candump writing to the VM's shared (slow) file system loses no frame;
    -d: a lost frame would show as a DROPCOUNT line (see capture_drops).
    """
    process = Process(["candump", "-L", "-d", "-r", str(8 << 20), *extra, CHANNEL], directory / f"{name}.log",
                      errors=directory / f"{name}.err")
    time.sleep(0.5)
    return process


def canplayer(log: Path = LOG) -> subprocess.CompletedProcess:
    """Replay a recorded log on vcan0 at its own timing (the log's channel is vcan0)."""
    return subprocess.run(["canplayer", "-I", str(log), f"{CHANNEL}={CHANNEL}"], capture_output=True, text=True,
                          timeout=600)


def ip_link(*args: str) -> None:
    subprocess.run(["ip", "link", *args], check=True, capture_output=True, timeout=30)
