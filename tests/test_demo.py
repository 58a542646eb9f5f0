"""`estimator demo --fast`: firmware_sim and the daemon loop on one virtual bus, all output files."""
import json

import cantools
import numpy as np
import pytest

from estimator import logio, metrics
from estimator.cli import main
from estimator.dbc import ESTIMATOR_DBC, VEHICLE_DBC


@pytest.fixture(scope="module")
def demo_out(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo") / "demo-out"
    assert main(["demo", "--fast", "--out", str(out)]) == 0
    return out


def test_demo_writes_all_its_files(demo_out):
    for name in ("bus.log", "truth.csv", "report.json", "plot.png"):
        assert (demo_out / name).stat().st_size > 0, name
    assert (demo_out / "plot.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_bus_log_holds_inputs_and_outputs_on_the_scenario_clock(demo_out):
    frames = logio.read_log(demo_out / "bus.log")
    assert not frames.problems
    inputs = {m.frame_id for m in cantools.database.load_file(str(VEHICLE_DBC)).messages}
    outputs = {m.frame_id for m in cantools.database.load_file(str(ESTIMATOR_DBC)).messages}
    seen = set(frames.ids.tolist())
    assert inputs <= seen and outputs <= seen
    assert np.all(np.diff(frames.timestamps) >= 0.0)
    truth = metrics.load_truth(demo_out / "truth.csv")
    assert frames.timestamps[0] >= 0.0 and frames.timestamps[-1] <= truth["t"][-1] + 0.5
    # every EST_* frame carries a valid E2E counter sequence
    for frame_id in outputs:
        counters = frames.data[frames.ids == frame_id][:, 1] & 0x0F
        assert np.array_equal(counters, np.arange(counters.size) % 16)


def test_report_has_the_metrics_of_the_road_change(demo_out):
    report = json.loads((demo_out / "report.json").read_text())
    assert report["scenario"] == "road_change" and report["realtime"] is False and report["mode"] == "robust"
    assert report["cycles"] > 1000 and report["cycle_exceptions"] == 0 and report["status"]["e2e_errors"] == 0
    m = report["metrics"]
    assert len(m["stiffness_changes_s"]) == 1  # dry -> wet
    assert m["beta"]["rms_deg"] is not None and m["cf"]["bias_pct"] is not None
    assert {c["event"] for c in m["convergence"]} == {"start", "change"}


@pytest.mark.parametrize("argv, message", [
    (["--out", "/proc/x"], "estimator demo: error: --out /proc/x: cannot write there"),
    (["--scenario", "nosuch"], "estimator demo: error: --scenario nosuch: unknown scenario (choices: constant_radius,"),
    (["--speed", "-5"], "speed -5.0 km/h outside 3.6..360 km/h"),
])
def test_bad_demo_arguments_exit_2_with_one_line(tmp_path, argv, message):
    """issue 14 item 14: each used to end in a traceback and exit 1."""
    import subprocess
    import sys

    out = [] if "--out" in argv else ["--out", str(tmp_path / "never")]
    result = subprocess.run([sys.executable, "-m", "estimator", "demo", "--fast", *out, *argv],
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], result.stderr
    assert not (tmp_path / "never").exists()  # refused before anything was written


def test_demo_scenario_list_is_firmware_sims():
    from firmware_sim.scenarios import REGISTRY

    from estimator.commands import demo

    assert demo.SCENARIOS == tuple(sorted(REGISTRY))


def test_live_view_gives_every_figure_its_unit():
    """issue 14 item 16: the beta raw row's std had no unit."""
    from types import SimpleNamespace

    from rich.console import Console

    from estimator import config, demo
    from estimator.kernels.slots import N_OUTPUTS, OUT

    outputs = np.zeros(N_OUTPUTS)
    outputs[OUT.BETA_STD] = np.radians(0.25)
    estimator = SimpleNamespace(outputs=outputs, config=config.default(),
                                status={"accepted_frames": 0, "e2e_errors": 0, "timeout_mask": 0})
    truth = {k: np.zeros(2) for k in ("beta_deg", "cf_n_per_rad", "cr_n_per_rad", "mu")} | {"t": np.array([0.0, 1.0])}
    state = {"sim_time": lambda: 0.5, "duration": 1.0, "title": "t", "fast": True}
    console = Console(width=200, record=True)
    console.print(demo._view(state, truth, SimpleNamespace(cycles=0, overruns=0), estimator))
    (row,) = [line for line in console.export_text().splitlines() if "beta raw" in line]
    assert "std 0.250 deg" in row


# ---------------------------------------------------------------- the daemon's link as `estimator run` builds it

def test_the_demos_daemon_flags_another_node_sending_on_an_output_id(tmp_path):
    """The demo's link passes the EST_* IDs beside the inputs (build_link), so a node sending on EST_STATUS
    while the demo runs reaches the foreign-output check (issue 12); with the inputs alone it saw nothing."""
    import io
    import threading

    import can
    from rich.console import Console

    from estimator import demo

    stop = threading.Event()

    def spoof():  # another node on the demo's virtual channel, on EST_STATUS every 5 ms of wall time
        bus = can.Bus(interface="virtual", channel=demo.CHANNEL)
        while not stop.wait(0.005):
            bus.send(can.Message(arbitration_id=0x302, data=bytes(8), is_extended_id=False))
        bus.shutdown()
    thread = threading.Thread(target=spoof, daemon=True)
    thread.start()
    try:
        report = demo.run_demo(scenario="lane_change", fast=True, out=tmp_path / "out",
                               console=Console(file=io.StringIO()))
    finally:
        stop.set()
        thread.join()
    assert report["status"]["foreign_output_frames"] > 0, report["status"]
    assert report["status"]["unknown_frames"] == 0  # none of them was ignored as a stranger's ID


def test_the_loop_harness_flags_another_node_sending_on_an_output_id():
    """tests/loopkit.py builds the daemon's link as `estimator run` does: one foreign EST_DIAG frame in cycle
    20 is counted and raises EST_DIAG's INTRUSION_OUTPUT_MASK bit of EST_DIAG in the frames the daemon sends."""
    from estimator import config
    from estimator.codec import OUTPUT_MESSAGES
    from loopkit import VirtualCar, messages

    car = VirtualCar(config.default().with_mode("paper"))
    clean = car.traffic
    car.traffic = lambda cycle, t: (messages([(0x303, bytes(8))]) if cycle == 20 else []) + clean(cycle, t)
    records = car.run(60)
    diag_bit = 1 << OUTPUT_MESSAGES.index("EST_DIAG")
    flagged = [k for k, r in enumerate(records) if int(r.decoded["EST_DIAG"]["INTRUSION_OUTPUT_MASK"]) & diag_bit]
    assert records[-1].status["foreign_output_frames"] == 1
    assert flagged == list(range(20, 60)), flagged  # from that cycle on (the 1 s hold outlasts the run)
