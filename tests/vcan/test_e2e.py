"""End to end on a real vcan0: `estimator run` as a subprocess, canplayer/candump/cangen, `ip link` faults.

Inside the emulated VM timing is ~10x off, so these judge the protocol and the estimates; rates and accuracy
against the truth are `realtime` checks.
"""
from __future__ import annotations

import csv
import json
import math
import re
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import cantools
import pytest

from vcankit import (RATE_HZ, SIDESLIP_ID, STATUS_ID, STIFFNESS_ID, TRUTH, Frame, NotifyListener, Process,
                     candump, canplayer, e2e_problems, ip_link, outputs, read_capture, start_daemon, wait_ready,
                     write_config)
from vmkit import CHANNEL, ROOT

pytestmark = pytest.mark.vcan

ESTIMATOR_DBC = ROOT / "dbc" / "estimator.dbc"
DB = cantools.database.load_file(ESTIMATOR_DBC)
COLD_START_N_PER_RAD = 30000.0  # [tuning] stiffness_init_n_per_rad default
_DECODED = re.compile(r"::\s+(EST_\w+)\((.*)\)\s*$")


@dataclass
class Run:
    """What one daemon run left behind."""

    directory: Path
    frames: list[Frame]  # the candump -L capture
    notes: list[tuple[float, str]]  # sd_notify datagrams (time.time(), text)
    played: tuple[float, float]  # [s] wall clock: canplayer start, end
    alive_before_stop: bool
    stop_requested_at: float
    exit_code: int
    output: str  # the daemon's stdout+stderr

    def decoded(self, frame_id: int) -> list[dict]:
        return [DB.decode_message(f.frame_id, f.data, decode_choices=False) for f in outputs(self.frames, frame_id)]


def _run_with_replay(directory: Path, state_file: Path, *, flood: bool = False) -> Run:
    """candump, then the daemon, READY=1, then canplayer (with a cangen flood beside it), then SIGTERM."""
    config = write_config(directory, state_file=state_file)
    notify = NotifyListener()
    capture = candump(directory, "bus")
    daemon = start_daemon(directory, notify, config)
    flooder = None
    try:
        wait_ready(daemon, notify)
        time.sleep(0.5)  # a few cycles before the inputs start: the first frames show the start-up state
        if flood:  # unrelated ID 0x7FF every 1 ms: the kernel filter must keep it away from the daemon
            flooder = Process(["cangen", CHANNEL, "-g", "1", "-I", "7FF", "-L", "8", "-D", "i", "-p", "10"],
                              directory / "cangen.out")
        started = time.time()
        played = canplayer()
        ended = time.time()
        assert played.returncode == 0, played.stderr
        time.sleep(0.5)
        alive = daemon.alive()
    finally:
        if flooder is not None:
            flooder.stop(signal.SIGINT)
        stop_requested_at = time.time()
        code = daemon.stop(signal.SIGTERM)
        capture.stop(signal.SIGINT)
        notify.close()
    return Run(directory, read_capture(capture.output_path), notify.notes, (started, ended), alive,
               stop_requested_at, code, daemon.text())


@pytest.fixture(scope="module")
def replay(tmp_path_factory) -> Run:
    directory = tmp_path_factory.mktemp("replay")
    return _run_with_replay(directory, directory / "state.json")


@pytest.fixture(scope="module")
def restart(replay, tmp_path_factory) -> tuple[Run, dict]:
    """A second daemon on the state file the first one wrote at SIGTERM, with a cangen flood beside the replay."""
    state_file = replay.directory / "state.json"
    assert state_file.exists(), f"the first run wrote no state file at SIGTERM:\n{replay.output[-3000:]}"
    saved = json.loads(state_file.read_text())
    directory = tmp_path_factory.mktemp("restart")
    copy = directory / "state.json"
    copy.write_text(state_file.read_text())
    return _run_with_replay(directory, copy, flood=True), saved


def _truth_at_end() -> dict[str, float]:
    with TRUTH.open() as handle:
        rows = list(csv.DictReader(handle))
    return {key: float(rows[-1][key]) for key in ("cf_n_per_rad", "cr_n_per_rad")}


def test_replay_sd_notify_e2e_and_cantools_decode(replay):
    assert replay.alive_before_stop and replay.exit_code == 0, replay.output[-3000:]
    texts = [text for _, text in replay.notes]
    ready = next(i for i, text in enumerate(texts) if text.startswith("READY=1\nSTATUS=mode="))
    assert any(text == "WATCHDOG=1" for text in texts[ready + 1:]), texts[:20]
    assert texts[-1].startswith("STOPPING=1\nSTATUS=")

    est = outputs(replay.frames)
    assert len(outputs(replay.frames, STIFFNESS_ID)) >= 2 * (replay.played[1] - replay.played[0])  # not stalled
    assert not e2e_problems(replay.frames), e2e_problems(replay.frames)[:10]

    # the real cantools CLI on the capture decodes every EST_* frame
    with (replay.directory / "bus.log").open() as capture:
        decode = subprocess.run([sys.executable, "-m", "cantools", "decode", "--single-line", "--no-decode-choices",
                                 str(ESTIMATOR_DBC)], stdin=capture, capture_output=True, text=True, timeout=300)
    assert decode.returncode == 0, decode.stderr
    decoded = [m for m in map(_DECODED.search, decode.stdout.splitlines()) if m]
    assert len(decoded) == len(est)
    assert {m[1] for m in decoded} == {"EST_STIFFNESS", "EST_SIDESLIP", "EST_STATUS"}
    stiffness = [dict(field.split(": ") for field in m[2].split(", ")) for m in decoded if m[1] == "EST_STIFFNESS"]
    assert all(math.isfinite(float(s["CF"].split()[0])) for s in stiffness)


def test_replay_estimates_finite_and_valid(replay):
    stiffness, sideslip, status = (replay.decoded(i) for i in (STIFFNESS_ID, SIDESLIP_ID, STATUS_ID))
    for message in stiffness:
        assert 2000.0 <= message["CF"] <= 120000.0 and 2000.0 <= message["CR"] <= 120000.0, message
    assert all(math.isfinite(m["BETA"]) and abs(m["BETA"]) < 30.0 for m in sideslip)
    assert any(m["CF_VALID"] for m in stiffness) and any(m["CR_VALID"] for m in stiffness)
    assert any(m["BETA_VALID"] for m in sideslip)
    assert all(m["E2E_ERRORS"] == 0 for m in status)  # canplayer's frames carry valid E2E protection
    assert all(m["MODE"] == 2 for m in status)  # robust, the default


@pytest.mark.realtime
def test_replay_output_rate_and_accuracy(replay):
    start, end = replay.played
    inside = [f for f in outputs(replay.frames, STIFFNESS_ID) if start + 0.5 <= f.t <= end - 0.5]
    rate = len(inside) / (end - start - 1.0)
    assert abs(rate / RATE_HZ - 1.0) <= 0.05, rate
    truth, last = _truth_at_end(), replay.decoded(STIFFNESS_ID)
    valid = [m for m in last if m["CF_VALID"] and m["CR_VALID"]][-1]
    assert valid["CF"] == pytest.approx(truth["cf_n_per_rad"], rel=0.10)
    assert valid["CR"] == pytest.approx(truth["cr_n_per_rad"], rel=0.10)


def test_sigterm_saves_and_restart_comes_up_with_the_learned_stiffness(replay, restart):
    run, saved = restart
    assert saved["saved_unix_s"] >= replay.stop_requested_at - 0.5  # written at SIGTERM (save interval 60 s)
    front, rear = saved["front_stiffness_n_per_rad"], saved["rear_stiffness_n_per_rad"]
    assert abs(front - COLD_START_N_PER_RAD) > 1000.0 and abs(rear - COLD_START_N_PER_RAD) > 1000.0, saved
    first = run.decoded(STIFFNESS_ID)[:3]
    assert len(first) == 3
    assert outputs(run.frames)[0].frame_id == STIFFNESS_ID  # the capture starts with the daemon's first frame
    for message in first:
        assert message["CF"] == pytest.approx(front, abs=2.0) and message["CR"] == pytest.approx(rear, abs=2.0)
    assert run.exit_code == 0


def test_kernel_filters_keep_a_flood_of_unrelated_ids_away(restart):
    run, _ = restart
    start, end = run.played
    flood = [f for f in run.frames if f.frame_id == 0x7FF and start <= f.t <= end]
    assert len(flood) >= 50 * (end - start), len(flood)  # a real load (~1000 frames/s natively)
    inside = [f for f in outputs(run.frames) if start <= f.t <= end]
    assert len(inside) >= 3 * 2 * (end - start)  # still sending under the flood
    assert not e2e_problems(run.frames), e2e_problems(run.frames)[:10]
    stiffness = [DB.decode_message(f.frame_id, f.data) for f in inside if f.frame_id == STIFFNESS_ID]
    assert any(m["CF_VALID"] and m["CR_VALID"] for m in stiffness)
    status = [DB.decode_message(f.frame_id, f.data, decode_choices=False) for f in inside if f.frame_id == STATUS_ID]
    assert all(m["E2E_ERRORS"] == 0 for m in status)


@pytest.mark.realtime
def test_flood_keeps_rate_and_inputs(restart):
    run, _ = restart
    start, end = run.played
    inside = [f for f in outputs(run.frames, STIFFNESS_ID) if start + 0.5 <= f.t <= end - 0.5]
    assert abs(len(inside) / (end - start - 1.0) / RATE_HZ - 1.0) <= 0.05
    status = [DB.decode_message(f.frame_id, f.data, decode_choices=False)
              for f in outputs(run.frames, STATUS_ID) if start + 0.5 <= f.t <= end - 0.5]
    assert all(m["TIMEOUT_MASK"] == 0 for m in status)  # every input got through beside the flood


def _after(frames: list[Frame], t: float, until: float = math.inf) -> list[Frame]:
    return [f for f in outputs(frames) if t <= f.t < until]


def test_interface_down_up_and_deleted_recreated_without_a_restart(tmp_path):
    notify = NotifyListener()
    first = candump(tmp_path, "bus1", "-D")  # -D: keeps running while vcan0 is down
    daemon = start_daemon(tmp_path, notify, write_config(tmp_path, state_file=tmp_path / "state.json"))
    events = {}
    second = None
    try:
        wait_ready(daemon, notify)
        time.sleep(1.5)
        events["down"] = time.time()
        ip_link("set", CHANNEL, "down")
        time.sleep(3.0)
        events["up"] = time.time()
        ip_link("set", CHANNEL, "up")
        time.sleep(3.0)
        alive_after_down = daemon.alive()
        events["delete"] = time.time()
        ip_link("delete", CHANNEL)
        time.sleep(3.0)
        first.stop(signal.SIGINT)  # candump exits when its interface disappears; stop it if it did not
        ip_link("add", "dev", CHANNEL, "type", "vcan")
        second = candump(tmp_path, "bus2", "-D")  # bound while vcan0 is still down
        events["recreated"] = time.time()
        ip_link("set", "up", CHANNEL)
        time.sleep(3.0)
        alive_after_delete = daemon.alive()
    finally:
        if subprocess.run(["ip", "link", "show", CHANNEL], capture_output=True).returncode != 0:
            ip_link("add", "dev", CHANNEL, "type", "vcan")
        ip_link("set", "up", CHANNEL)
        code = daemon.stop(signal.SIGTERM)
        first.stop(signal.SIGINT)
        if second is not None:
            second.stop(signal.SIGINT)
        notify.close()
    output = daemon.text()[-3000:]
    assert alive_after_down and alive_after_delete and code == 0, output
    assert output.count("running robust mode") == 1, output  # one start-up: no restart

    faults = [(t, text) for t, text in notify.notes if "BUS_FAULT" in text and text.startswith("STATUS=")]
    for went, came in (("down", "up"), ("delete", "recreated")):
        assert any(events[went] <= t <= events[came] + 1.0 for t, _ in faults), (went, notify.notes)

    bus1, bus2 = read_capture(tmp_path / "bus1.log"), read_capture(tmp_path / "bus2.log")
    assert _after(bus1, 0.0, events["down"]), "no frames before the fault"
    for frames, back, until in ((bus1, events["up"], events["delete"]), (bus2, events["recreated"], math.inf)):
        resumed = _after(frames, back, until)
        assert len(resumed) >= 3 * 5, (back, len(resumed))  # sending again after the interface returned
        assert not e2e_problems(resumed), e2e_problems(resumed)[:10]
        status = [DB.decode_message(f.frame_id, f.data) for f in resumed if f.frame_id == STATUS_ID]
        assert status[0]["BUS_FAULT"] == 1, status[:3]  # the first status after the fault reports it
        assert status[-1]["BUS_FAULT"] == 0 and status[-1]["BUS_ERRORS"] >= 1
