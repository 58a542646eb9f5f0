"""The real loop: python-can virtual bus, real sd_notify datagrams, persistence, reconnect, SIGTERM."""
from __future__ import annotations

import argparse
import json
import math
import os
import signal
import socket
import threading
import time
from pathlib import Path

import can
from can.interfaces.virtual import VirtualBus
import numpy as np
import pytest

from estimator import config, persistence
from estimator.bus import CanLink
from estimator.codec import load_codec
from estimator.commands import run as run_command
from estimator.core import Estimator
from estimator.kernels.slots import OUT
from estimator.daemon import Daemon
from estimator.sdnotify import Notifier
from framekit import ESTIMATOR, InputFrames, cornering_values, output_crc_ok, straight_values
from loopkit import VirtualCar, assert_healthy_outputs, messages, run_simulation, status_of
from test_bus_native import NativeLinkCar, vanish
from test_faults import _estimator, _prior, notify_socket, wait_for

CODEC = load_codec()


def _datagrams(sock: socket.socket) -> list[str]:
    sock.settimeout(0.0)
    out = []
    while True:
        try:
            out.append(sock.recv(4096).decode())
        except BlockingIOError:
            return out


def test_real_time_loop_sends_every_cycle_and_speaks_sd_notify(tmp_path):
    sock, address = notify_socket(tmp_path)
    cfg = config.default()
    Estimator(cfg).run_cycle(0.0)  # load (or compile) the kernels first, as `estimator run` does
    channel = "daemon-realtime"
    car = can.Bus(interface="virtual", channel=channel)
    link = CanLink("virtual", channel, CODEC.input_ids)
    link.open(required=True)
    notifier = Notifier({"NOTIFY_SOCKET": address, "WATCHDOG_USEC": "200000"})
    daemon = Daemon(cfg, Estimator(cfg), link, notifier)
    loop = threading.Thread(target=daemon.run)
    kit = InputFrames()
    received, notes = [], []
    start = time.monotonic()
    loop.start()
    try:
        k = 0
        while time.monotonic() - start < 1.5:
            notes += _datagrams(sock)
            for message in messages(kit.all(cornering_values(25.0, 40.0, k * 0.01))):
                car.send(message)
            k += 1
            while (message := car.recv(0.0)) is not None:
                received.append(message)
            time.sleep(max(0.0, start + k * 0.01 - time.monotonic()))
    finally:
        daemon.request_stop()
        loop.join(timeout=10)
    elapsed = time.monotonic() - start
    while (message := car.recv(0.0)) is not None:
        received.append(message)
    car.shutdown()
    notes += _datagrams(sock)
    assert not loop.is_alive()

    assert notes[0].startswith("READY=1\nSTATUS=mode=robust cycles=1 ")
    assert sum(n == "WATCHDOG=1" for n in notes) >= 4  # every 0.1 s for 1.5 s, on a loaded shared machine
    assert any(n.startswith("STATUS=") for n in notes[1:])
    assert notes[-1].startswith("STOPPING=1\nSTATUS=")
    stiffness = [m for m in received if m.arbitration_id == 768]
    assert len(stiffness) > 0.2 * 100 * elapsed  # it ran on the wall clock; the rate itself: the next test
    counters = [m.data[1] & 0xF for m in stiffness]
    assert all((b - a) % 16 == 1 for a, b in zip(counters, counters[1:]))
    assert all(output_crc_ok(m.arbitration_id, bytes(m.data)) for m in received)
    assert not daemon.cycle_exceptions
    last_status = ESTIMATOR.decode_message(770, [m for m in received if m.arbitration_id == 770][-1].data)
    assert last_status["TIMEOUT_MASK"] == 0 and last_status["E2E_ERRORS"] == 0


def test_the_loop_runs_at_the_configured_rate_on_absolute_deadlines():
    """On an injected clock (no wall-clock flakiness): 100 Hz means one output set at every t0 + k * 10 ms, and
    a clock that costs time per reading (cycles overrunning) skips deadlines instead of drifting or bursting."""
    for rate_hz in (100.0, 250.0):
        car = VirtualCar(config.default().with_values("estimator", rate_hz=rate_hz))
        records = car.run(300)
        period = 1.0 / rate_hz
        times = np.array([r.t for r in records])
        np.testing.assert_allclose(np.diff(times), period, rtol=0, atol=1e-9)  # sleep ends at each deadline
        assert all([fid for fid, _ in r.frames] == [768, 769, 770, 771] for r in records)
        assert (len(records) - 1) / (times[-1] - times[0]) == pytest.approx(rate_hz, rel=1e-9)
    car = VirtualCar()
    car.daemon._clock = _SlowClock(car, 0.004)  # every reading 4 ms: a cycle takes ~12 ms of a 10 ms period
    records = car.run(200)
    assert car.daemon.overruns > 50 and car.estimator.status["overruns"] == car.daemon.overruns
    assert np.all(np.diff(np.array([r.t for r in records])) > 0.0)


def test_firmware_sim_slalom_through_the_loop_tracks_the_truth():
    """Frames from firmware_sim (its own DBC encoder and E2E) through link, codec, kernels and encoder."""
    firmware_sim = pytest.importorskip("firmware_sim")
    result = firmware_sim.simulate("slalom", seed=1)
    car, records = run_simulation(result)
    assert_healthy_outputs(records)
    t = np.arange(len(records)) * car.cfg.period_s
    truth = {key: np.interp(t, result.truth["t"], result.truth[key])
             for key in ("cf_n_per_rad", "cr_n_per_rad", "beta_deg", "vx_mps")}
    outputs = np.array([r.outputs for r in records])
    assert status_of(records[-1])["E2E_ERRORS"] == 0 and status_of(records[-1])["TIMEOUT_MASK"] == 0
    np.testing.assert_allclose(outputs[100:, OUT.VX], truth["vx_mps"][100:], rtol=0.02)
    for slot, valid, key in ((OUT.CF, OUT.CF_VALID, "cf_n_per_rad"), (OUT.CR, OUT.CR_VALID, "cr_n_per_rad")):
        ok = outputs[:, valid] > 0.5
        assert ok.mean() > 0.5, key
        assert np.median(np.abs(outputs[ok, slot] / truth[key][ok] - 1.0)) < 0.10, key
    ok = outputs[:, OUT.BETA_VALID] > 0.5
    assert ok.mean() > 0.8
    beta_error_deg = np.degrees(outputs[ok, OUT.BETA]) - truth["beta_deg"][ok]
    assert np.sqrt(np.mean(beta_error_deg ** 2)) < 0.1  # [deg]; the slalom's |beta| reaches ~0.4 deg


def test_abstract_namespace_notify_socket():
    name = f"estimator-test-{os.getpid()}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind("\0" + name)
    sock.settimeout(5)
    notifier = Notifier({"NOTIFY_SOCKET": "@" + name})
    assert notifier.ready("two\nlines")
    assert sock.recv(4096) == b"READY=1\nSTATUS=two lines"
    notifier.close()
    sock.close()


def test_notifier_without_socket_is_a_no_op():
    notifier = Notifier({})
    assert not notifier.enabled and not notifier.ready("x") and notifier.watchdog_interval_s is None
    assert Notifier({"WATCHDOG_USEC": "3000000"}).watchdog_interval_s == pytest.approx(1.5)
    assert Notifier({"WATCHDOG_USEC": "3000000", "WATCHDOG_PID": "1"}).watchdog_interval_s is None


class _SlowClock:
    """A simulated clock on which every reading costs `cost` seconds: cycles longer than the period."""

    def __init__(self, car: VirtualCar, cost: float):
        self.car, self.cost = car, cost

    def __call__(self):
        self.car.t += self.cost
        return self.car.t


@pytest.mark.parametrize("cost, pings", [(0.0, True), (0.006, False)])
def test_watchdog_only_while_deadlines_are_kept(tmp_path, cost, pings):
    sock, address = notify_socket(tmp_path)
    car = VirtualCar(environ={"NOTIFY_SOCKET": address, "WATCHDOG_USEC": "100000"})
    car.daemon._clock = _SlowClock(car, cost)
    notes = []

    def traffic(cycle, t):  # read the datagrams as they come, like systemd (the socket queue holds 10)
        notes.extend(_datagrams(sock))
        return car.cornering(cycle, t)
    car.traffic = traffic
    records = car.run(200)
    notes += _datagrams(sock)
    assert notes[0].startswith("READY=1")
    watchdogs = notes.count("WATCHDOG=1")  # the simulated 200 cycles span >= 2 s: >= 20 intervals of 50 ms
    assert watchdogs >= 20 if pings else watchdogs <= 1  # slow: at most the ping after the first cycle
    last = [r for r in records if r.frames][-1]  # an overrun cycle does not sleep: frames collect later
    assert (status_of(last)["OVERRUNS"] > 50) is (not pings)
    assert car.estimator.status["overruns"] == car.daemon.overruns


@pytest.mark.parametrize("car_kind", [VirtualCar, NativeLinkCar], ids=["python-can", "native"])
def test_interface_vanishing_flags_bus_fault_and_the_loop_reconnects(car_kind):
    car = car_kind(events={150: vanish})  # the interface goes away under the open socket: recv/send now fail
    records = car.run(200)
    down = [k for k, r in enumerate(records) if not r.frames]
    assert down and down[0] >= 150 and len(down) <= 10, down  # reopened after the backoff (50 ms)
    back = down[-1] + 1
    assert status_of(records[back])["BUS_FAULT"] == 1  # reported in the first status frame after the fault
    assert status_of(records[back])["BUS_ERRORS"] >= 1
    assert status_of(records[-1])["BUS_FAULT"] == 0
    assert_healthy_outputs(records[back + 1:])
    assert car.link.faults == 1 and not car.daemon.cycle_exceptions


def test_interface_that_cannot_be_opened_keeps_the_loop_running():
    cfg = config.default()
    link = CanLink("socketcan", "nosuchcan9", CODEC.input_ids)  # no such interface (or no AF_CAN at all)
    assert not link.open()
    estimator = Estimator(cfg)
    daemon = Daemon(cfg, estimator, link, Notifier({}), clock=time.monotonic, sleep=time.sleep)
    assert daemon.run(max_cycles=5) == 0
    assert estimator.status["bus_fault"] and estimator.status["cycles"] == 5


def test_exception_in_a_cycle_is_logged_with_the_frame_and_the_loop_goes_on(caplog):
    """A frame no CAN controller can produce (a 65-bit ID from a broken driver) raises inside the cycle."""
    def traffic(cycle, t):
        frames = car.cornering(cycle, t)
        if cycle == 50:
            frames.append(can.Message(arbitration_id=2 ** 64 + 0x140, data=bytes(8), is_error_frame=True))
        return frames
    car = VirtualCar()
    car.traffic = traffic
    records = car.run(100)
    assert car.daemon.cycle_exceptions == 1
    assert "frame in cycle 50 failed (frame 0x10000000000000140 dlc=8 data=0000000000000000 extended error)" \
        in caplog.text
    assert_healthy_outputs(records)  # the cycle still ran and sent its frames
    assert status_of(records[-1])["E2E_ERRORS"] == 0 and status_of(records[-1])["TIMEOUT_MASK"] == 0


# ------------------------------------------------------------------ persistence

def test_persistence_round_trip_is_atomic_and_validated(tmp_path, caplog):
    cfg = config.default()
    path = tmp_path / "sub" / "state.json"
    learned = persistence.LearnedStiffness(41000.0, 52000.0, 4.0e6, 9.0e6)
    persistence.save(path, learned)
    assert persistence.load(path, cfg) == learned
    assert [p.name for p in path.parent.iterdir()] == ["state.json"]
    document = json.loads(path.read_text())
    document["front_stiffness_n_per_rad"] = 1.0e9  # outside the configured clamp
    path.write_text(json.dumps(document))
    assert persistence.load(path, cfg) is None
    assert "outside the configured" in caplog.text
    assert persistence.load(tmp_path / "absent.json", cfg) is None


def test_state_path_prefers_config_then_state_directory(tmp_path):
    cfg = config.default()
    assert persistence.state_path(cfg, {}) is None
    assert persistence.state_path(cfg, {"STATE_DIRECTORY": "/var/lib/estimator"}) == \
        Path("/var/lib/estimator/estimator-state.json")
    custom = cfg.with_values("estimator", state_file=str(tmp_path / "x.json"))
    assert persistence.state_path(custom, {"STATE_DIRECTORY": "/var/lib/estimator"}) == tmp_path / "x.json"


def test_restored_prior_is_on_the_bus_from_the_first_frame_with_inflated_variance(tmp_path):
    """`estimator run` in this process on a virtual channel: the first EST_STIFFNESS carries the prior."""
    state = tmp_path / "state.json"
    _prior(state, front=41000.0, rear=52000.0)  # variances 4e6, 9e6 (std 2000, 3000)
    (tmp_path / "c.toml").write_text(config.vehicle_table() + f'[estimator]\nstate_file = "{state}"\nprior_variance_inflation = 4.0\n')
    listener = can.Bus(interface="virtual", channel="restore-check")
    handlers = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)
    try:
        args = argparse.Namespace(config=str(tmp_path / "c.toml"), interface="virtual", channel="restore-check",
                                  mode=None, cycles=3)
        assert run_command.run(args) == 0
    finally:
        signal.signal(signal.SIGTERM, handlers[0])
        signal.signal(signal.SIGINT, handlers[1])
    first = None
    while (message := listener.recv(0.0)) is not None:
        if message.arbitration_id == 768 and first is None:
            first = ESTIMATOR.decode_message(768, message.data)
    listener.shutdown()
    assert first["CF"] == pytest.approx(41000.0) and first["CR"] == pytest.approx(52000.0)
    assert first["CF_STD"] == pytest.approx(math.sqrt(4.0 * 4.0e6), abs=400)  # inflated x4, 400 N/rad steps
    assert first["CR_STD"] == pytest.approx(math.sqrt(4.0 * 9.0e6), abs=400)
    assert json.loads(state.read_text())["saved_unix_s"] > 0.0  # saved again on the way out


def test_restarts_without_excitation_never_widen_the_saved_prior(tmp_path):
    """Three ignition cycles through `estimator run` with no input traffic (nothing to learn from): the saved
    std stays the first one (it used to be saved inflated, x4 variance at every restart: 64x after three)."""
    state = tmp_path / "state.json"
    _prior(state, front=41000.0, rear=52000.0)  # variances 4e6, 9e6
    (tmp_path / "c.toml").write_text(config.vehicle_table() + f'[estimator]\nstate_file = "{state}"\nprior_variance_inflation = 4.0\n')
    handlers = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)
    saved = []
    try:
        for restart in range(3):
            args = argparse.Namespace(config=str(tmp_path / "c.toml"), interface="virtual",
                                      channel=f"restart-{restart}", mode=None, cycles=5)
            assert run_command.run(args) == 0
            document = json.loads(state.read_text())
            saved.append((document["front_variance_n2_per_rad2"], document["rear_variance_n2_per_rad2"]))
    finally:
        signal.signal(signal.SIGTERM, handlers[0])
        signal.signal(signal.SIGINT, handlers[1])
    assert saved == [(4.0e6, 9.0e6)] * 3


@pytest.mark.parametrize("mode", ["robust", "paper", "coupled"])
def test_restarts_with_straight_driving_never_widen_the_saved_prior(mode):
    """Restore (inflated x4 in the filters) -> 3 s of straight driving (no excitation) -> save, three times."""
    cfg = config.default().with_mode(mode)
    learned = (41000.0, 52000.0, 4.0e6, 9.0e6)
    stds = []
    for _ in range(3):
        car = VirtualCar(cfg)
        car.estimator.restore(*learned, inflation=cfg.estimator.prior_variance_inflation)
        car.traffic = lambda cycle, t, car=car: messages(car.kit.all(straight_values(25.0)))
        car.run(300)
        learned = car.estimator.learned_stiffness()
        stds.append((math.sqrt(learned[2]), math.sqrt(learned[3])))
    assert all(f <= 2000.0 * 1.0001 and r <= 3000.0 * 1.0001 for f, r in stds), stds


def test_sigterm_on_a_real_subprocess_exits_0_after_stopping_and_saving(tmp_path):
    sock, address = notify_socket(tmp_path)
    state_dir = tmp_path / "state"
    state_dir.mkdir()
    _prior(state_dir / "estimator-state.json")
    process = _estimator("run", "--interface", "virtual", "--channel", "sigterm-real",
                         env={"NOTIFY_SOCKET": address, "WATCHDOG_USEC": "400000",
                              "STATE_DIRECTORY": str(state_dir)})
    notes = wait_for(sock, "READY=1")
    notes += wait_for(sock, "WATCHDOG=1")
    process.send_signal(signal.SIGTERM)
    _, stderr = process.communicate(timeout=60)
    notes += wait_for(sock, "STOPPING=1")
    assert process.returncode == 0, stderr
    assert notes[0].startswith("READY=1\nSTATUS=mode=robust")
    assert json.loads((state_dir / "estimator-state.json").read_text())["saved_unix_s"] > 0.0
    assert "stopping after" in stderr and "Traceback" not in stderr


def test_unknown_interface_is_an_error_exit_1():
    process = _estimator("run", "--interface", "no-such-interface", "--channel", "x")
    _, stderr = process.communicate(timeout=120)
    assert process.returncode == 1
    lines = stderr.strip().splitlines()
    assert lines[-1].startswith("estimator: error: cannot open CAN interface no-such-interface:x")
    assert "Traceback" not in stderr


# ------------------------------------------------------------------ send errors (issue 14 item 2)

class _FailingSendBus(VirtualBus):
    """python-can's virtual bus whose send raises `error` on the cycles in `failing` (a driver misbehaving)."""

    def __init__(self, channel, car, failing, error):
        super().__init__(channel=channel)
        self.car, self.failing, self.error = car, failing, error

    def send(self, msg, timeout=None):
        if self.car.cycle in self.failing:
            raise self.error
        super().send(msg, timeout)


def _with_failing_send(failing, error):
    def install(car):
        car.link._bus.shutdown()
        car.link._bus = _FailingSendBus(car.link.channel, car, failing, error)
    return install


def test_an_unexpected_exception_from_send_is_logged_and_the_loop_goes_on(caplog):
    car = VirtualCar(events={20: _with_failing_send(range(50, 53), RuntimeError("driver bug"))})
    records = car.run(100)  # before the fix the RuntimeError ended Daemon.run at cycle 50
    assert len(records) == 100 and car.daemon.cycles == 100
    assert car.daemon.cycle_exceptions == 3
    assert "send in cycle 50 failed (no single frame)" in caplog.text and "RuntimeError: driver bug" in caplog.text
    assert [k for k, r in enumerate(records) if not r.frames] == [50, 51, 52]
    assert_healthy_outputs(records[53:])


def test_send_errors_are_classified_by_errno_not_by_message_text():
    import errno as errno_module
    # a full transmit queue (ENOBUFS) drops that cycle's frames and keeps the interface
    full = can.CanOperationError("Failed to transmit: No buffer space available", errno_module.ENOBUFS)
    car = VirtualCar(events={20: _with_failing_send({50}, full)})
    car.run(100)
    assert car.link.send_drops == 1 and car.link.faults == 0
    # an error without an errno is an interface fault, whatever its text says (it used to be a drop)
    vague = can.CanOperationError("Transmit buffer full")
    car = VirtualCar(events={20: _with_failing_send({50}, vague)})
    records = car.run(100)
    assert car.link.send_drops == 0 and car.link.faults == 1
    back = next(k for k, r in enumerate(records) if k > 50 and r.frames)
    assert status_of(records[back])["BUS_FAULT"] == 1
    # ENETDOWN is a fault too (reconnect with backoff)
    down = can.CanOperationError("Failed to transmit: Network is down", errno_module.ENETDOWN)
    car = VirtualCar(events={20: _with_failing_send({50}, down)})
    car.run(100)
    assert car.link.send_drops == 0 and car.link.faults == 1


# ------------------------------------------------------------------ no CAN in the kernel (issue 14 item 15)

def _kernel_has_can() -> bool:
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
        return True
    except OSError:
        return False


NO_CAN_MESSAGE = ("cannot open CAN interface socketcan:can0: this kernel has no CAN support (errno 97, address "
                  "family AF_CAN not supported): load it with `sudo modprobe -a can can_raw` (a real interface "
                  "also needs its driver); to try without hardware: `sudo modprobe vcan && sudo ip link add dev "
                  "vcan0 type vcan && sudo ip link set up vcan0`, then --channel vcan0")


@pytest.mark.skipif(_kernel_has_can(), reason="this kernel has CAN: errno 97 cannot happen")
def test_a_kernel_without_can_is_explained_and_ready_is_never_claimed(tmp_path):
    from estimator.errors import BusError
    link = CanLink("socketcan", "can0", CODEC.input_ids)
    with pytest.raises(BusError) as raised:
        link.open(required=True)
    assert str(raised.value) == NO_CAN_MESSAGE
    sock, address = notify_socket(tmp_path)
    cfg = config.default()
    daemon = Daemon(cfg, Estimator(cfg), link, Notifier({"NOTIFY_SOCKET": address}))
    assert daemon.run(max_cycles=30) == 0  # keeps retrying (right on a car), never crashes
    notes = _datagrams(sock)
    assert not any(n.startswith("READY=1") for n in notes), notes
    assert notes[0].startswith(f"STATUS=not ready: {NO_CAN_MESSAGE}; mode=robust cycles=1 ")
    assert notes[-1].startswith("STOPPING=1")


@pytest.mark.parametrize("car_kind", [VirtualCar, NativeLinkCar], ids=["python-can", "native"])
def test_ready_only_after_a_cycle_reached_an_open_bus(tmp_path, car_kind):
    """The bus is gone at start (the first drain fails); READY=1 comes after the reconnect, not before."""
    sock, address = notify_socket(tmp_path)
    car = car_kind(environ={"NOTIFY_SOCKET": address}, events={0: vanish})
    records = car.run(40)
    notes = _datagrams(sock)
    first_sent = next(k for k, r in enumerate(records) if r.frames)
    assert first_sent > 1  # cycles ran with the bus down (the kernel stepped) before the reconnect
    ready = [n for n in notes if n.startswith("READY=1")]
    assert len(ready) == 1 and f" cycles={first_sent + 1} " in ready[0], (first_sent, ready)
    where = "socketcan:loopback" if car.link.native else "virtual:virtualcar-"
    assert notes[0].startswith(f"STATUS=not ready: receive on {where}")


# ------------------------------------------------------------------ live = replay (issue 14 item 3)

def _phased_log(t0: float, seconds: float):
    """Input frames at their DBC cycle times, each message on its own phase with +-0.5 ms jitter, and three
    STEERING frames lost in a row: (timestamp, id, data) sorted by time."""
    rng = np.random.default_rng(3)
    kit = InputFrames()
    frames = []
    names = list(InputFrames().counters)
    for m, name in enumerate(names):
        period = float(CODEC.input_cycle_s[m])
        phase = period * (0.3 + 0.6 * m / len(names))
        for j in range(int(seconds / period)):
            t = t0 + phase + j * period + rng.uniform(-0.0005, 0.0005)
            fid, data = kit.frame(name, cornering_values(25.0, 40.0, t - t0)[name])
            if name == "STEERING" and 100 <= j < 103:
                continue  # lost on the bus (their counter values were used up by the sender)
            frames.append((t, fid, data))
    frames.sort(key=lambda f: f[0])
    return frames


def test_live_and_replay_stamp_frames_alike_and_send_the_same_payloads():
    """The same frames once live on the virtual bus (their receive timestamps on the bus, python-can's
    msg.timestamp) and once through run_log: identical EST_* payloads, cycle by cycle. Before, live frames
    were stamped with the cycle's time, so ages, timeouts and counter resync differed from the replay."""
    cfg = config.default()
    t0 = 1000.0
    log = _phased_log(t0, 3.0)
    car = VirtualCar(cfg)
    channel = car.link.channel
    car.car.shutdown()
    car.car = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)  # stamps kept as sent
    car.link.close()
    car.link = car.daemon.link = CanLink("virtual", channel, CODEC.input_ids, clock=car.clock,
                                         wall_clock=car.clock)  # the bus stamps on the simulated clock
    car.link.open(required=True)
    car.t = log[0][0]  # the replay's cycles run at the first frame's time + k * period: so do the live ones
    position = [0]

    def traffic(cycle, t):
        out = []
        while position[0] < len(log) and log[position[0]][0] <= t + 1e-9:
            stamp, fid, data = log[position[0]]
            out.append(can.Message(timestamp=stamp, arbitration_id=fid, data=data, is_extended_id=False))
            position[0] += 1
        return out
    car.traffic = traffic
    cycles = 290
    records = car.run(cycles)
    live = [b"".join(data for _, data in r.frames) for r in records]
    _, _, out_data, _ = Estimator(cfg).run_log(np.array([f[0] for f in log]), np.array([f[1] for f in log]),
                                              np.array([len(f[2]) for f in log]),
                                              np.array([np.frombuffer(f[2], dtype=np.uint8) for f in log]))
    replayed = [out_data[4 * k:4 * k + 4].tobytes() for k in range(cycles)]
    timeouts = [status_of(r)["TIMEOUT_MASK"] for r in records]
    assert timeouts[1] == 0 and any(timeouts[100:110]), "the lost STEERING frames time out"  # 0: not all in yet
    differing = [k for k in range(cycles) if live[k] != replayed[k]]
    assert not differing, differing[:10]
