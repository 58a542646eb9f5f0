"""firmware-sim CLI and the live sender, run in-process (and cantools decode as a subprocess)."""
from __future__ import annotations

import csv
import subprocess
import sys
import threading
from pathlib import Path

import can
import pytest

from firmware_sim import REGISTRY, run_live, simulate
from firmware_sim.cli import _LazyBar, bench, main
from firmware_sim.testdata import DATASETS

ROOT = Path(__file__).resolve().parent.parent
DATA = Path(__file__).resolve().parent / "data"


def test_list_shows_every_scenario(capsys):
    assert main(["list"]) == 0
    out = capsys.readouterr().out
    for name, sc in REGISTRY.items():
        assert name in out and sc.description in out
    for required in ("lane_change", "step_steer", "sine_with_dwell", "slalom", "straight_cruise",
                     "constant_radius", "road_change", "mu_split", "paper_case"):
        assert required in REGISTRY


def test_record_writes_a_log_cantools_decodes_and_a_truth_csv(tmp_path):
    log, truth = tmp_path / "run.log", tmp_path / "run.csv"
    rc = main(["record", "--scenario", "lane_change", "--speed", "60", "--seed", "3", "--duration", "2.5",
               "--param", "ay_peak=4", "--fault", "bad_crc:IMU:1-1.2", "--output", str(log), "--truth", str(truth)])
    assert rc == 0
    lines = log.read_text().splitlines()
    assert len(lines) == 2500 and lines[0].startswith("(0.")
    proc = subprocess.run([sys.executable, "-m", "cantools", "decode", str(ROOT / "dbc" / "vehicle.dbc")],
                          input=log.read_text(), capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    decoded = [ln for ln in proc.stdout.splitlines() if ln.startswith("(")]
    assert len(decoded) == len(lines)
    assert all(ln.rstrip().endswith("::") for ln in decoded)  # every frame decoded to a message
    with open(truth) as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 250
    for col in ("t", "beta_deg", "yaw_rate_deg_s", "vx_mps", "cf_n_per_rad", "cr_n_per_rad", "mu",
                "fx_fl_n", "fy_rr_n", "fz_rl_n", "alpha_fr_rad"):
        assert col in rows[0]
    assert float(rows[100]["t"]) == pytest.approx(1.0)


def test_record_bad_scenario_is_a_clean_error(tmp_path, capsys):
    assert main(["record", "--scenario", "nope", "--output", str(tmp_path / "x.log")]) == 2
    assert "unknown scenario 'nope'" in capsys.readouterr().err


def test_run_sends_on_a_virtual_bus():
    channel = "firmware_sim_cli_test"
    with can.Bus(interface="virtual", channel=channel, receive_own_messages=False) as rx:
        assert main(["run", "--interface", "virtual", "--channel", channel, "--scenario", "lane_change",
                     "--duration", "0.5", "--fast"]) == 0
        got = []
        while (msg := rx.recv(timeout=0.2)) is not None:
            got.append(msg)
    assert len(got) == 500
    assert {m.arbitration_id for m in got} == {0x110, 0x111, 0x112, 0x113, 0x120, 0x121, 0x122, 0x123, 0x130, 0x140}


def test_run_live_realtime_and_stop():
    res = simulate("lane_change", duration_s=0.3)
    channel = "firmware_sim_live_test"
    with can.Bus(interface="virtual", channel=channel) as tx, can.Bus(interface="virtual", channel=channel) as rx:
        assert run_live(tx, res, realtime=True) == len(res.frames)
        stop = threading.Event()
        stop.set()
        assert run_live(tx, res, realtime=True, stop=stop) == 0
        assert run_live(tx, res, realtime=False, stop=lambda: False) == len(res.frames)
        n = 0
        while rx.recv(timeout=0.1) is not None:
            n += 1
    assert n == 2 * len(res.frames)


def test_make_test_data_reproduces_the_shipped_files(tmp_path):
    assert main(["make-test-data", str(tmp_path), "--only", "lane_change_90"]) == 0
    for suffix in (".log", ".truth.csv"):
        assert (tmp_path / f"lane_change_90{suffix}").read_bytes() == (DATA / f"lane_change_90{suffix}").read_bytes()
    shipped = {p.name for p in DATA.iterdir() if p.suffix in (".log", ".csv")}
    assert shipped == {f"{stem}{sfx}" for stem in DATASETS for sfx in (".log", ".truth.csv")}
    assert sum((DATA / name).stat().st_size for name in shipped) < 3_000_000


def test_bench_reports_the_figure():
    figures = bench(duration_s=2.0)
    assert figures["frames"] == 2000 and figures["record_s"] > 0


def test_progress_bar_appears_only_after_a_second():
    bar = _LazyBar("x")
    bar(0.5)
    assert bar.bar is None
    bar.start -= 2.0
    bar(0.6)
    assert bar.bar is not None
    bar(1.0)
    bar.close()


@pytest.mark.skipif(__import__("shutil").which("log2asc") is None, reason="can-utils not installed")
def test_can_utils_parses_every_frame_of_a_shipped_log():
    """log2asc shares canplayer's candump -L parser: every line must come out as a frame."""
    path = DATA / "lane_change_90.log"
    proc = subprocess.run(["log2asc", "-I", str(path), "vcan0"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    frames = [ln for ln in proc.stdout.splitlines() if " Rx " in ln]
    assert len(frames) == len(path.read_text().splitlines())


def test_every_subcommand_has_a_description_and_fault_lists_its_kinds_and_ecus():
    """issue 14 item 16."""
    import cantools

    from firmware_sim.cli import FAULT_ECUS, build_parser
    from firmware_sim.faults import KINDS

    parser = build_parser()
    (action,) = parser._subparsers._group_actions
    for name, sub in action.choices.items():
        assert sub.description and len(sub.description) > 20, name
    dbc = cantools.database.load_file(str(ROOT / "dbc" / "vehicle.dbc"))
    assert sorted(FAULT_ECUS) == sorted(m.name for m in dbc.messages)
    for name in ("record", "run"):
        (fault,) = [a for a in action.choices[name]._actions if a.dest == "fault"]
        assert all(kind in fault.help for kind in KINDS) and all(ecu in fault.help for ecu in FAULT_ECUS)
