"""Input-intrusion checks on a real vcan0 (issue 12 item 2): a simulated attacker beside canplayer's replay of the
90 km/h lane change, and what the daemon (`estimator run`, a subprocess) says about it in EST_DIAG
INTRUSION_MASK / INTRUSION_OUTPUT_MASK and in STATUS=. tests/test_intrusion.py is the virtual-bus version.

The attacker is one node with its own raw CAN socket: for ATTACK_S it sends every STEERING frame of the car
again at once (the car's counter twice: the interleaving of two senders on one ID, at twice the DBC rate), then
it sends SPOOFS frames on EST_STATUS, an ID only the estimator sends on. When each frame went out is read from
the candump capture (kernel stamps), so the checks do not depend on how slowly the emulated VM runs.
"""
from __future__ import annotations

import signal
import socket
import struct
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import cantools
import pytest

from vcankit import (DIAG_ID, STATUS_ID, Frame, NotifyListener, candump, canplayer, capture_drops, e2e_problems,
                     outputs, read_capture, start_daemon, wait_ready, write_config)
from vmkit import CHANNEL, ROOT

pytestmark = pytest.mark.vcan

DB = cantools.database.load_file(ROOT / "dbc" / "estimator.dbc")
STEERING_ID = 0x130
STEERING_BIT = 1 << 8  # input 8 in the order of TIMEOUT_MASK / INTRUSION_MASK (dbc/estimator.dbc, README)
EST_STATUS_BIT = 1 << 2  # output 2 of INTRUSION_OUTPUT_MASK: EST_STIFFNESS, EST_SIDESLIP, EST_STATUS, EST_DIAG
SPOOF_PAYLOAD = bytes.fromhex("DEADBEEF00000000")  # what the attacker sends on EST_STATUS
ATTACK_S = (1.5, 2.5)  # [s] after canplayer started: the second STEERING sender
SPOOFS_S = (3.5, 3.75, 4.0)  # [s] after canplayer started: the frames on EST_STATUS
HOLD_S = 1.0  # [s] [estimator] intrusion_hold_s (default): a flag clears this long after the last detection
# [s] the measures' own decay after the attack (the interleave count, 1 in 2 frames for 1 s, falls below its limit
# of 10 within ~1.5 s at the DBC rate) and the daemon's cycle, on top of HOLD_S
DECAY_S = 2.0
SETTLE_S = 2.0  # [s] after the replay, before SIGTERM: the flags have cleared by then


class Attacker(threading.Thread):
    """Another node on vcan0 (see the module docstring); times are time.time() [s]."""

    def __init__(self, started: float):
        super().__init__(daemon=True)
        self.sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
        self.sock.setsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_FILTER,
                             struct.pack("=II", STEERING_ID, socket.CAN_SFF_MASK))
        self.sock.bind((CHANNEL,))
        self.sock.settimeout(0.005)
        self.attack = (started + ATTACK_S[0], started + ATTACK_S[1])
        self.spoofs = [started + s for s in SPOOFS_S]
        self.copies = 0

    def run(self):
        spoof = struct.pack("=IB3x8s", STATUS_ID, len(SPOOF_PAYLOAD), SPOOF_PAYLOAD)
        while self.spoofs:
            try:
                frame = self.sock.recv(16)  # the car's STEERING frame (a raw socket never receives its own)
                if self.attack[0] <= time.time() < self.attack[1]:
                    self.sock.send(frame)
                    self.copies += 1
            except socket.timeout:
                pass
            if time.time() >= self.spoofs[0]:
                self.sock.send(spoof)
                self.spoofs.pop(0)
        self.sock.close()


@dataclass
class AttackRun:
    frames: list[Frame]
    notes: list[tuple[float, str]]
    played: tuple[float, float]
    copies: int
    exit_code: int
    output: str
    directory: Path

    def decoded(self, frame_id: int) -> list[tuple[float, dict]]:
        """(capture time [s], decoded signals) of the estimator's own frames on frame_id."""
        return [(f.t, DB.decode_message(f.frame_id, f.data, decode_choices=False))
                for f in outputs(self.frames, frame_id) if f.data != SPOOF_PAYLOAD]


@pytest.fixture(scope="module")
def attacked(tmp_path_factory) -> AttackRun:
    directory = tmp_path_factory.mktemp("attack")
    config = write_config(directory, state_file=directory / "state.json")
    notify = NotifyListener()
    capture = candump(directory, "bus")
    daemon = start_daemon(directory, notify, config)
    try:
        wait_ready(daemon, notify)
        time.sleep(0.5)
        started = time.time()
        attacker = Attacker(started)
        attacker.start()
        played = canplayer()
        ended = time.time()
        assert played.returncode == 0, played.stderr
        attacker.join(timeout=60)
        time.sleep(SETTLE_S)
    finally:
        code = daemon.stop(signal.SIGTERM)
        capture.stop(signal.SIGINT)
        notify.close()
    return AttackRun(read_capture(directory / "bus.log"), notify.notes, (started, ended), attacker.copies, code,
                     daemon.text(), directory)


def _copies(run: AttackRun) -> list[float]:
    """Capture times of the attacker's STEERING frames: each repeats one of the 15 STEERING frames before it byte
    for byte (the car's own 15 frames before never do: their counters differ, mod 16)."""
    steering = [f for f in run.frames if f.frame_id == STEERING_ID]
    return [f.t for k, f in enumerate(steering) if any(f.data == e.data for e in steering[max(0, k - 15):k])]


def _flagged(diag: list[tuple[float, dict]], signal_name: str, bit: int) -> list[float]:
    return [t for t, d in diag if d[signal_name] & bit]


def _intrusion_words(run: AttackRun) -> list[set[str]]:
    """The intrusion= word of every STATUS= datagram, as a set of names."""
    words = []
    for _, text in run.notes:
        for token in text.replace("\n", " ").split():
            if token.startswith("intrusion="):
                words.append(set(token.split("=", 1)[1].split("+")))
    return words


def test_the_attack_ran_and_the_daemon_kept_its_own_frames_clean(attacked):
    run = attacked
    assert run.exit_code == 0, run.output[-3000:]
    assert not capture_drops(run.directory / "bus.log")
    copies = _copies(run)
    # STEERING's DBC rate is 100 Hz; a copy the loaded VM delayed by more than 15 of the car's frames is not seen
    assert 0.5 * 100 * (ATTACK_S[1] - ATTACK_S[0]) <= len(copies) <= run.copies
    spoofs = [f for f in outputs(run.frames, STATUS_ID) if f.data == SPOOF_PAYLOAD]
    assert len(spoofs) == len(SPOOFS_S)
    own = [f for f in run.frames if f.data != SPOOF_PAYLOAD]
    assert not e2e_problems(own), e2e_problems(own)[:10]  # the estimator's own EST_* frames stay valid


def test_a_second_sender_on_an_input_is_flagged_its_frames_unused_then_cleared(attacked):
    run = attacked
    copies = _copies(run)
    diag, status = run.decoded(DIAG_ID), run.decoded(STATUS_ID)
    flagged = _flagged(diag, "INTRUSION_MASK", STEERING_BIT)
    assert flagged, "STEERING never flagged"
    assert {d["INTRUSION_MASK"] for _, d in diag} == {0, STEERING_BIT}  # no other input, ever
    assert copies[0] <= flagged[0] <= copies[0] + 1.0, (copies[0], flagged[0])  # not before the attack
    assert copies[-1] + HOLD_S <= flagged[-1] <= copies[-1] + HOLD_S + DECAY_S, (copies[-1], flagged[-1])
    during = [t for t, _ in diag if flagged[0] <= t <= flagged[-1]]
    assert during == flagged  # it stood until it cleared, once
    # its frames are not used while the flag stands: STEERING times out (3 DBC cycles: 30 ms) and comes back
    unused = [d for t, d in status if flagged[0] + 0.1 <= t <= flagged[-1]]
    assert unused and all(d["TIMEOUT_MASK"] & STEERING_BIT for d in unused)
    used_again = [d for t, d in status if flagged[-1] + 0.2 <= t <= run.played[1] - 0.1]
    assert used_again and not any(d["TIMEOUT_MASK"] & STEERING_BIT for d in used_again)
    assert "STEERING" in set().union(*_intrusion_words(run))


def test_a_frame_on_an_output_id_is_flagged_and_cleared(attacked):
    run = attacked
    spoofs = [f.t for f in outputs(run.frames, STATUS_ID) if f.data == SPOOF_PAYLOAD]
    diag = run.decoded(DIAG_ID)
    flagged = _flagged(diag, "INTRUSION_OUTPUT_MASK", EST_STATUS_BIT)
    assert {d["INTRUSION_OUTPUT_MASK"] for _, d in diag} == {0, EST_STATUS_BIT}  # never its own frames
    assert spoofs[0] <= flagged[0] <= spoofs[0] + 0.5, (spoofs, flagged[0])
    assert spoofs[-1] + HOLD_S - 0.1 <= flagged[-1] <= spoofs[-1] + HOLD_S + 0.5, (spoofs, flagged[-1])
    assert [t for t, _ in diag if flagged[0] <= t <= flagged[-1]] == flagged
    words = _intrusion_words(run)
    assert any("EST_STATUS" in w for w in words), words
    assert words[-1] == {"none"}, words  # STOPPING=1's STATUS=: every flag has cleared
