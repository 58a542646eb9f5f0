"""Real processes on vcan0 for the end-to-end tests: the daemon, candump, canplayer, cangen, a notify socket."""
from __future__ import annotations

import itertools
import os
import re
import shutil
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

from vmkit import CHANNEL, EMULATED_ENV, ROOT

OUTPUT_IDS = (0x300, 0x301, 0x302, 0x303)  # EST_STIFFNESS, EST_SIDESLIP, EST_STATUS, EST_DIAG (dbc/estimator.dbc)
STIFFNESS_ID, SIDESLIP_ID, STATUS_ID, DIAG_ID = OUTPUT_IDS
LOG = ROOT / "tests" / "data" / "lane_change_90.log"
TRUTH = ROOT / "tests" / "data" / "lane_change_90.truth.csv"
# the daemon's rate: the default 100 Hz natively; 50 Hz inside the emulated (TCG) VM, where a cycle costs 6-9 ms of
# CPU with the guest on the TSC (tests/vcan/profile_cycle.py, host load ~6: 50.0 Hz held at 50, 57.6 Hz at 100,
# the jitted step alone 2-3 ms) and 100 Hz is out of reach (issue 12 item 4: hold what is reachable there, with the
# same checks against that rate)
RATE_HZ = 50.0 if os.environ.get(EMULATED_ENV) else 100.0
# how systemd/realtime.conf runs the daemon (SCHED_FIFO 40, its own CPU), so canplayer, candump, cangen and the test
# process do not delay its cycles; the vcan tests run as root
REALTIME_PREFIX = ("chrt", "--fifo", "40", "taskset", "--cpu-list", "1")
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


def realtime_prefix() -> list[str]:
    """REALTIME_PREFIX where there is a CPU 1 to pin to and chrt/taskset exist, else nothing."""
    usable = len(os.sched_getaffinity(0)) >= 2 and 1 in os.sched_getaffinity(0)
    return list(REALTIME_PREFIX) if usable and shutil.which("chrt") and shutil.which("taskset") else []


def start_daemon(directory: Path, notify: NotifyListener, config: Path, name: str = "daemon") -> Process:
    env = {**os.environ, "NOTIFY_SOCKET": notify.address, "WATCHDOG_USEC": "2000000"}
    command = realtime_prefix() + estimator_command() + ["run", "--config", str(config), "--interface", "socketcan",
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


class Capture(Process):
    """candump -l on vcan0, its log file renamed to <name>.log when it stops (see candump())."""

    def __init__(self, directory: Path, name: str, *extra: str):
        self.workdir = directory / f"{name}.candump"  # candump -l names its file candump-<date>.log in its cwd
        self.workdir.mkdir()
        self.log_path = directory / f"{name}.log"
        super().__init__(["candump", "-l", "-d", "-r", str(8 << 20), *extra, CHANNEL], directory / f"{name}.out",
                         errors=directory / f"{name}.err", cwd=self.workdir)

    def stop(self, signum=signal.SIGINT, timeout: float = 60.0) -> int:
        code = super().stop(signum, timeout)  # SIGINT: candump closes (flushes) its log file and exits
        if not self.log_path.exists():
            (log,) = self.workdir.glob("candump-*.log")
            log.rename(self.log_path)
        return code


def candump(directory: Path, name: str, *extra: str) -> Capture:
    """Capture vcan0 into <name>.log (candump's log format, as -L prints it); a moment to bind before traffic.

    -l writes through stdio's buffer (one write per ~4 KB), where -L flushes stdout after every frame: one write(2)
    per frame, each a round trip to the host when the file is on the VM's shared 9p file system, which cost the
    emulated guest CPU the daemon needed (and once lost frames). -r: an 8 MB socket buffer; -d: a lost frame shows
    as a DROPCOUNT line (see capture_drops).
    """
    process = Capture(directory, name, *extra)
    time.sleep(0.5)
    return process


def canplayer(log: Path = LOG) -> subprocess.CompletedProcess:
    """Replay a recorded log on vcan0 at its own timing (the log's channel is vcan0)."""
    return subprocess.run(["canplayer", "-I", str(log), f"{CHANNEL}={CHANNEL}"], capture_output=True, text=True,
                          timeout=600)


def ip_link(*args: str) -> None:
    subprocess.run(["ip", "link", *args], check=True, capture_output=True, timeout=30)
