"""Fleet replay on Dask (``estimator fleet``): logs/s and cycles/s with 1 and 2 workers, the fleet path's overhead
per log against ``replay()`` in one process, a new worker's warm-up (its first-log overhead), where a log's time
goes inside a worker, and the summary's wall time.

The corpus: CORPUS_LOGS drives recorded with firmware_sim (what ``firmware-sim record`` writes: candump -L logs,
truth CSVs beside every third), over varied scenarios, speeds, seeds, both cars, with ECU faults in some.

Each cluster shape is started and warmed (``fleet.warm_workers``: imports and cached kernels) before anything is
timed; the warm-up is reported apart. Then REPEATS interleaved rounds (the machine is shared: neighbours in time
see the same load), each round timing, on the same logs: ``replay()`` in this process without and with its
``--output`` log, the fleet's own per-log work (``fleet.process_log``) in this process, and ``run_fleet`` with
``force`` on each warm cluster (order reversed every other round). Every ratio is taken inside one round and
the figure is the median over the rounds. Like with like, per log, both sides read the log, run the same jitted
pass and compute the truth metrics where a truth file is beside the log; what differs is stated per figure:

  fleet_1w_logs_per_s, fleet_1w_cycles_per_s   one worker process (first log submitted to last row back)
  fleet_2w_logs_per_s, fleet_2w_cycles_per_s   two worker processes
  fleet_1w2t_logs_per_s                        one worker process with 2 threads (the GIL question)
  fleet_2w_over_1w                             2 workers / 1 worker, cycles/s (goal >= 1.7 on 2 cores)
  fleet_1w2t_over_1w                           1 worker x 2 threads / 1 worker x 1 thread
  fleet_replay_s_per_log                       replay(log, truth=...) in this process, no output written
  fleet_s_per_log_1w                           run_fleet on one warm worker per log (planning, fingerprints,
                                               Dask round trips, the final folder fsync included; summary not)
  fleet_overhead_pct                           (fleet_s_per_log_1w - its Parquet write + fsync measured in the
                                               worker) / fleet_replay_s_per_log - 1, in %: writes excluded on
                                               both sides (goal <= 10)
  fleet_overhead_with_writes_pct               fleet_s_per_log_1w / replay(log, output=..., truth=...) - 1:
                                               each side writes its EST_* output (Parquet + fsync / candump)
  fleet_dask_overhead_pct                      fleet_s_per_log_1w / process_log in this process - 1: the same
                                               work, so only what Dask and the client add
  fleet_worker_warmup_s                        a new worker's warm-up round trip (= its first-log overhead);
  fleet_worker_import_s, fleet_worker_kernels_s  its imports and its loading of numba's cached kernels
  fleet_first_log_after_warmup_s               first log on a warm worker minus its median log (~0)
  fleet_<phase>_ms_per_log                     inside the one worker: replay (read + jitted pass), of which
                                               estimate (the pass), truth, decode (columns + row), parquet,
                                               fsync (file fsync + rename), dask (round trip: logs_s / n minus
                                               the worker's wall per log)
  fleet_worker_cpu_ms_per_log_1w, _2w          the task thread's CPU per log (insensitive to the load)
  fleet_client_cpu_ms_per_log_1w, _2w          this process's CPU (client + embedded scheduler) per log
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
           "fleet_dask_overhead_pct", "fleet_worker_warmup_s", "fleet_summary_s", "fleet_trend_plots_s",
           "fleet_loadavg_1m")
CORPUS_LOGS = 56
QUICK_LOGS = 12
SHAPES = ((1, 1), (2, 1), (1, 2))  # (workers, threads per worker)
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


def run(quick: bool = False) -> dict[str, float]:
    from distributed import Client

    from estimator import config, fleet
    from estimator.replay import replay

    phases = (*fleet.PHASES, "estimate_s")  # [s] per log, measured inside the worker
    fleet.quiet_dask()
    figures: dict[str, float] = {}
    cfg = config.default()
    fleet.warm_kernels(cfg)
    rounds = 2 if quick else 5
    with tempfile.TemporaryDirectory(prefix="fleet-bench-") as tmp:
        tmp = Path(tmp)
        logs = make_corpus(tmp / "corpus", QUICK_LOGS if quick else CORPUS_LOGS)
        corpus = [tmp / "corpus"]
        jobs = fleet.plan_jobs(corpus, config=cfg)
        truths = {Path(job.path): job.truth for job in jobs}

        clusters, warmups = {}, []
        try:
            for shape in SHAPES:  # one at a time, so a new worker's warm-up is not shared with other clusters'
                cluster = fleet.local_cluster(*shape, dashboard_address=":0")
                client = Client(cluster)
                clusters[shape] = (cluster, client)
                warmups += fleet.warm_workers(client)
            first = fleet.run_fleet(corpus, tmp / "out-1w1t", config=cfg, client=clusters[(1, 1)][1],
                                    plots=False, report=None)
            samples: dict[str, list[float]] = {}
            loads: list[float] = []
            results = {shape: [] for shape in SHAPES}

            def note(key: str, value: float) -> None:
                samples.setdefault(key, []).append(value)

            for k in range(rounds):
                loads.append(os.getloadavg()[0])
                wall = {}
                wall["replay"], _ = _timed(lambda: [replay(p, cfg, truth=truths[p], progress=False) for p in logs])
                wall["replay_out"], _ = _timed(lambda: [replay(p, cfg, output=tmp / "replay-out.log",
                                                               truth=truths[p], progress=False) for p in logs])
                wall["in_process"], _ = _timed(lambda: [fleet.process_log(j, str(tmp / "in-process"))
                                                        for j in jobs])
                for shape in (SHAPES if k % 2 == 0 else SHAPES[::-1]):
                    workers, threads = shape
                    out = tmp / f"out-{workers}w{threads}t"
                    cpu = _cpu_s()
                    result = fleet.run_fleet(corpus, out, config=cfg, client=clusters[shape][1], plots=False,
                                             force=True, report=None)
                    results[shape].append(result)
                    note(f"client_cpu_{shape}", (_cpu_s() - cpu) / len(logs))
                loads.append(os.getloadavg()[0])
                one, two, threaded = (results[s][-1] for s in SHAPES)
                processing = one.wall_s - one.summary_s
                ok = [r for r in one.rows if r["status"] == "ok"]
                writes = sum(r["parquet_s"] + r["fsync_s"] for r in ok)
                note("2w_over_1w", one.logs_s / two.logs_s)
                note("1w2t_over_1w", one.logs_s / threaded.logs_s)
                note("overhead", 100.0 * ((processing - writes) / wall["replay"] - 1.0))
                note("overhead_with_writes", 100.0 * (processing / wall["replay_out"] - 1.0))
                note("dask_overhead", 100.0 * (processing / wall["in_process"] - 1.0))
                note("replay_s_per_log", wall["replay"] / len(logs))
                note("s_per_log_1w", processing / len(logs))
                for shape in SHAPES:
                    note(f"logs_s_{shape}", results[shape][-1].logs_s)
                for phase in phases:
                    note(phase, sum(r[phase] for r in ok) / len(logs))
                note("dask", (one.logs_s - sum(r["wall_s"] for r in one.rows)) / len(logs))
                for shape in ((1, 1), (2, 1)):
                    rows = [r for r in results[shape][-1].rows if r["status"] == "ok"]
                    note(f"worker_cpu_{shape}", sum(r["cpu_s"] for r in rows) / len(logs))
        finally:
            for cluster, client in clusters.values():
                client.close()
                cluster.close()
        med = {key: statistics.median(values) for key, values in samples.items()}
        ok = [r for r in results[(1, 1)][0].rows if r["status"] == "ok"]
        cycles = sum(r["cycles"] for r in ok)
        for (workers, threads) in SHAPES:
            tag = f"{workers}w" if threads == 1 else f"{workers}w{threads}t"
            figures[f"fleet_{tag}_logs_per_s"] = len(logs) / med[f"logs_s_{(workers, threads)}"]
            figures[f"fleet_{tag}_cycles_per_s"] = cycles / med[f"logs_s_{(workers, threads)}"]
        figures.update({
            "fleet_logs": float(len(logs)), "fleet_failed_logs": float(len(logs) - len(ok)),
            "fleet_cycles": float(cycles), "fleet_rounds": float(rounds),
            "fleet_2w_over_1w": med["2w_over_1w"], "fleet_1w2t_over_1w": med["1w2t_over_1w"],
            "fleet_replay_s_per_log": med["replay_s_per_log"], "fleet_s_per_log_1w": med["s_per_log_1w"],
            "fleet_overhead_pct": med["overhead"], "fleet_overhead_with_writes_pct": med["overhead_with_writes"],
            "fleet_dask_overhead_pct": med["dask_overhead"],
            "fleet_worker_warmup_s": statistics.median(w["ready_s"] for w in warmups),
            "fleet_worker_import_s": statistics.median(w["import_s"] for w in warmups),
            "fleet_worker_kernels_s": statistics.median(w["kernels_s"] for w in warmups),
            "fleet_worker_cpu_ms_per_log_1w": 1000.0 * med["worker_cpu_(1, 1)"],
            "fleet_worker_cpu_ms_per_log_2w": 1000.0 * med["worker_cpu_(2, 1)"],
            "fleet_client_cpu_ms_per_log_1w": 1000.0 * med["client_cpu_(1, 1)"],
            "fleet_client_cpu_ms_per_log_2w": 1000.0 * med["client_cpu_(2, 1)"],
            "fleet_dask_ms_per_log": 1000.0 * med["dask"],
            "fleet_loadavg_1m": statistics.median(loads), "fleet_loadavg_1m_min": min(loads),
            "fleet_loadavg_1m_max": max(loads),
        })
        for phase in phases:
            figures[f"fleet_{phase.removesuffix('_s')}_ms_per_log"] = 1000.0 * med[phase]
        overheads = _first_log_overhead(first.rows)
        if overheads:
            figures["fleet_first_log_after_warmup_s"] = statistics.median(overheads)
        summaries, plots = [], []
        rows = results[(1, 1)][-1].rows
        for _ in range(rounds):
            summaries.append(_timed(lambda: fleet.write_summary(rows, tmp / "out-1w1t"))[0])
            plots.append(_timed(lambda: fleet.plot_trends(rows, tmp / "out-1w1t"))[0])
        figures["fleet_summary_s"] = statistics.median(summaries)
        figures["fleet_trend_plots_s"] = statistics.median(plots)
    return figures


if __name__ == "__main__":
    import sys

    for key, value in run(quick="--quick" in sys.argv).items():
        print(f"{key:32} {value:10.4g}")
