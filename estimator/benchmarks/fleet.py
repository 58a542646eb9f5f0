"""Fleet replay on Dask (``estimator fleet``): logs/s and cycles/s with 1 and 2 workers, the fleet path's overhead
per log against ``replay()`` in one process, a new worker's first-log overhead, and the summary's wall time.

The corpus: CORPUS_LOGS drives recorded with firmware_sim (what ``firmware-sim record`` writes: candump -L logs,
truth CSVs beside some), over varied scenarios, speeds, seeds, both cars, with ECU faults in some. Worker
figures are measured on a started LocalCluster (its start-up excluded) with warm workers, every log redone
(``force``), the summary and plots not included; the first-log overhead is taken from the first runs on fresh
workers.

  fleet_1w_logs_per_s, fleet_1w_cycles_per_s   one worker process
  fleet_2w_logs_per_s, fleet_2w_cycles_per_s   two worker processes
  fleet_2w_over_1w                             the speed-up (goal >= 1.7 on 2 cores)
  fleet_1w2t_over_1w                           one worker with 2 threads instead of 1 (the GIL question)
  fleet_replay_s_per_log                       replay(log, output=..., truth=...) in this process, per log
  fleet_s_per_log_1w                           the same logs through the fleet on one worker, per log
  fleet_overhead_pct                           (fleet_s_per_log_1w / fleet_replay_s_per_log - 1) * 100 (<= 10)
  fleet_first_log_overhead_s                   first log on a new worker minus that worker's median log
  fleet_kernel_share_pct                       share of the per-log time spent in the jitted pass
  fleet_summary_s, fleet_trend_plots_s         summary.parquet + summary.md; the per-vehicle PNGs
"""
from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

NEEDS = {"distributed": "fleet", "pyarrow": "fleet"}
FIGURES = ("fleet_1w_logs_per_s", "fleet_1w_cycles_per_s", "fleet_2w_logs_per_s", "fleet_2w_cycles_per_s",
           "fleet_2w_over_1w", "fleet_1w2t_over_1w", "fleet_overhead_pct", "fleet_first_log_overhead_s",
           "fleet_summary_s", "fleet_trend_plots_s")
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


def _cluster(workers: int, threads: int = 1):
    """The LocalCluster `estimator fleet --workers N` starts, and a client on it."""
    from distributed import Client

    from estimator.fleet import local_cluster

    cluster = local_cluster(workers, threads, dashboard_address=":0")
    return cluster, Client(cluster)


def _processing_s(result) -> float:
    return result.wall_s - result.summary_s


def _first_log_overhead(rows: list[dict]) -> list[float]:
    """Per worker: its first log's wall minus the median of its other logs (rows in completion order)."""
    by_worker: dict[str, list[float]] = {}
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


def run(quick: bool = False) -> dict[str, float]:
    from estimator import config, fleet
    from estimator.replay import replay

    fleet.quiet_dask()
    figures: dict[str, float] = {}
    cfg = config.default()
    fleet.warm_kernels(cfg)
    repeats = 2 if quick else 5
    with tempfile.TemporaryDirectory(prefix="fleet-bench-") as tmp:
        tmp = Path(tmp)
        logs = make_corpus(tmp / "corpus", QUICK_LOGS if quick else CORPUS_LOGS)
        corpus = [tmp / "corpus"]

        clusters = {shape: _cluster(*shape) for shape in ((1, 1), (2, 1), (1, 2))}
        try:
            first_overheads: list[float] = []
            for (workers, threads), (_, client) in clusters.items():  # fresh workers: their first logs
                rows = fleet.run_fleet(corpus, tmp / f"out-{workers}w{threads}t", config=cfg, client=client,
                                       plots=False, report=None).rows
                if threads == 1:
                    first_overheads += _first_log_overhead(rows)
            # interleaved repeats (the machine is shared: each repeat sees the same load on both sides), best of
            replay_totals: list[float] = []
            replay_times: list[float] = []
            runs: dict[tuple[int, int], list] = {shape: [] for shape in clusters}
            for _ in range(repeats):
                total = 0.0
                for path in logs:  # `estimator replay LOG --output OUT` in one process, warm
                    started = time.perf_counter()
                    replay(path, cfg, output=tmp / "replay-out.log", truth=fleet.truth_for(path, ".truth.csv"),
                           progress=False)
                    replay_times.append(time.perf_counter() - started)
                    total += replay_times[-1]
                replay_totals.append(total)
                for (workers, threads), (_, client) in clusters.items():
                    runs[(workers, threads)].append(fleet.run_fleet(
                        corpus, tmp / f"out-{workers}w{threads}t", config=cfg, client=client, plots=False,
                        force=True, report=None))
        finally:
            for cluster, client in clusters.values():
                client.close()
                cluster.close()
        ok = [r for r in runs[(1, 1)][0].rows if r["status"] == "ok"]
        cycles = sum(r["cycles"] for r in ok)
        for (workers, threads), results in runs.items():
            best = min(_processing_s(r) for r in results)
            tag = f"{workers}w" if threads == 1 else f"{workers}w{threads}t"
            figures[f"fleet_{tag}_logs_per_s"] = len(logs) / best
            figures[f"fleet_{tag}_cycles_per_s"] = cycles / best
        figures["fleet_logs"] = float(len(logs))
        figures["fleet_failed_logs"] = float(len(logs) - len(ok))
        figures["fleet_cycles"] = float(cycles)
        figures["fleet_2w_over_1w"] = figures["fleet_2w_cycles_per_s"] / figures["fleet_1w_cycles_per_s"]
        figures["fleet_1w2t_over_1w"] = figures["fleet_1w2t_cycles_per_s"] / figures["fleet_1w_cycles_per_s"]
        figures["fleet_replay_s_per_log"] = min(replay_totals) / len(logs)
        one = min(runs[(1, 1)], key=_processing_s)
        figures["fleet_s_per_log_1w"] = _processing_s(one) / len(logs)
        figures["fleet_overhead_pct"] = 100.0 * (_processing_s(one) / min(replay_totals) - 1.0)
        if first_overheads:
            figures["fleet_first_log_overhead_s"] = statistics.median(first_overheads)
        walls = [r["wall_s"] for r in one.rows if r["status"] == "ok"]
        kernel = [r["estimate_s"] for r in one.rows if r["status"] == "ok"]
        figures["fleet_kernel_share_pct"] = 100.0 * sum(kernel) / sum(walls)
        summaries, plots = [], []
        for _ in range(repeats):
            started = time.perf_counter()
            fleet.write_summary(one.rows, tmp / "out-1w1t")
            summaries.append(time.perf_counter() - started)
            started = time.perf_counter()
            fleet.plot_trends(one.rows, tmp / "out-1w1t")
            plots.append(time.perf_counter() - started)
        figures["fleet_summary_s"] = statistics.median(summaries)
        figures["fleet_trend_plots_s"] = statistics.median(plots)
    return figures


if __name__ == "__main__":
    import sys

    for key, value in run(quick="--quick" in sys.argv).items():
        print(f"{key:32} {value:10.4g}")
