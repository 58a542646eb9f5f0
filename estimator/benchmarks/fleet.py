"""Fleet replay on Dask (``estimator fleet``): logs/s and cycles/s with 1 and 2 workers, the fleet path's overhead
per log against ``replay()`` in one process, where the CPU goes (client + scheduler, workers), a new worker's
warm-up (its first-log overhead), where a log's time goes inside a worker, and the summary's wall time.

The corpus: CORPUS_LOGS drives recorded with firmware_sim (what ``firmware-sim record`` writes: candump -L logs,
truth CSVs beside every third), over varied scenarios, speeds, seeds, both cars, with ECU faults in some.

One embedded cluster (``fleet.local_cluster``: 2 worker processes x 1 thread, no dashboard) serves both
measurements: the 1-worker run submits every log to one of them only (``workers=[address]``), the
2-worker run to both, so no idle second cluster costs the client CPU and both runs share one client and one
scheduler. Its workers are warmed (``fleet.warm_workers``: imports and cached kernels) before anything is timed;
the warm-up is reported apart. Then 7 interleaved rounds (2 with quick) (the machine is shared: neighbours in time
see the same load), each timing, on the same logs, every arm once (``ARMS``, reversed every other round):
``replay()`` in this process without and with its ``--output`` log, ``run_fleet`` with ``force`` on 1 and on 2
workers, the fleet's own per-log work (``complete_rows`` + ``process_log``) in this process, and ``replay()`` as
one Dask task in the 1-worker run's worker. ``replay()`` and the 1-worker run are neighbours in both orders, as are
the 1- and the 2-worker runs, and the 1-worker arms take the two workers in turn. Every ratio is taken inside one
round; the figure is the median over the rounds, and the main ratios' range over the rounds is reported beside it
(``<figure>_min``, ``<figure>_max``). Like with like, per log, every side reads the log, runs the same jitted pass
and computes the truth metrics where a truth file is beside the log, timed as wall per log of the whole arm; what
differs is stated per figure. The fleet's overhead against this process's ``replay()`` is, in each round, the
product of two factors reported apart: the fleet against ``replay()`` in the same worker process (what the fleet
path adds) and that worker's ``replay()`` against this process's (the same code in another process: the between-
process spread of a shared machine, which no fleet code changes).
The threads question is measured last, on its own cluster (1 worker process with 2 threads), so that no other
cluster is alive meanwhile: the same worker runs the logs one at a time (each task holds both of its 2
``slot`` resources) and two at a time (one slot each).

  fleet_1w_logs_per_s, fleet_1w_cycles_per_s   one worker process (first log submitted to last row back)
  fleet_2w_logs_per_s, fleet_2w_cycles_per_s   two worker processes
  fleet_2w_over_1w                             2 workers / 1 worker, cycles/s (goal >= 1.7 on 2 cores)
  fleet_1w2t_over_1w                           1 worker, 2 logs at a time on 2 threads / 1 at a time
  fleet_replay_s_per_log                       replay(log, truth=...) in this process, no output written
  fleet_s_per_log_1w                           run_fleet on one warm worker per log (planning, fingerprints,
                                               Dask round trips, the final folder fsync included; summary not)
  fleet_overhead_pct                           (fleet_s_per_log_1w - its writes: the Parquet write + fsync
                                               measured in the worker, the logs/ folder's fsync in this process)
                                               / fleet_replay_s_per_log - 1, in %: writes excluded on both sides
                                               (goal <= 10); _min, _max: its range over the rounds
  fleet_overhead_vs_worker_replay_pct          the same against replay() run in the 1-worker run's worker
                                               (one Dask task): the fleet path against replay in one process,
                                               both in the worker process
  fleet_worker_replay_over_replay              that worker's replay() / this process's replay(), wall
  fleet_worker_replay_s_per_log                replay() in the worker, per log
  fleet_dir_fsync_ms_per_log                   the logs/ folder's fsync (once per run), per log
  fleet_overhead_with_writes_pct               fleet_s_per_log_1w / replay(log, output=..., truth=...) - 1:
                                               each side writes its EST_* output (Parquet + fsync / candump)
  fleet_dask_overhead_pct                      fleet_s_per_log_1w / process_log in this process - 1: the same
                                               work, so only what Dask and the client add (wall)
  fleet_cpu_overhead_pct                       the same in CPU time: (client + scheduler + nannies) + worker
                                               processes' CPU per log on 1 worker / process_log's CPU - 1
  fleet_replay_cpu_ms_per_log, fleet_process_log_cpu_ms_per_log   CPU of replay() / process_log in this process
  fleet_worker_cpu_ms_per_log_1w, _2w          the worker processes' CPU per log (task thread + event loop)
  fleet_task_cpu_ms_per_log_1w, _2w            the task thread's CPU per log (process_log alone)
  fleet_client_cpu_ms_per_log_1w, _2w          this process's CPU (client + embedded scheduler + nannies) per log
  fleet_idle_cpu_ms_per_s                      the cluster doing nothing: this process + both workers' CPU per s
  fleet_2w_cpu_bound                           what 2 workers could reach over 1 on 2 free cores, from the CPU
                                               figures (insensitive to the load): min(2, 2 x the 1-worker run's
                                               worker CPU per log / (worker + client CPU per log, 2 workers))
  fleet_worker_warmup_s                        a new worker's warm-up (= its first-log overhead): the round trip
                                               of the warm-up broadcast to both workers;
  fleet_worker_import_s, fleet_worker_kernels_s  its imports and its loading of numba's cached kernels
  fleet_first_log_after_warmup_s               first log on a warm worker minus its median log (~0)
  fleet_<phase>_ms_per_log                     inside the one worker: replay (read + jitted pass), of which
                                               estimate (the pass), truth, decode (columns + row), parquet,
                                               fsync (file fsync + rename), dask (round trip: logs_s / n minus
                                               the worker's wall per log)
  fleet_summary_s, fleet_trend_plots_s         summary.parquet + summary.md; the per-vehicle PNGs
  fleet_loadavg_1m, _min, _max                 the 1-minute load average over the timed rounds (median, range)
"""
from __future__ import annotations

import os
import statistics
import tempfile
import time
from pathlib import Path

NEEDS = {"distributed": "fleet", "pyarrow": "fleet"}
FIGURES = ("fleet_1w_logs_per_s", "fleet_1w_cycles_per_s", "fleet_2w_logs_per_s", "fleet_2w_cycles_per_s",
           "fleet_2w_over_1w", "fleet_1w2t_over_1w", "fleet_overhead_pct", "fleet_overhead_with_writes_pct",
           "fleet_dask_overhead_pct", "fleet_cpu_overhead_pct", "fleet_2w_cpu_bound", "fleet_worker_warmup_s",
           "fleet_summary_s", "fleet_trend_plots_s", "fleet_loadavg_1m")
CORPUS_LOGS = 56
QUICK_LOGS = 12
SCENARIOS = (("lane_change", (60, 90, 120, 150)), ("slalom", (50, 60)), ("step_steer", (70, 80)),
             ("sine_with_dwell", (80,)), ("road_change", (90,)), ("constant_radius", (60,)))
FAULTS = ("bad_crc:IMU:2-3", "drop:TIRE_FL:1-4", "stuck_counter:STEERING:3-3.5", "silence:MOTOR_RR:2-2.5")


def make_corpus(folder: Path, count: int) -> list[Path]:
    """count firmware_sim recordings in folder/<car>/ (a truth CSV beside every third), as `firmware-sim record`."""
    from firmware_sim.sim import simulate, write_log, write_truth_csv

    cases = [(s, v) for s, speeds in SCENARIOS for v in speeds]
    logs = []
    for k in range(count):
        scenario, speed = cases[k % len(cases)]
        car = ("default", "heavy")[(k // len(cases)) % 2]
        faults = (FAULTS[k % len(FAULTS)],) if k % 5 == 4 else ()
        result = simulate(scenario, speed_kmh=float(speed), seed=k, vehicle=car, faults=faults)
        path = folder / car / f"{k:03d}_{scenario}_{speed}.log"
        path.parent.mkdir(parents=True, exist_ok=True)
        write_log(path, result.frames)
        if k % 3 == 0:
            write_truth_csv(path.with_name(path.stem + ".truth.csv"), result.truth)
        logs.append(path)
    return logs


def _cpu_s() -> float:
    t = os.times()
    return t.user + t.system


def _process_cpu_s() -> float:
    """This whole process's CPU time [s] (run in each worker with Client.run)."""
    return _cpu_s()


def _workers_cpu_s(client) -> float:
    return sum(client.run(_process_cpu_s).values())


def _first_log_overhead(rows: list[dict]) -> list[float]:
    """Per worker: its first log's wall minus the median of its other logs, scaled to the first's cycles."""
    by_worker: dict[str, list[dict]] = {}
    for row in rows:
        if row["status"] == "ok" and "wall_s" in row:
            by_worker.setdefault(row["worker"], []).append(row)
    overheads = []
    for items in by_worker.values():
        if len(items) >= 3:
            first = min(items, key=lambda r: r["started_at"])
            rest = [r["wall_s"] / max(r["cycles"], 1) * first["cycles"] for r in items if r is not first]
            overheads.append(first["wall_s"] - statistics.median(rest))
    return overheads


def _timed(run) -> tuple[float, float]:
    """(wall s, this process's CPU s) of run()."""
    wall, cpu = time.perf_counter(), _cpu_s()
    run()
    return time.perf_counter() - wall, _cpu_s() - cpu


def _in_process(jobs, out_dir: Path) -> list[dict]:
    """The fleet's own work on every log in this process, as run_fleet's client (the fingerprints) and its workers
    (``process_log``) do it, without Dask."""
    from estimator import fleet

    _, stamps = fleet.complete_rows(jobs, out_dir, 1, True)
    return [fleet.process_log(job, str(out_dir), 1, stamps[job.name]) for job in jobs]


def _cluster(workers: int, threads: int, **kwargs):
    from distributed import Client

    from estimator import fleet

    cluster = fleet.local_cluster(workers, threads, dashboard_address=None, **kwargs)
    client = Client(cluster)
    return cluster, client, fleet.warm_workers(client)


def _threads_ratio(corpus, tmp: Path, cfg, rounds: int) -> float:
    """1 worker process with 2 threads: 2 logs at a time over 1 at a time (median of interleaved rounds)."""
    from estimator import fleet

    cluster, client, _ = _cluster(1, 2, resources={"slot": 2})
    try:
        ratios = []
        for k in range(rounds):
            times = {}
            for slots in ((2, 1) if k % 2 == 0 else (1, 2)):
                result = fleet.run_fleet(corpus, tmp / f"out-slots{slots}", config=cfg, client=client, plots=False,
                                         force=True, report=None, submit={"resources": {"slot": slots}})
                times[slots] = result.logs_s
            ratios.append(times[2] / times[1])
        return statistics.median(ratios)
    finally:
        client.close()
        cluster.close()


def _phases() -> tuple[str, ...]:
    """The timings [s] of each log measured inside the worker, as the rows carry them."""
    from estimator import fleet

    return (*fleet.PHASES, "estimate_s")


def _replays(logs, truths, cfg, output: Path | None = None) -> None:
    """``replay()`` of every log, with its truth where there is one, writing its candump output or none."""
    from estimator.replay import replay

    for path in logs:
        replay(path, cfg, output=output, truth=truths[path], progress=False)


def _timed_in_worker(logs, truths, cfg) -> float:
    """(In a worker, as one Dask task) wall [s] of :func:`_replays` of every log, no output written."""
    return _timed(lambda: _replays(logs, truths, cfg))[0]


ARMS = ("replay", "fleet_1w", "fleet_2w", "replay_out", "in_process", "worker_replay")  # a round's order


def _round(k: int, corpus, logs, truths, jobs, cfg, tmp: Path, client, addresses, results, note, samples) -> None:
    """One interleaved round: every arm of :data:`ARMS` once, in that order on even rounds and reversed on odd
    ones, so that the two sides of each ratio (``replay()`` and the fleet on 1 worker; 1 and 2 workers) run next
    to each other in both orders. The 1-worker arms take the cluster's workers in turn, round by round."""
    from estimator import fleet

    n, worker = len(logs), addresses[k % len(addresses)]
    shapes = {"1w": {"workers": [worker]}, "2w": {}}
    wall, cpu = {}, {}

    def fleet_run(shape: str) -> None:
        client_cpu, workers_cpu = _cpu_s(), _workers_cpu_s(client)
        result = fleet.run_fleet(corpus, tmp / f"out-{shape}", config=cfg, client=client, plots=False,
                                 force=True, report=None, submit=shapes[shape])
        workers_cpu = _workers_cpu_s(client) - workers_cpu  # before this process's own CPU is read
        note(f"client_cpu_{shape}", (_cpu_s() - client_cpu) / n)
        note(f"worker_cpu_{shape}", workers_cpu / n)
        results[shape].append(result)

    arms = {
        "replay": lambda: _timed(lambda: _replays(logs, truths, cfg)),
        "replay_out": lambda: _timed(lambda: _replays(logs, truths, cfg, tmp / "replay-out.log")),
        "in_process": lambda: _timed(lambda: _in_process(jobs, tmp / "in-process")),
        "fleet_1w": lambda: fleet_run("1w"), "fleet_2w": lambda: fleet_run("2w"),
        "worker_replay": lambda: (client.submit(_timed_in_worker, logs, truths, cfg, workers=[worker],
                                                pure=False).result(), None),
    }
    for arm in (ARMS if k % 2 == 0 else ARMS[::-1]):
        measured = arms[arm]()
        if measured is not None:
            wall[arm], cpu[arm] = measured
    _note_round(n, wall, cpu, results, note, samples)


def _note_round(n: int, wall, cpu, results, note, samples) -> None:
    """One round's figures: each ratio from this round's arms (writes excluded, with writes, Dask, CPU)."""
    one, two = results["1w"][-1], results["2w"][-1]
    processing = one.wall_s - one.summary_s
    ok = [r for r in one.rows if r["status"] == "ok"]
    writes = sum(r["parquet_s"] + r["fsync_s"] for r in ok) + one.fsync_s
    note("2w_over_1w", one.logs_s / two.logs_s)
    note("overhead", 100.0 * ((processing - writes) / wall["replay"] - 1.0))
    note("overhead_vs_worker_replay", 100.0 * ((processing - writes) / wall["worker_replay"] - 1.0))
    note("worker_replay_over_replay", wall["worker_replay"] / wall["replay"])
    note("overhead_with_writes", 100.0 * (processing / wall["replay_out"] - 1.0))
    note("dask_overhead", 100.0 * (processing / wall["in_process"] - 1.0))
    note("cpu_overhead", 100.0 * ((samples["client_cpu_1w"][-1] + samples["worker_cpu_1w"][-1]) * n
                                  / cpu["in_process"] - 1.0))
    note("replay_s_per_log", wall["replay"] / n)
    note("worker_replay_s_per_log", wall["worker_replay"] / n)
    note("replay_cpu", cpu["replay"] / n)
    note("process_log_cpu", cpu["in_process"] / n)
    note("s_per_log_1w", processing / n)
    note("2w_cpu_bound", min(2.0, 2.0 * samples["worker_cpu_1w"][-1] / (samples["client_cpu_2w"][-1]
                                                                      + samples["worker_cpu_2w"][-1])))
    for shape, runs in results.items():
        note(f"logs_s_{shape}", runs[-1].logs_s)
        rows = [r for r in runs[-1].rows if r["status"] == "ok"]
        note(f"task_cpu_{shape}", sum(r["cpu_s"] for r in rows) / n)
    for phase in _phases():
        note(phase, sum(r[phase] for r in ok) / n)
    note("dask", (one.logs_s - sum(r["wall_s"] for r in one.rows)) / n)
    note("dir_fsync", one.fsync_s / n)


SPREAD = {"overhead": "fleet_overhead_pct", "overhead_with_writes": "fleet_overhead_with_writes_pct",
          "overhead_vs_worker_replay": "fleet_overhead_vs_worker_replay_pct",
          "worker_replay_over_replay": "fleet_worker_replay_over_replay", "2w_over_1w": "fleet_2w_over_1w"}
# ^ per-round figures whose range over the rounds is reported beside their median (<figure>_min, <figure>_max)


def _figures(samples, results, warmups, loads, n: int, rounds: int) -> dict[str, float]:
    """The medians over the rounds as the module's figures (throughput, overheads, CPU, warm-up, phases, load)."""
    figures: dict[str, float] = {}
    med = {key: statistics.median(values) for key, values in samples.items()}
    ok = [r for r in results["1w"][0].rows if r["status"] == "ok"]
    cycles = sum(r["cycles"] for r in ok)
    for shape in ("1w", "2w"):
        figures[f"fleet_{shape}_logs_per_s"] = n / med[f"logs_s_{shape}"]
        figures[f"fleet_{shape}_cycles_per_s"] = cycles / med[f"logs_s_{shape}"]
        for what in ("worker", "task", "client"):
            figures[f"fleet_{what}_cpu_ms_per_log_{shape}"] = 1000.0 * med[f"{what}_cpu_{shape}"]
    figures.update({
        "fleet_logs": float(n), "fleet_failed_logs": float(n - len(ok)),
        "fleet_cycles": float(cycles), "fleet_rounds": float(rounds),
        "fleet_2w_over_1w": med["2w_over_1w"], "fleet_2w_cpu_bound": med["2w_cpu_bound"],
        "fleet_replay_s_per_log": med["replay_s_per_log"], "fleet_s_per_log_1w": med["s_per_log_1w"],
        "fleet_overhead_pct": med["overhead"], "fleet_overhead_with_writes_pct": med["overhead_with_writes"],
        "fleet_dask_overhead_pct": med["dask_overhead"], "fleet_cpu_overhead_pct": med["cpu_overhead"],
        "fleet_overhead_vs_worker_replay_pct": med["overhead_vs_worker_replay"],
        "fleet_worker_replay_over_replay": med["worker_replay_over_replay"],
        "fleet_worker_replay_s_per_log": med["worker_replay_s_per_log"],
        "fleet_replay_cpu_ms_per_log": 1000.0 * med["replay_cpu"],
        "fleet_process_log_cpu_ms_per_log": 1000.0 * med["process_log_cpu"],
        "fleet_worker_warmup_s": statistics.median(w["ready_s"] for w in warmups),
        "fleet_worker_import_s": statistics.median(w["import_s"] for w in warmups),
        "fleet_worker_kernels_s": statistics.median(w["kernels_s"] for w in warmups),
        "fleet_dask_ms_per_log": 1000.0 * med["dask"], "fleet_dir_fsync_ms_per_log": 1000.0 * med["dir_fsync"],
        "fleet_loadavg_1m": statistics.median(loads), "fleet_loadavg_1m_min": min(loads),
        "fleet_loadavg_1m_max": max(loads),
    })
    for phase in _phases():
        figures[f"fleet_{phase.removesuffix('_s')}_ms_per_log"] = 1000.0 * med[phase]
    for key, figure in SPREAD.items():
        figures[f"{figure}_min"], figures[f"{figure}_max"] = min(samples[key]), max(samples[key])
    return figures


def _summary_times(rows: list[dict], out_dir: Path, rounds: int) -> dict[str, float]:
    """The summary tables' and the trend plots' wall time, medians of ``rounds`` writes of the same rows."""
    from estimator import fleet

    summaries, plots = [], []
    for _ in range(rounds):
        summaries.append(_timed(lambda: fleet.write_summary(rows, out_dir))[0])
        plots.append(_timed(lambda: fleet.plot_trends(rows, out_dir))[0])
    return {"fleet_summary_s": statistics.median(summaries), "fleet_trend_plots_s": statistics.median(plots)}


def run(quick: bool = False) -> dict[str, float]:
    from estimator import config, fleet

    fleet.quiet_dask()
    cfg = config.default()
    fleet.warm_kernels(cfg)
    rounds = 2 if quick else 7
    with tempfile.TemporaryDirectory(prefix="fleet-bench-") as tmp:
        tmp = Path(tmp)
        logs = make_corpus(tmp / "corpus", QUICK_LOGS if quick else CORPUS_LOGS)
        corpus = [tmp / "corpus"]
        jobs = fleet.plan_jobs(corpus, config=cfg)
        truths = {Path(job.path): job.truth for job in jobs}
        samples: dict[str, list[float]] = {}
        loads: list[float] = []

        def note(key: str, value: float) -> None:
            samples.setdefault(key, []).append(value)

        cluster, client, warmups = _cluster(2, 1)
        try:
            addresses = sorted(client.scheduler_info()["workers"])
            first = fleet.run_fleet(corpus, tmp / "out-first", config=cfg, client=client, plots=False, report=None,
                                    submit={"workers": addresses[:1]})
            idle = (_cpu_s(), _workers_cpu_s(client), time.perf_counter())
            time.sleep(1.0 if quick else 5.0)
            idle_cpu_ms_per_s = 1000.0 * (
                _cpu_s() - idle[0] + _workers_cpu_s(client) - idle[1]) / (time.perf_counter() - idle[2])
            results: dict[str, list] = {"1w": [], "2w": []}
            for k in range(rounds):
                loads.append(os.getloadavg()[0])
                _round(k, corpus, logs, truths, jobs, cfg, tmp, client, addresses, results, note, samples)
                loads.append(os.getloadavg()[0])
        finally:
            client.close()
            cluster.close()
        threads_ratio = _threads_ratio(corpus, tmp, cfg, rounds)
        loads.append(os.getloadavg()[0])
        figures = {"fleet_idle_cpu_ms_per_s": idle_cpu_ms_per_s, "fleet_1w2t_over_1w": threads_ratio,
                   **_figures(samples, results, warmups, loads, len(logs), rounds)}
        overheads = _first_log_overhead(first.rows)
        if overheads:
            figures["fleet_first_log_after_warmup_s"] = statistics.median(overheads)
        figures.update(_summary_times(results["1w"][-1].rows, tmp / "out-1w", rounds))
    return figures


if __name__ == "__main__":
    import sys

    for key, value in run(quick="--quick" in sys.argv).items():
        print(f"{key:32} {value:10.4g}")
