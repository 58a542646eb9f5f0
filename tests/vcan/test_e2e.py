"""End to end on a real vcan0: `estimator run` as a subprocess, canplayer/candump/cangen, `ip link` faults.

Rates and accuracy against the truth are `realtime` checks, against RATE_HZ (100 Hz natively, 50 Hz inside the
emulated VM, see vcankit.py); the others judge the protocol and the estimates.
"""
from __future__ import annotations

import csv
import json
import math
import os
import re
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import cantools
import pytest

from vcankit import (DIAG_ID, RATE_HZ, SIDESLIP_ID, STATUS_ID, STIFFNESS_ID, TRUTH, Frame, NotifyListener, Process,
                     candump, canplayer, capture_drops, e2e_problems, ip_link, outputs, read_capture, start_daemon,
                     wait_ready, write_config)
from vmkit import CHANNEL, EMULATED_ENV, ROOT

pytestmark = pytest.mark.vcan

ESTIMATOR_DBC = ROOT / "dbc" / "estimator.dbc"
DB = cantools.database.load_file(ESTIMATOR_DBC)
COLD_START_N_PER_RAD = 30000.0  # [tuning] stiffness_init_n_per_rad default
# the first run starts from this saved state, so SIGTERM always has something to save and the restart
# something to restore, however few cycles the (emulated, slow) daemon ran: the save/restore checks do not
# depend on the emulator's speed (issue 14 item 0)
PRIOR = {"format": "ev-state-estimator/learned-stiffness", "version": 1, "saved_unix_s": 0.0,
         "front_stiffness_n_per_rad": 41000.0, "rear_stiffness_n_per_rad": 52000.0,
         "front_variance_n2_per_rad2": 4.0e6, "rear_variance_n2_per_rad2": 9.0e6}
ROBUST_VALID_AFTER_CYCLES = 250  # cycles with fresh inputs in the lane change after which CF/CR must be valid
# cangen gap [ms]: 1 natively (~1000 frames/s); 10 in the emulated VM, where each frame costs ~10x the CPU
# (a 1 ms flood there left the daemon ~1 cycle/s of 25 Hz)
FLOOD_GAP_MS = 10 if os.environ.get(EMULATED_ENV) else 1
_DECODED = re.compile(r"::\s+(EST_\w+)\((.*)\)\s*$")


@dataclass
class Run:
    """What one daemon run left behind."""

    directory: Path
    frames: list[Frame]  # the candump -L capture (the first one, up to the interface deletion, if faults=True)
    notes: list[tuple[float, str]]  # sd_notify datagrams (time.time(), text)
    played: tuple[float, float]  # [s] wall clock: canplayer start, end
    events: dict[str, float]  # [s] wall clock of the interface faults (faults=True)
    after_recreate: list[Frame]  # the capture after vcan0 was re-created (faults=True)
    alive: list[bool]  # daemon alive after the replay and after each fault
    stop_requested_at: float
    exit_code: int
    output: str  # the daemon's stdout+stderr

    def decoded(self, frame_id: int, until: float = math.inf) -> list[dict]:
        return [DB.decode_message(f.frame_id, f.data, decode_choices=False)
                for f in outputs(self.frames, frame_id) if f.t < until]


def _interface_faults(directory: Path, daemon: Process, captures: list[Process], events: dict, alive: list):
    """vcan0 down 3 s then up; deleted 3 s then re-created (a second candump, bus2.log, on the new vcan0)."""
    for went, came, fault, repair in (("down", "up", [("set", CHANNEL, "down")], [("set", CHANNEL, "up")]),
                                      ("delete", "recreated", [("delete", CHANNEL)],
                                       [("add", "dev", CHANNEL, "type", "vcan"), ("set", "up", CHANNEL)])):
        events[went] = time.time()
        for args in fault:
            ip_link(*args)
        time.sleep(3.0)
        if went == "delete":
            captures[0].stop(signal.SIGINT)  # candump exits when its interface disappears; stop it if it did not
            ip_link(*repair[0])
            captures.append(candump(directory, "bus2", "-D"))  # bound while the new vcan0 is still down
            repair = repair[1:]
        events[came] = time.time()
        for args in repair:
            ip_link(*args)
        time.sleep(3.0)
        alive.append(daemon.alive())


def _run(directory: Path, state_file: Path, *, flood: bool = False, faults: bool = False) -> Run:
    """candump, the daemon, READY=1, canplayer (beside a cangen flood), the interface faults, SIGTERM.

    One daemon start costs ~1-2 min inside the emulated VM, so each run serves several tests.
    """
    config = write_config(directory, state_file=state_file)
    notify = NotifyListener()
    captures = [candump(directory, "bus", "-D")]  # -D: keeps running while vcan0 is down
    daemon = start_daemon(directory, notify, config)
    flooder, events, alive = None, {}, []
    try:
        wait_ready(daemon, notify)
        time.sleep(0.5)  # a few cycles before the inputs start: the first frames show the start-up state
        if flood:  # unrelated ID 0x7FF, back to back: the kernel filter must keep it away from the daemon
            flooder = Process(["cangen", CHANNEL, "-g", str(FLOOD_GAP_MS), "-I", "7FF", "-L", "8", "-D", "i",
                               "-p", "10"], directory / "cangen.out")
        started = time.time()
        played = canplayer()
        ended = time.time()
        assert played.returncode == 0, played.stderr
        if flooder is not None:
            flooder.stop(signal.SIGINT)
        time.sleep(0.5)
        alive.append(daemon.alive())
        if faults:
            _interface_faults(directory, daemon, captures, events, alive)
    finally:
        if flooder is not None:
            flooder.stop(signal.SIGINT)
        if subprocess.run(["ip", "link", "show", CHANNEL], capture_output=True).returncode != 0:
            ip_link("add", "dev", CHANNEL, "type", "vcan")
        ip_link("set", "up", CHANNEL)
        stop_requested_at = time.time()
        code = daemon.stop(signal.SIGTERM)
        for capture in captures:
            capture.stop(signal.SIGINT)
        notify.close()
    second = directory / "bus2.log"
    return Run(directory, read_capture(directory / "bus.log"), notify.notes, (started, ended), events,
               read_capture(second) if second.exists() else [], alive, stop_requested_at, code, daemon.text())


@pytest.fixture(scope="module")
def first_run(tmp_path_factory) -> Run:
    """Replay the 90 km/h lane change (learning), then the interface faults, then SIGTERM (state saved)."""
    directory = tmp_path_factory.mktemp("first")
    (directory / "state.json").write_text(json.dumps(PRIOR))
    return _run(directory, directory / "state.json", faults=True)


@pytest.fixture(scope="module")
def restart(first_run, tmp_path_factory) -> tuple[Run, dict]:
    """A second daemon on the state file the first one wrote at SIGTERM, with a cangen flood beside the replay."""
    state_file = first_run.directory / "state.json"
    assert state_file.exists(), f"the first run wrote no state file at SIGTERM:\n{first_run.output[-3000:]}"
    saved = json.loads(state_file.read_text())
    directory = tmp_path_factory.mktemp("restart")
    copy = directory / "state.json"
    copy.write_text(state_file.read_text())
    return _run(directory, copy, flood=True), saved


def _truth_at_end() -> dict[str, float]:
    with TRUTH.open() as handle:
        rows = list(csv.DictReader(handle))
    return {key: float(rows[-1][key]) for key in ("cf_n_per_rad", "cr_n_per_rad")}


def _before_faults(run: Run) -> list[Frame]:
    return [f for f in run.frames if f.t < run.events.get("down", math.inf)]


def test_replay_sd_notify_e2e_and_cantools_decode(first_run):
    run = first_run
    assert all(run.alive) and run.exit_code == 0, run.output[-3000:]
    texts = [text for _, text in run.notes]
    ready = next(i for i, text in enumerate(texts) if text.startswith("READY=1\nSTATUS=mode="))
    assert any(text == "WATCHDOG=1" for text in texts[ready + 1:]), texts[:20]
    assert texts[-1].startswith("STOPPING=1\nSTATUS=")

    assert not capture_drops(run.directory / "bus.log")
    frames = _before_faults(run)
    assert len(outputs(frames, STIFFNESS_ID)) >= 2 * (run.played[1] - run.played[0])  # not stalled
    assert not e2e_problems(frames), e2e_problems(frames)[:10]

    # the real cantools CLI on the capture decodes every EST_* frame
    with (run.directory / "bus.log").open() as capture:
        decode = subprocess.run([sys.executable, "-m", "cantools", "decode", "--single-line", "--no-decode-choices",
                                 str(ESTIMATOR_DBC)], stdin=capture, capture_output=True, text=True, timeout=300)
    assert decode.returncode == 0, decode.stderr
    decoded = [m for m in map(_DECODED.search, decode.stdout.splitlines()) if m]
    assert len(decoded) == len(outputs(run.frames))
    assert {m[1] for m in decoded} == {"EST_STIFFNESS", "EST_SIDESLIP", "EST_STATUS", "EST_DIAG"}
    stiffness = [dict(field.split(": ") for field in m[2].split(", ")) for m in decoded if m[1] == "EST_STIFFNESS"]
    assert all(2000.0 <= float(s["CF"].split()[0]) <= 120000.0 for s in stiffness)

    # EST_DIAG through the cantools CLI with the DBC's choices (VAL_): every frame decodes to named values, an
    # axle on its hub forces has no flagged hub, and the hubs of the replayed log are in use before the faults
    with (run.directory / "bus.log").open() as capture:
        decode = subprocess.run([sys.executable, "-m", "cantools", "decode", "--single-line", str(ESTIMATOR_DBC)],
                                stdin=capture, capture_output=True, text=True, timeout=300)
    assert decode.returncode == 0, decode.stderr
    diag = [dict(field.split(": ") for field in m[2].split(", "))
            for m in map(_DECODED.search, decode.stdout.splitlines()) if m and m[1] == "EST_DIAG"]
    assert len(diag) == len(outputs(run.frames, DIAG_ID)) > 0
    sources, faults = {"held", "hub forces", "hub-free model"}, {"ok", "fault"}
    for d in diag:
        assert {d["FRONT_FORCE_SOURCE"], d["REAR_FORCE_SOURCE"]} <= sources, d
        assert {d[f"HUB_FAULT_{w}"] for w in ("FL", "FR", "RL", "RR")} <= faults, d
        for axle, wheels in (("FRONT", ("FL", "FR")), ("REAR", ("RL", "RR"))):
            if d[f"{axle}_FORCE_SOURCE"] == "hub forces":
                assert all(d[f"HUB_FAULT_{w}"] == "ok" for w in wheels), d  # a flagged hub is never used
    before = len(outputs(frames, DIAG_ID))
    assert any("hub forces" in (d["FRONT_FORCE_SOURCE"], d["REAR_FORCE_SOURCE"]) for d in diag[:before]), diag[:5]


def _cycles_with_fresh_inputs(run: Run) -> list[tuple[dict, dict]]:
    """(EST_STIFFNESS, EST_STATUS) of the cycles the daemon really ran during the replay with every input fresh
    (TIMEOUT_MASK 0): an emulator that runs the loop slowly runs fewer of them, and learning is judged on them."""
    start, end = run.played
    frames = [f for f in outputs(run.frames) if start <= f.t <= end]
    cycles, stiffness = [], None
    for f in frames:  # each cycle sends EST_STIFFNESS, EST_SIDESLIP, EST_STATUS, EST_DIAG in that order
        decoded = DB.decode_message(f.frame_id, f.data, decode_choices=False)
        if f.frame_id == STIFFNESS_ID:
            stiffness = decoded
        elif f.frame_id == STATUS_ID and stiffness is not None:
            if decoded["TIMEOUT_MASK"] == 0:
                cycles.append((stiffness, decoded))
            stiffness = None
    return cycles


def test_replay_estimates_finite_and_valid(first_run, record_property):
    down = first_run.events["down"]
    stiffness, sideslip, status = (first_run.decoded(i, down) for i in (STIFFNESS_ID, SIDESLIP_ID, STATUS_ID))
    for message in stiffness:
        assert 2000.0 <= message["CF"] <= 120000.0 and 2000.0 <= message["CR"] <= 120000.0, message
    assert all(math.isfinite(m["BETA"]) and abs(m["BETA"]) < 30.0 for m in sideslip)
    # learning, judged over the cycles the daemon really ran (their count is reported; it is the emulator's)
    ran = _cycles_with_fresh_inputs(first_run)
    record_property("cycles_with_fresh_inputs", len(ran))
    print(f"cycles the daemon ran with fresh inputs during the replay: {len(ran)} "
          f"(the log is {first_run.played[1] - first_run.played[0]:.1f} s at {RATE_HZ:.0f} Hz)")
    assert len(ran) >= 10, f"only {len(ran)} cycles with fresh inputs: the daemon did not run during the replay"
    first, last = ran[0][0], ran[-1][0]
    moved = max(abs(last["CF"] - first["CF"]), abs(last["CR"] - first["CR"]))
    assert moved > 100.0, f"C_f, C_r did not move over {len(ran)} cycles with inputs: {first} -> {last}"
    if len(ran) >= ROBUST_VALID_AFTER_CYCLES:
        valid = [s for s, _ in ran]
        assert any(m["CF_VALID"] for m in valid) and any(m["CR_VALID"] for m in valid), len(ran)
    assert all(m["E2E_ERRORS"] == 0 for m in status)  # canplayer's frames carry valid E2E protection
    assert all(m["MODE"] == 2 for m in status)  # robust, the default


# the output-rate checks hold inside the TCG VM too (issue 12 item 4: three whole VM runs near idle with the guest on
# the TSC and qemu at nice -10: replay 49.88 / 49.78 / 49.98 Hz of 50, beside the flood 50.08 / 49.96 / 50.04 Hz);
# under host load they do not (42.5 Hz beside the flood at load ~3.4, 39.7 in the replay at ~6 with qemu at nice 0)
@pytest.mark.realtime
def test_replay_output_rate(first_run, record_property):
    start, end = first_run.played
    inside = [f for f in outputs(first_run.frames, STIFFNESS_ID) if start + 0.5 <= f.t <= end - 0.5]
    rate = len(inside) / (end - start - 1.0)
    record_property("rate_hz", f"{rate:.2f} of {RATE_HZ:.0f}")
    assert abs(rate / RATE_HZ - 1.0) <= 0.05, rate


@pytest.mark.realtime
def test_replay_accuracy(first_run):
    _, end = first_run.played
    truth = _truth_at_end()
    valid = [m for m in first_run.decoded(STIFFNESS_ID, end) if m["CF_VALID"] and m["CR_VALID"]][-1]
    assert valid["CF"] == pytest.approx(truth["cf_n_per_rad"], rel=0.10)
    assert valid["CR"] == pytest.approx(truth["cr_n_per_rad"], rel=0.10)


def _after(frames: list[Frame], t: float, until: float = math.inf) -> list[Frame]:
    return [f for f in outputs(frames) if t <= f.t < until]


def test_interface_down_up_and_deleted_recreated_without_a_restart(first_run):
    run, events = first_run, first_run.events
    assert all(run.alive) and run.exit_code == 0, run.output[-3000:]
    assert run.output.count("running robust mode") == 1, run.output[-3000:]  # one start-up: no restart
    faults = [t for t, text in run.notes if text.startswith("STATUS=") and "BUS_FAULT" in text]
    for went, came in (("down", "up"), ("delete", "recreated")):
        assert any(events[went] <= t <= events[came] + 1.0 for t in faults), (went, run.notes)
    for frames, back, until in ((run.frames, events["up"], events["delete"]),
                                (run.after_recreate, events["recreated"], math.inf)):
        resumed = _after(frames, back, until)
        assert len(resumed) >= 3 * 5, (back, len(resumed))  # sending again after the interface returned
        assert not e2e_problems(resumed), e2e_problems(resumed)[:10]
        status = [DB.decode_message(f.frame_id, f.data) for f in resumed if f.frame_id == STATUS_ID]
        assert status[0]["BUS_FAULT"] == 1, status[:3]  # the first status after the fault reports it
        assert status[-1]["BUS_FAULT"] == 0 and status[-1]["BUS_ERRORS"] >= 1


def test_sigterm_saves_and_restart_comes_up_with_the_learned_stiffness(first_run, restart):
    run, saved = restart
    assert saved["saved_unix_s"] >= first_run.stop_requested_at - 0.5  # written at SIGTERM (save interval 60 s)
    front, rear = saved["front_stiffness_n_per_rad"], saved["rear_stiffness_n_per_rad"]
    # the restore is observable only if the saved pair is not the cold start (the DBC resolution is 2 N/rad);
    # the first run started from PRIOR, so the pair is PRIOR or what it learned from there
    assert max(abs(front - COLD_START_N_PER_RAD), abs(rear - COLD_START_N_PER_RAD)) > 100.0, saved
    # the filter's own variance (it learns, and its random walk grows it while unexcited), never the restored
    # prior x prior_variance_inflation (4) saved back as it was (issue 14 item 1; the no-excitation restarts
    # that must not widen it are tests/test_daemon.py's)
    inflated_prior = 4.0 * PRIOR["front_variance_n2_per_rad2"]
    assert abs(saved["front_variance_n2_per_rad2"] - inflated_prior) > 1e-3 * inflated_prior, saved
    assert outputs(run.frames)[0].frame_id == STIFFNESS_ID  # the capture starts with the daemon's first frame
    first = run.decoded(STIFFNESS_ID)[:3]
    assert len(first) == 3
    for message in first:
        assert message["CF"] == pytest.approx(front, abs=2.0) and message["CR"] == pytest.approx(rear, abs=2.0)
    assert run.exit_code == 0


def test_kernel_filters_keep_a_flood_of_unrelated_ids_away(restart):
    run, _ = restart
    start, end = run.played
    flood_seconds = {int(f.t - start) for f in run.frames if f.frame_id == 0x7FF and start <= f.t <= end}
    assert flood_seconds >= set(range(int(end - start))), flood_seconds  # the flood ran all through the replay
    inside = [f for f in outputs(run.frames) if start <= f.t <= end]
    assert len(inside) >= 3 * 2 * (end - start)  # still sending under the flood
    assert not capture_drops(run.directory / "bus.log")
    assert not e2e_problems(run.frames), e2e_problems(run.frames)[:10]
    assert all(run.alive) and run.exit_code == 0


@pytest.mark.realtime
def test_flood_keeps_rate(restart, record_property):
    run, _ = restart
    start, end = run.played
    flood = [f for f in run.frames if f.frame_id == 0x7FF and start <= f.t <= end]
    inside = [f for f in outputs(run.frames, STIFFNESS_ID) if start + 0.5 <= f.t <= end - 0.5]
    rate = len(inside) / (end - start - 1.0)
    record_property("rate_hz", f"{rate:.2f} of {RATE_HZ:.0f} beside {len(flood) / (end - start):.0f} flood frames/s")
    assert len(flood) >= 0.5 * (end - start) * 1000.0 / FLOOD_GAP_MS, len(flood)  # a real load
    assert abs(rate / RATE_HZ - 1.0) <= 0.05, rate


@pytest.mark.realtime
def test_flood_keeps_inputs(restart):
    run, _ = restart
    start, end = run.played
    inside = [f for f in outputs(run.frames, STIFFNESS_ID) if start + 0.5 <= f.t <= end - 0.5]
    status = [DB.decode_message(f.frame_id, f.data, decode_choices=False)
              for f in outputs(run.frames, STATUS_ID) if start + 0.5 <= f.t <= end - 0.5]
    assert all(m["TIMEOUT_MASK"] == 0 for m in status)  # every input got through beside the flood
    assert all(m["E2E_ERRORS"] == 0 for m in status)  # none lost (in the emulated VM the slow loop drops some)
    stiffness = [DB.decode_message(f.frame_id, f.data) for f in inside]
    assert any(m["CF_VALID"] and m["CR_VALID"] for m in stiffness)  # still learning under the flood
