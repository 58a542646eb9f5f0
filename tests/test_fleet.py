"""`estimator fleet`: every log through the replay path on Dask, byte-identical EST_* payloads, failed rows for bad
logs, reruns that skip complete tables, `--scheduler`, and a worker killed in the middle of writing a table.

The corpus is four shipped firmware_sim recordings (tests/data, 4.3-8.7 s each) in two vehicle folders, and five
logs that cannot be used. One LocalCluster with 2 worker processes serves the module.
"""
from __future__ import annotations

import os
import shutil
import signal
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("distributed")
pq = pytest.importorskip("pyarrow.parquet")

from distributed.diagnostics.plugin import WorkerPlugin  # noqa: E402

from estimator import cli, config, fleet, logio  # noqa: E402
from estimator.replay import replay  # noqa: E402

DATA = Path(__file__).resolve().parent / "data"
GOOD = {"carA/lane_change_60.log": "lane_change_60", "carA/lane_change_90.log": "lane_change_90",
        "carB/lane_change_150.log": "lane_change_150", "carB/road_change_90.log": "road_change_90"}  # below corpus/
BAD = {
    "carA/empty.log": "no CAN frame",
    "carB/corrupt.log": "no CAN frame",
    "carB/notes.blf": ".blf",
    "carB/wrong_dbc.log": "accepted",  # no input frame accepted (replay says so itself, or the fleet does)
}
UNKNOWN_FORMAT = "extra/trace.xyz"  # named on the command line: a folder search would not pick it up
OUTPUT_IDS = (0x300, 0x301, 0x302, 0x303)
PAYLOADS = {0x300: "stiffness_payload", 0x301: "sideslip_payload", 0x302: "status_payload",
            0x303: "diag_payload"}


@pytest.fixture(scope="module")
def corpus(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("fleet") / "corpus"
    for relative, stem in GOOD.items():
        target = root / relative
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(DATA / f"{stem}.log", target)
        if stem in ("lane_change_60", "lane_change_150"):  # truth beside two of them
            shutil.copyfile(DATA / f"{stem}.truth.csv", target.with_name(f"{stem}.truth.csv"))
    (root / "carA/empty.log").write_bytes(b"")
    (root / "carB/corrupt.log").write_bytes(np.random.default_rng(7).integers(0, 256, 4000, dtype=np.uint8)
                                            .tobytes())
    (root / "carB/notes.blf").write_text("this is not a BLF file\n")
    lines = (DATA / "lane_change_90.log").read_text().splitlines()[:600]  # IDs no vehicle.dbc knows
    (root / "carB/wrong_dbc.log").write_text("".join(line.replace(" 1", " 6", 1) + "\n" for line in lines))
    (root / UNKNOWN_FORMAT).parent.mkdir()
    (root / UNKNOWN_FORMAT).write_text("(0.0) vcan0 123#00\n")
    for k, relative in enumerate(sorted(GOOD)):  # start times one week apart (the trend plot's x axis)
        stamp = 1_700_000_000 + k * 7 * 86400
        os.utime(root / relative, (stamp, stamp))
    return root


@pytest.fixture(scope="module")
def reference(corpus, tmp_path_factory) -> dict[str, dict[int, np.ndarray]]:
    """Every good log through `estimator replay`'s function, its output log read back: id -> payloads."""
    out = tmp_path_factory.mktemp("replay")
    payloads = {}
    for relative in GOOD:
        target = out / relative.replace("/", "_")
        replay(corpus / relative, config.default(), output=target, progress=False)
        frames = logio.read_log(target)
        payloads[relative] = {i: frames.data[frames.ids == i] for i in OUTPUT_IDS}
    return payloads


@pytest.fixture(scope="module")
def cluster():
    from distributed import LocalCluster

    fleet.warm_kernels()
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as local:
        yield local


def fleet_cli(*args) -> int:
    return cli.main(["fleet", *map(str, args), "--no-progress"])


def rows_of(out: Path) -> dict[str, dict]:
    """Summary rows by log name, 'corpus/' taken off the front."""
    return {row["log"].removeprefix("corpus/"): row for row in pq.read_table(out / "summary.parquet").to_pylist()}


def assert_tables_equal_replay(out: Path, reference) -> None:
    for relative, expected in reference.items():
        table = pq.read_table(fleet.table_path(out, f"corpus/{relative}")).to_pydict()
        for frame_id, column in PAYLOADS.items():
            got = np.frombuffer(b"".join(table[column]), dtype=np.uint8).reshape(-1, 8)
            assert got.shape == expected[frame_id].shape, (relative, column)
            assert np.array_equal(got, expected[frame_id]), (relative, column)


def test_local_cluster_with_two_workers_equals_replay_byte_for_byte(corpus, reference, tmp_path, capsys):
    out = tmp_path / "out"
    assert fleet_cli(corpus, corpus / UNKNOWN_FORMAT, "--out", out, "--workers", 2) == 1  # bad logs -> exit 1
    assert_tables_equal_replay(out, reference)
    rows = rows_of(out)
    assert {k for k, r in rows.items() if r["status"] == "ok"} == set(GOOD)
    for relative, needle in BAD.items():
        assert rows[relative]["status"] == "failed" and needle in rows[relative]["error"], rows[relative]
        assert "\n" not in rows[relative]["error"]
        assert not fleet.table_path(out, f"corpus/{relative}").exists()
    assert rows["trace.xyz"]["status"] == "failed" and "unknown log format" in rows["trace.xyz"]["error"]
    assert len(rows) == len(GOOD) + len(BAD) + 1
    assert len({row["worker"] for row in rows.values()}) == 2  # both workers took logs
    ok = rows["carA/lane_change_60.log"]
    assert ok["vehicle"] == "carA" and ok["cycles"] > 400 and ok["beta_rms_deg"] is not None
    assert ok["start_time_source"] == "file mtime" and rows["carA/lane_change_90.log"]["truth"] is None
    assert 0.0 <= ok["converged_fraction"] <= 1.0 and ok["cf_std_n_per_rad"] > 0
    markdown = (out / "summary.md").read_text()
    assert "## Failed" in markdown and "corpus/carB/corrupt.log" in markdown and "trace.xyz" in markdown
    assert sorted(p.name for p in (out / "trends").glob("*.png")) == ["carA.png", "carB.png"]
    printed = capsys.readouterr()
    assert "4 ok, 5 failed" in printed.out and "failed: corpus/carB/wrong_dbc.log: no" in printed.err


def test_the_table_holds_the_decoded_signals_of_each_cycle(corpus, cluster, tmp_path):
    out = tmp_path / "out"
    assert fleet_cli(corpus / "carA", "--out", out, "--scheduler", cluster.scheduler_address, "--no-plots",
                     "--every", 2) == 1  # carA/empty.log fails
    table = pq.read_table(fleet.table_path(out, "carA/lane_change_60.log")).to_pydict()
    import cantools

    from estimator.dbc import ESTIMATOR_DBC

    # the table's numpy decode against cantools, frame by frame: every signal of every EST_* message, every row
    messages = cantools.database.load_file(str(ESTIMATOR_DBC)).messages
    assert {m.name for m in messages} == {"EST_STIFFNESS", "EST_SIDESLIP", "EST_STATUS", "EST_DIAG"}
    checked = 0
    for message in messages:
        short = message.name.removeprefix("EST_").lower()
        for k, payload in enumerate(table[f"{short}_payload"]):
            for name, value in message.decode(payload, decode_choices=False, scaling=True).items():
                got = table[f"{short}_{name.lower()}"][k]
                assert got == pytest.approx(value, rel=1e-12, abs=1e-12), (message.name, name, k, got, value)
                checked += 1
    assert checked == len(table["t"]) * sum(len(m.signals) for m in messages)
    assert len({tuple(v) for v in zip(table["sideslip_beta"], table["stiffness_cf"])}) > 100  # not constant
    assert np.allclose(np.diff(table["t"]), 0.02)  # --every 2 at 100 Hz
    row = fleet.read_meta(fleet.table_path(out, "carA/lane_change_60.log"))["row"]
    assert len(table["t"]) == (row["cycles"] + 1) // 2


def test_scheduler_address_gives_the_same_results_and_a_rerun_skips_complete_logs(corpus, reference, cluster,
                                                                                    tmp_path):
    out = tmp_path / "out"
    assert fleet_cli(corpus, "--out", out, "--scheduler", cluster.scheduler_address) == 1
    assert_tables_equal_replay(out, reference)
    first = rows_of(out)
    stamps = {r: fleet.table_path(out, f"corpus/{r}").stat().st_mtime_ns for r in GOOD}
    result = fleet.run_fleet([corpus], out, scheduler=cluster.scheduler_address, plots=False)
    assert result.skipped == len(GOOD) and result.ran == len(BAD)  # only the failed logs are tried again
    assert {r: fleet.table_path(out, f"corpus/{r}").stat().st_mtime_ns for r in GOOD} == stamps
    again = rows_of(out)
    for relative in GOOD:
        assert again[relative]["skipped"] and again[relative]["cf_n_per_rad"] == first[relative]["cf_n_per_rad"]
    forced = fleet.run_fleet([corpus], out, scheduler=cluster.scheduler_address, plots=False, force=True)
    assert forced.skipped == 0 and forced.ran == len(GOOD) + len(BAD)
    assert all(fleet.table_path(out, f"corpus/{r}").stat().st_mtime_ns != stamps[r] for r in GOOD)
    assert_tables_equal_replay(out, reference)
    os.utime(corpus / "carA/lane_change_90.log")  # a changed input is not complete any more
    try:
        changed = fleet.run_fleet([corpus], out, scheduler=cluster.scheduler_address, plots=False)
        assert changed.skipped == len(GOOD) - 1 and changed.ran == len(BAD) + 1
    finally:
        os.utime(corpus / "carA/lane_change_90.log", (1_700_000_000 + 7 * 86400,) * 2)


def test_workers_are_warmed_once_from_numbas_cache_without_compiling(cluster):
    from distributed import Client

    def kernel_cache_stats():
        from estimator.core import log_kernel

        kernels = (log_kernel, fleet.decode_kernel)
        return (os.getpid(), min(sum(k.stats.cache_hits.values()) for k in kernels),
                max(sum(k.stats.cache_misses.values()) for k in kernels))

    with Client(cluster) as client:
        warm = fleet.warm_workers(client)
        stats = list(client.run(kernel_cache_stats).values())
    assert sorted(int(w["worker"].rsplit(":", 1)[1]) for w in warm) == sorted(pid for pid, _, _ in stats)
    assert all(w["import_s"] >= 0 and w["kernels_s"] > 0 and w["ready_s"] > 0 for w in warm)
    assert all(hits >= 1 and misses == 0 for _, hits, misses in stats), stats  # loaded, never compiled


def test_a_client_warms_each_worker_once_and_a_restarted_worker_again(corpus, cluster, tmp_path):
    """The warm-up broadcast reaches only workers this client has not warmed: none in a run on warm workers, the
    new process of a restarted worker, and every worker again for another client."""
    from distributed import Client

    with Client(cluster) as client:
        assert len(fleet.warm_workers(client)) == 2
        assert fleet.warm_workers(client) == []
        result = fleet.run_fleet([corpus / "carA"], tmp_path / "out", client=client, plots=False, report=None)
        assert result.warmup == [] and result.ran == len(result.rows)
        restarted = sorted(client.scheduler_info()["workers"])[0]
        client.restart_workers([restarted])
        again = fleet.warm_workers(client)
        assert len(again) == 1 and again[0]["kernels_s"] > 0
        assert again[0]["worker"] not in {row["worker"] for row in result.rows if row["status"] == "ok"}
    with Client(cluster) as other:
        assert len(fleet.warm_workers(other)) == 2


def test_the_embedded_cluster_is_light_and_logs_can_be_kept_on_one_of_its_workers(corpus, reference, tmp_path):
    """local_cluster's workers run with the profiler off and slow monitors; submit=workers=[one] (what the bench's
    1-worker run does on its 2-worker cluster) runs every log on that worker, with the same outputs."""
    import dask
    from distributed import Client

    def settings():
        return os.getpid(), {key: dask.config.get(key) for key in fleet.LIGHT_CLUSTER}

    with fleet.local_cluster(2, 1, dashboard_address=None) as local, Client(local) as client:
        seen = client.run(settings)
        assert len(seen) == 2 and all(values == fleet.LIGHT_CLUSTER for _, values in seen.values()), seen
        address = sorted(seen)[0]
        result = fleet.run_fleet([corpus], tmp_path / "out", client=client, plots=False, report=None,
                                 submit={"workers": [address]})
    ok = [row for row in result.rows if row["status"] == "ok"]
    assert len(ok) == len(GOOD)
    assert {int(row["worker"].rsplit(":", 1)[1]) for row in ok} == {seen[address][0]}
    assert_tables_equal_replay(tmp_path / "out", reference)


def test_vehicle_map_gives_each_folder_its_config(corpus, cluster, tmp_path):
    def write_config(path: Path, mode: str) -> None:
        path.write_text(config.vehicle_table() + f'[estimator]\nmode = "{mode}"\n')

    write_config(tmp_path / "a.toml", "robust")
    write_config(tmp_path / "b.toml", "paper")
    (tmp_path / "map.toml").write_text('[vehicles.alpha]\nmatch = ["carA"]\nconfig = "a.toml"\n\n'
                                       '[vehicles.bravo]\nmatch = ["carB/lane_*"]\nconfig = "b.toml"\n')
    out = tmp_path / "out"
    assert fleet_cli(corpus, "--out", out, "--vehicles", tmp_path / "map.toml", "--scheduler",
                     cluster.scheduler_address, "--no-plots") == 1
    rows = rows_of(out)
    assert rows["carA/lane_change_60.log"]["vehicle"] == "alpha" and rows["carA/lane_change_60.log"]["mode"] == "robust"
    assert rows["carB/lane_change_150.log"]["vehicle"] == "bravo" and rows["carB/lane_change_150.log"]["mode"] == "paper"
    modes = pq.read_table(fleet.table_path(out, "corpus/carB/lane_change_150.log")).column("status_mode")
    assert set(modes.to_pylist()) == {0}  # EST_STATUS MODE 0 = paper
    assert rows["carB/road_change_90.log"]["status"] == "failed"
    assert "no [vehicles] entry" in rows["carB/road_change_90.log"]["error"]


def test_signal_tables_take_the_replay_signals_path(cluster, tmp_path):
    import gzip

    from estimator.replay import replay_signals

    real = DATA / "real"
    rows = gzip.open(real / "stanford_dev.csv.gz", "rt").read().splitlines()[:2001]  # 20 s of the drive
    tables = tmp_path / "tables"
    tables.mkdir()
    (tables / "run.csv").write_text("\n".join(rows) + "\n")
    out = tmp_path / "out"
    assert fleet_cli(tables, "--out", out, "--signals-map", real / "stanford_map.toml", "--config",
                     real / "stanford.toml", "--scheduler", cluster.scheduler_address, "--no-plots") == 0
    replay_signals(tables / "run.csv", real / "stanford_map.toml", config.load(real / "stanford.toml"),
                   output=tmp_path / "reference.log")
    frames = logio.read_log(tmp_path / "reference.log")
    table = pq.read_table(fleet.table_path(out, "tables/run.csv")).to_pydict()
    for frame_id, column in PAYLOADS.items():
        got = np.frombuffer(b"".join(table[column]), dtype=np.uint8).reshape(-1, 8)
        assert np.array_equal(got, frames.data[frames.ids == frame_id]), column


def test_bad_vehicle_map_is_a_config_error(tmp_path, corpus, capsys):
    (tmp_path / "map.toml").write_text('[vehicles.alpha]\nmatch = ["carA"]\n')
    assert fleet_cli(corpus, "--out", tmp_path / "out", "--vehicles", tmp_path / "map.toml") == 2
    assert "[vehicles.alpha] needs exactly the keys match and config" in capsys.readouterr().err


def test_an_interrupted_write_leaves_no_table_and_a_stale_temporary_is_not_complete(tmp_path):
    target = tmp_path / "logs" / "x.parquet"

    def half_then_crash(temp: Path) -> None:
        temp.write_bytes(b"PAR1 half a table")
        raise OSError("disk full")

    with pytest.raises(OSError):
        fleet.write_atomically(target, half_then_crash)
    assert not target.exists() and list(target.parent.iterdir()) == []
    stale = target.parent / ".x.parquet.tmp-0123"  # what a SIGKILL in the middle of a write leaves
    stale.write_bytes(b"PAR1 half")
    assert fleet.read_meta(target) is None and fleet.read_meta(stale) is None
    assert fleet.remove_stale_temporaries(tmp_path) == 1 and not stale.exists()


def test_a_table_written_in_one_call_has_the_bytes_pyarrow_writes_to_the_file(tmp_path):
    table = fleet._arrow_table({"t": np.arange(5.0), "status_payload": np.arange(40, dtype=np.uint8).reshape(5, 8)})
    pq.write_table(table, tmp_path / "direct.parquet")
    fleet.write_parquet(table, tmp_path / "one_call.parquet")
    assert (tmp_path / "one_call.parquet").read_bytes() == (tmp_path / "direct.parquet").read_bytes()


class KillDuringWrite(WorkerPlugin):
    """Worker plugin: when the worker writes the table of TARGET, it writes half of it and SIGKILLs itself (a worker
    lost in the middle of a log). With a marker file it happens once across restarts; without, every time. With a
    journal file, every Parquet write of every worker appends its file name there (the killed one too)."""

    name = "kill-during-write"

    def __init__(self, target: str, marker: str | None, journal: str | None = None):
        self.target, self.marker, self.journal = target, marker, journal

    def setup(self, worker):
        from estimator import fleet as worker_fleet

        original = worker_fleet.write_parquet
        target, marker, journal = self.target, self.marker, self.journal

        def write_parquet(table, where):
            if journal is not None:
                with open(journal, "a") as handle:  # one short O_APPEND write per table
                    handle.write(Path(where).name + "\n")
            if target in str(where) and (marker is None or not os.path.exists(marker)):
                if marker is not None:
                    Path(marker).write_text(str(os.getpid()))
                Path(where).write_bytes(b"PAR1 half a table")
                os.kill(os.getpid(), signal.SIGKILL)
            return original(table, where)

        worker_fleet.write_parquet = write_parquet


def test_logs_share_tasks_large_ones_first_and_the_last_two_per_worker_go_one_per_task(corpus):
    jobs = fleet.plan_jobs([corpus])
    assert len(jobs) == 8
    for workers, sizes in ((1, [4, 2, 1, 1]), (2, [2, 1, 1, 1, 1, 1, 1]), (4, [1] * 8)):
        tasks = fleet.task_batches(jobs, workers)
        assert [len(task) for task in tasks] == sizes
        assert [job for task in tasks for job in task] == jobs  # each log once, in order
    assert fleet.task_batches(jobs[:1], 2) == [jobs[:1]] and fleet.task_batches([], 2) == []
    many = [[len(task) for task in fleet.task_batches(list(range(56)), workers)] for workers in (1, 2)]
    assert many == [[8] * 6 + [4, 2, 1, 1], [8] * 4 + [6, 4, 3, 2, 2] + [1] * 7]  # at most LOGS_PER_TASK


def test_dask_sizes_a_tasks_rows_without_walking_them(corpus, cluster):
    """A task's rows come back as TaskRows, a list whose size the worker takes from ROW_BYTES (registered with
    dask.sizeof in the worker process), not from walking every value of every row."""
    from dask.sizeof import sizeof
    from distributed import Client

    jobs = [j for j in fleet.plan_jobs([corpus / "carA"]) if j.name.endswith(".log")][:2]
    with Client(cluster) as client:
        future = client.submit(fleet.process_logs, jobs, str(corpus.parent / "sized"), 1, [None] * len(jobs),
                               pure=False)
        rows = future.result()
        nbytes = client.run_on_scheduler(lambda dask_scheduler: dask_scheduler.tasks[future.key].nbytes)
    assert type(rows) is fleet.TaskRows and [row["log"] for row in rows] == [job.name for job in jobs]
    assert nbytes == fleet.ROW_BYTES * len(jobs)  # in the worker, where the task ran
    fleet.size_task_rows_cheaply()
    assert sizeof(rows) == nbytes  # here, once registered


def test_a_task_quiets_the_replay_loggers_once_and_restores_them(corpus, tmp_path, monkeypatch):
    """process_logs sets the replay loggers to ERROR once for the task, not once per log (each setLevel clears the
    cache of every logger), and puts their levels back after it."""
    import logging

    calls = []
    set_level = logging.Logger.setLevel
    monkeypatch.setattr(logging.Logger, "setLevel", lambda logger, level: (calls.append(logger.name),
                                                                            set_level(logger, level))[1])
    jobs = [j for j in fleet.plan_jobs([corpus / "carA"]) if "lane_change" in j.name]
    levels = {name: logging.getLogger(name).level for name in fleet._quiet.NAMES}
    rows = fleet.process_logs(jobs, str(tmp_path), 1, [None] * len(jobs))
    assert len(jobs) == 2 and [row["status"] for row in rows] == ["ok", "ok"]
    ours = sorted(name for name in calls if name in fleet._quiet.NAMES)  # not the loggers of lazy imports
    assert ours == sorted(fleet._quiet.NAMES * 2)  # in and out, for the whole task
    assert {name: logging.getLogger(name).level for name in fleet._quiet.NAMES} == levels


@pytest.mark.parametrize("folder, target, shares_a_task", [("carB", "road_change_90", False),
                                                            ("", "lane_change_60", True)])
def test_a_worker_killed_during_a_log_is_retried_and_the_table_is_complete(corpus, reference, cluster, tmp_path,
                                                                           folder, target, shares_a_task):
    import cloudpickle
    from distributed import Client

    inputs = corpus / folder if folder else corpus
    relative = next(r for r in GOOD if target in r)
    name = relative if folder else f"corpus/{relative}"
    tasks = fleet.task_batches(fleet.plan_jobs([inputs]), 2)
    assert any(len(task) > 1 and name in [job.name for job in task] for task in tasks) == shares_a_task
    cloudpickle.register_pickle_by_value(sys.modules[__name__])
    marker = tmp_path / "killed"
    out = tmp_path / "out"
    with Client(cluster) as client:
        client.register_plugin(KillDuringWrite(target, str(marker)))
        try:
            result = fleet.run_fleet([inputs], out, client=client, plots=False)
        finally:
            client.unregister_worker_plugin(KillDuringWrite.name)
    assert marker.exists()  # a worker died writing the target's table
    killed_pid = marker.read_text()
    rows = {r["log"]: r for r in result.rows}
    row = rows[name]
    assert row["status"] == "ok" and not row["worker"].endswith(f":{killed_pid}")
    assert {r["log"] for r in result.rows if r["status"] == "ok"} == {
        r if folder else f"corpus/{r}" for r in GOOD if not folder or r.startswith(folder)}
    table = pq.read_table(fleet.table_path(out, name)).to_pydict()
    got = np.frombuffer(b"".join(table["sideslip_payload"]), dtype=np.uint8).reshape(-1, 8)
    assert np.array_equal(got, reference[relative][0x301])
    leftovers = [p.name for p in (out / "logs").iterdir() if "tmp-" in p.name]
    assert len(leftovers) <= 1  # the killed attempt's half file, never taken for a table; the next run removes it
    assert fleet.read_meta(fleet.table_path(out, name))["row"]["cycles"] == row["cycles"]


def written_tables(journal: Path) -> Counter:
    """How many times each good log's table was written (begun), from KillDuringWrite's journal."""
    names = journal.read_text().split()
    return Counter({stem: sum(f"__{stem}.log." in name for name in names) for stem in GOOD.values()})


@pytest.mark.parametrize("allowed_failures", [3, 0])  # Dask runs the lost task again / gives up on it
def test_logs_a_killed_worker_had_written_are_not_run_again(corpus, reference, tmp_path, allowed_failures):
    """One worker, killed writing the third log of its first task (4 logs): the second's table is complete by then.
    Whether Dask runs the lost task again (allowed_failures 3) or gives up and the fleet tries its logs again alone
    (0), that table is taken from the lost attempt, not written again; every log is written once, the killed one
    twice, and all tables and rows are complete and right."""
    import cloudpickle
    from distributed import Client

    first_task = [job.name for job in fleet.task_batches(fleet.plan_jobs([corpus]), 1)[0]]
    assert first_task.index("corpus/carA/lane_change_60.log") < first_task.index("corpus/carA/lane_change_90.log")
    cloudpickle.register_pickle_by_value(sys.modules[__name__])
    marker, journal, out = tmp_path / "killed", tmp_path / "writes", tmp_path / "out"
    with fleet.local_cluster(1, 1, dashboard_address=None,
                             scheduler_kwargs={"allowed_failures": allowed_failures}) as local, Client(local) as client:
        client.register_plugin(KillDuringWrite("lane_change_90", str(marker), str(journal)))
        result = fleet.run_fleet([corpus], out, client=client, plots=False)
    assert marker.exists()  # the worker died writing lane_change_90's table
    assert written_tables(journal) == {stem: 2 if stem == "lane_change_90" else 1 for stem in GOOD.values()}
    rows = {r["log"].removeprefix("corpus/"): r for r in result.rows}
    assert {r for r, row in rows.items() if row["status"] == "ok"} == set(GOOD)
    assert_tables_equal_replay(out, reference)
    recovered = rows["carA/lane_change_60.log"]
    assert recovered.get("recovered") and "worker" not in recovered  # its row read back from its table
    assert recovered["cycles"] == len(reference["carA/lane_change_60.log"][0x301])
    assert recovered["beta_rms_deg"] is not None  # with its truth metrics
    assert rows_of(out)["carA/lane_change_60.log"]["cf_n_per_rad"] == recovered["cf_n_per_rad"]
    assert not any(row.get("recovered") for r, row in rows.items() if r != "carA/lane_change_60.log")


def test_a_force_rerun_does_not_take_the_earlier_runs_tables_for_its_own(corpus, cluster, tmp_path):
    """A lost task's log is done only if *this* run wrote its table: with --force, an earlier run's table has the
    same fingerprint, but its log must still be redone."""
    out = tmp_path / "out"
    first = fleet.run_fleet([corpus / "carA"], out, scheduler=cluster.scheduler_address, plots=False, report=None)
    job = next(j for j in fleet.plan_jobs([corpus / "carA"]) if j.name == "carA/lane_change_60.log")
    _, stamps = fleet.complete_rows([job], out, 1, True)
    assert fleet.complete_row(job.name, out, stamps[job.name]) is not None  # complete for a rerun's skip
    assert fleet.written_in_run(job.name, out, stamps[job.name], "another run", 0) is None
    forced = fleet.run_fleet([corpus / "carA"], out, scheduler=cluster.scheduler_address, plots=False,
                             report=None, force=True)
    assert not any(row.get("recovered") for row in forced.rows) and forced.ran == len(first.rows)


def test_tasks_are_sized_by_all_the_workers_threads(corpus, reference, tmp_path):
    """`--scheduler` at a cluster of one worker process with 2 threads: 2 logs run at once, so the tasks are those of
    task_batches(jobs, 2), not of 1 (that worker count), and the last ones go one per task to both threads."""
    from distributed import Client, LocalCluster, get_task_stream

    jobs = fleet.plan_jobs([corpus])
    by_threads, by_processes = fleet.task_batches(jobs, 2), fleet.task_batches(jobs, 1)
    assert len(by_threads) != len(by_processes)
    with LocalCluster(n_workers=1, threads_per_worker=2, processes=True, dashboard_address=None) as local, \
            Client(local) as client:
        workers = client.scheduler_info()["workers"]
        (address,) = workers
        assert fleet.worker_threads(workers) == 2 and fleet.worker_threads(workers, [address]) == 2
        assert fleet.worker_threads(workers, address) == 2 and fleet.worker_threads(workers, ["tcp://elsewhere:1"]) == 1
        with get_task_stream(client) as stream:
            result = fleet.run_fleet([corpus], tmp_path / "out", scheduler=local.scheduler_address, plots=False,
                                     report=None)
    ran = [str(task["key"]) for task in stream.data if str(task["key"]).startswith("estimator-fleet-")]
    assert len(ran) == len(by_threads), ran
    assert {r["log"].removeprefix("corpus/") for r in result.rows if r["status"] == "ok"} == set(GOOD)
    assert_tables_equal_replay(tmp_path / "out", reference)


def test_a_log_that_kills_every_worker_is_one_failed_row_and_the_others_succeed(corpus, reference, tmp_path):
    """Dask gives up on a task after its worker died allowed_failures + 1 times (here at once), and on every task
    queued on that worker with it (its first task holds 4 logs); the logs of the lost tasks are tried again alone,
    one at a time, so only the killing log fails."""
    import cloudpickle
    from distributed import Client

    first_task = fleet.task_batches(fleet.plan_jobs([corpus]), 1)[0]
    assert len(first_task) == 4 and "corpus/carA/lane_change_90.log" in [job.name for job in first_task]
    cloudpickle.register_pickle_by_value(sys.modules[__name__])
    out = tmp_path / "out"
    with fleet.local_cluster(1, 1, dashboard_address=None, scheduler_kwargs={"allowed_failures": 0}) as local, \
            Client(local) as client:
        client.register_plugin(KillDuringWrite("lane_change_90", None))
        result = fleet.run_fleet([corpus], out, client=client, plots=False)
    rows = {r["log"].removeprefix("corpus/"): r for r in result.rows}
    assert len(rows) == len(GOOD) + len(BAD)
    lost = rows.pop("carA/lane_change_90.log")
    assert lost["status"] == "failed" and lost["error"].startswith("worker lost: ") and "\n" not in lost["error"]
    assert not fleet.table_path(out, "corpus/carA/lane_change_90.log").exists()
    assert {r for r, row in rows.items() if row["status"] == "ok"} == set(GOOD) - {"carA/lane_change_90.log"}
    assert_tables_equal_replay(out, {r: p for r, p in reference.items() if r in rows})
