"""Fleet replay on Dask: many drive logs through the same path as ``estimator replay``, one table out.

Each log goes through :func:`estimator.replay.replay` (read with ``estimator.logio``, one jitted
``Estimator.run_log`` pass) inside a Dask worker; there is no second implementation of the estimation. The
worker turns the EST_* frames into a Parquet table (one row per cycle: the decoded signals of the four
output messages and their raw 8-byte payloads) and one summary row, and writes the table atomically
(temporary file in the same directory, fsync, rename). The summary row also travels in the Parquet file's
metadata, so a rerun reads it back from the finished table instead of replaying the log again. Before the
first log, every worker is warmed once (:func:`warm_worker`: imports, cached kernels), timed apart from the logs.
A Dask task runs a few logs one after the other (:func:`task_batches`), each with its own table and row.

A log is *complete* when its table exists and its metadata fingerprint (input size and mtime, the config,
the downsampling, the estimator sources and DBCs) matches the run's; everything else is redone. A log that
cannot be used (unreadable, unknown format, no frame accepted by vehicle.dbc, any exception) is one failed
row with a one-line error and leaves no table.

Layout of ``--out DIR``::

    DIR/logs/<name>.parquet   one per log (name: the log's path below its input folder, '/' -> '__')
    DIR/summary.parquet       one row per log (ok and failed), written last, atomically
    DIR/summary.md            the same for a person
    DIR/trends/<vehicle>.png  C_f, C_r against the log's start time, +-1 std bands (with matplotlib)
"""
from __future__ import annotations

import fnmatch
import hashlib
import json
import logging
import math
import os
import socket
import time
import tomllib
import uuid
import weakref
from dataclasses import dataclass, field
from datetime import datetime, timezone
from functools import lru_cache
from pathlib import Path

import numpy as np

from estimator.errors import ConfigError, EstimatorError
from estimator.kernels.est_columns import decode_kernel

log = logging.getLogger(__name__)

FORMAT_VERSION = 1
META_KEY = b"estimator.fleet"
LOG_SUFFIXES = (".log", ".candump", ".asc", ".blf", ".mf4", ".trc", ".csv")  # found in folders (+ .gz)
TABLE_SUFFIXES = (".csv", ".parquet")  # signal tables found in folders with --signals-map (+ .gz)
EPOCH_MIN_S = 946_684_800.0  # 2000-01-01: a first timestamp above this is taken as the log's wall-clock start
BETA_PERCENTILES = (5, 50, 95)


# ---------------------------------------------------------------------------------------------- the jobs
@dataclass(frozen=True)
class LogJob:
    """One log to run: where it is, what it is called in DIR, which vehicle and config, where its truth is."""

    path: str
    name: str  # unique within the run; the table is DIR/logs/<name>.parquet
    vehicle: str
    config: object | None  # estimator.config.Config; None: the row fails with ``error``
    truth: str | None
    error: str | None = None  # a failure known before running (no vehicle matched)
    signals_map: str | None = None  # a signal table (estimator.signals) with this map, not a CAN log


@dataclass
class VehicleEntry:
    name: str
    patterns: tuple[str, ...]
    config_path: Path
    config: object = None


def load_vehicle_map(path: str | Path, mode: str | None = None) -> list[VehicleEntry]:
    """``--vehicles MAP.toml``: one table per vehicle, first match wins::

        [vehicles.car-017]
        match = ["car-017/*", "*_car017_*"]   # globs on the log's folder names, file name or relative path
        config = "configs/car-017.toml"       # relative to MAP.toml
    """
    from estimator import config as config_module

    path = Path(path)
    try:
        with path.open("rb") as handle:
            doc = tomllib.load(handle)
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror or exc}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from exc
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: cannot read: not UTF-8 text (byte {exc.start})") from exc
    tables = doc.get("vehicles")
    if not isinstance(tables, dict) or not tables or set(doc) != {"vehicles"}:
        raise ConfigError(f"{path}: expected only [vehicles.NAME] tables with match = [...] and config = \"...\"")
    entries = []
    for name, table in tables.items():
        if not isinstance(table, dict) or set(table) != {"match", "config"}:
            raise ConfigError(f"{path}: [vehicles.{name}] needs exactly the keys match and config")
        patterns = table["match"]
        if isinstance(patterns, str):
            patterns = [patterns]
        if not isinstance(patterns, list) or not patterns or not all(isinstance(p, str) and p for p in patterns):
            raise ConfigError(f"{path}: vehicles.{name}.match: expected a glob or a list of globs")
        if not isinstance(table["config"], str):
            raise ConfigError(f"{path}: vehicles.{name}.config: expected a file name")
        config_path = (path.parent / table["config"]).resolve()
        try:
            cfg = config_module.load(config_path)
        except ConfigError as exc:
            raise ConfigError(f"{path}: vehicles.{name}.config: {exc}") from exc
        entries.append(VehicleEntry(name, tuple(patterns), config_path, cfg.with_mode(mode) if mode else cfg))
    return entries


def match_vehicle(entries: list[VehicleEntry], relative: str) -> VehicleEntry | None:
    """The first entry with a glob matching the relative path, the file name or one of the folder names."""
    parts = relative.split("/")
    candidates = {relative, *parts, *("/".join(parts[i:]) for i in range(1, len(parts)))}
    for entry in entries:
        if any(fnmatch.fnmatchcase(c, pattern) for pattern in entry.patterns for c in candidates):
            return entry
    return None


def _strip_log_suffix(name: str) -> str:
    lower = name.lower()
    if lower.endswith(".gz"):
        name, lower = name[:-3], lower[:-3]
    stem, dot, _ = name.rpartition(".")
    return stem if dot else name


def truth_for(path: Path, suffix: str | None) -> str | None:
    """The truth file beside a log: x.log (or x.log.gz) -> x<suffix>, if it exists."""
    if not suffix:
        return None
    candidate = path.with_name(_strip_log_suffix(path.name) + suffix)
    return str(candidate) if candidate.is_file() else None


def _is_log_name(name: str, truth_suffix: str | None, suffixes: tuple[str, ...] = LOG_SUFFIXES) -> bool:
    lower = name.lower()
    if truth_suffix and lower.endswith(truth_suffix.lower()):
        return False
    if lower.startswith("."):
        return False
    if lower.endswith(".gz"):
        lower = lower[:-3]
    return lower.endswith(suffixes)


def discover(inputs: list[str | Path], truth_suffix: str | None = ".truth.csv",
             suffixes: tuple[str, ...] = LOG_SUFFIXES) -> list[tuple[Path, str]]:
    """(path, relative name) of every log: files as given (any suffix), folders searched for log suffixes.

    The relative name of a file in a folder argument is ``<folder name>/<path below it>``; of a file
    argument, its file name. Duplicates get ``~2``, ``~3`` ... in argument order.
    """
    found: list[tuple[Path, str]] = []
    for item in inputs:
        item = Path(item)
        if item.is_dir():
            base = item.resolve().name or "logs"
            for root, dirs, files in os.walk(item):
                dirs[:] = sorted(d for d in dirs if not d.startswith("."))
                for name in sorted(files):
                    if _is_log_name(name, truth_suffix, suffixes):
                        full = Path(root) / name
                        found.append((full, f"{base}/{full.relative_to(item).as_posix()}"))
        elif item.exists():
            found.append((item, item.name))
        else:
            raise EstimatorError(f"{item}: no such file or folder")
    seen: dict[str, int] = {}
    unique = []
    for path, name in found:
        count = seen.get(name, 0) + 1
        seen[name] = count
        unique.append((path, name if count == 1 else f"{name}~{count}"))
    return unique


def plan_jobs(inputs, *, config=None, vehicles: list[VehicleEntry] | None = None,
              truth_suffix: str | None = ".truth.csv", signals_map: str | Path | None = None) -> list[LogJob]:
    """Every log of ``inputs`` as a job, with its vehicle and config (``vehicles`` first, else ``config``).

    With ``signals_map``, the inputs are signal tables (``estimator replay --signals TABLE --map MAP``).
    """
    from estimator import config as config_module

    default = config if config is not None else config_module.default()
    signals = str(Path(signals_map).resolve()) if signals_map else None
    jobs = []
    for path, name in discover(inputs, truth_suffix, TABLE_SUFFIXES if signals else LOG_SUFFIXES):
        truth = None if signals else truth_for(path, truth_suffix)
        if vehicles:
            entry = match_vehicle(vehicles, name)
            if entry is None:
                jobs.append(LogJob(str(path), name, "?", None, truth, signals_map=signals,
                                   error="no [vehicles] entry of the vehicle map matches this log"))
                continue
            jobs.append(LogJob(str(path), name, entry.name, entry.config, truth, signals_map=signals))
        else:
            parent = name.split("/")[-2] if "/" in name else (path.resolve().parent.name or "-")
            jobs.append(LogJob(str(path), name, parent, default, truth, signals_map=signals))
    return jobs


# ---------------------------------------------------------------------------------------------- fingerprints
@lru_cache(maxsize=1)
def code_digest() -> str:
    """Digest of everything an output depends on besides the log and the config: sources and DBCs."""
    from estimator import kernelcache

    package = Path(__file__).resolve().parent
    digest = hashlib.sha256(kernelcache.sources_digest().encode())
    for path in [package / "replay.py", package / "logio.py", package / "fleet.py", package / "signals.py",
                 *sorted((package / "dbc").glob("*.dbc"))]:
        digest.update(path.name.encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


def config_digest(cfg) -> str:
    from estimator.config import _as_dict

    return hashlib.sha256(json.dumps(_as_dict(cfg), sort_keys=True, default=str).encode()).hexdigest()


def fingerprint(job: LogJob, every: int, config_hash: str | None = None) -> dict:
    """What a finished table must have been made from to count as complete for this run.

    config_hash: ``config_digest(job.config)``, when the caller has it already (it costs ~0.5 ms).
    """
    stat = os.stat(job.path)
    return {"version": FORMAT_VERSION, "size": stat.st_size, "mtime_ns": stat.st_mtime_ns,
            "config": config_hash or config_digest(job.config), "every": every, "code": code_digest(),
            "truth": _truth_stamp(job.truth), "vehicle": job.vehicle,
            "signals_map": _truth_stamp(job.signals_map) if job.signals_map else None}


def _truth_stamp(truth: str | None) -> list | None:
    if truth is None:
        return None
    stat = os.stat(truth)
    return [stat.st_size, stat.st_mtime_ns]


def table_path(out_dir: str | Path, name: str) -> Path:
    return Path(out_dir) / "logs" / (name.replace("/", "__") + ".parquet")


def read_meta(path: Path) -> dict | None:
    """The fleet metadata of a finished table, None if it is missing or not one of ours."""
    import pyarrow.parquet as pq

    try:
        meta = pq.read_schema(path).metadata or {}
        return json.loads(meta[META_KEY])
    except Exception:  # noqa: BLE001 - missing, truncated or foreign: not complete
        return None


# ---------------------------------------------------------------------------------------------- decoding
@lru_cache(maxsize=1)
def output_layout() -> list[tuple[int, str, list[tuple[str, int, int, bool, float, float]]]]:
    """(frame_id, short name, [(signal, start, length, signed, scale, offset)]) of every EST_* message."""
    import cantools

    from estimator.dbc import ESTIMATOR_DBC

    layout = []
    for message in cantools.database.load_file(str(ESTIMATOR_DBC)).messages:
        signals = []
        for s in message.signals:
            if s.byte_order != "little_endian":
                raise EstimatorError(f"{message.name}.{s.name}: only little-endian output signals are decoded")
            signals.append((s.name, s.start, s.length, s.is_signed, float(s.scale), float(s.offset)))
        layout.append((message.frame_id, message.name.removeprefix("EST_").lower(), signals))
    return layout


@dataclass(frozen=True)
class DecodePlan:
    """:func:`output_layout` as :func:`decode_kernel`'s arrays, and the table's columns in order."""

    frame_ids: np.ndarray  # [m] int64, one per EST_* message in layout order
    shorts: tuple[str, ...]  # [m] short message names
    signals: tuple[np.ndarray, ...]  # decode_kernel's per-signal arrays, message .. offset, one entry per signal
    columns: tuple[tuple[str, str, int], ...]  # (name, "int" | "float" | "payload", row of ints / floats, or m)
    ints: int  # int64 columns (integer scale and offset)
    floats: int  # float64 columns


SIGNAL_ARRAYS = (("message", np.int64), ("start", np.uint64), ("mask", np.uint64), ("sign_bit", np.int64),
                 ("integral", np.bool_), ("row", np.int64), ("int_scale", np.int64), ("int_offset", np.int64),
                 ("scale", np.float64), ("offset", np.float64))


@lru_cache(maxsize=1)
def decode_plan() -> DecodePlan:
    """Every EST_* signal of the DBC as one entry of each of :data:`SIGNAL_ARRAYS`."""
    layout = output_layout()
    entries, columns, rows = [], [], {"int": 0, "float": 0}
    for m, (_, short, signals) in enumerate(layout):
        for name, start, length, signed, scale, offset in signals:
            integral = scale == int(scale) and offset == int(offset)
            kind = "int" if integral else "float"
            entries.append((m, start, (1 << length) - 1, 1 << (length - 1) if signed else 0, integral,
                            rows[kind], int(scale) if integral else 0, int(offset) if integral else 0, scale, offset))
            columns.append((f"{short}_{name.lower()}", kind, rows[kind]))
            rows[kind] += 1
        columns.append((f"{short}_payload", "payload", m))
    arrays = tuple(np.array([entry[k] for entry in entries], dtype=dtype) for k, (_, dtype) in enumerate(SIGNAL_ARRAYS))
    return DecodePlan(np.array([frame_id for frame_id, _, _ in layout], dtype=np.int64),
                      tuple(short for _, short, _ in layout), arrays, tuple(columns), rows["int"], rows["float"])


def decode_outputs(cycle_times: np.ndarray, out_ids: np.ndarray, out_data: np.ndarray) -> dict[str, np.ndarray]:
    """EST_* frames (the same few per cycle, in the order of out_ids) -> one column per signal and per payload.

    t [s] float64; a signal with integer scale and offset int64, the others float64 (the DBC's units); each
    payload (cycles, 8) uint8. The columns are rows of three arrays, filled by one :func:`decode_kernel` call.
    """
    plan = decode_plan()
    cycles = cycle_times.shape[0]
    per_cycle = out_ids.shape[0] // max(cycles, 1)
    if out_ids.shape[0] != cycles * per_cycle:
        raise EstimatorError(f"{out_ids.shape[0]} output frames are not the same number per cycle of {cycles}")
    # the kernel reads one 8-byte word per frame and numba checks no bounds: the payloads must be exactly that
    payload_bytes = np.asarray(out_data)
    frames = out_ids.shape[0]
    if payload_bytes.shape[-1:] != (8,) or payload_bytes.size != 8 * frames or payload_bytes.dtype != np.uint8:
        raise EstimatorError(f"output payloads {payload_bytes.shape} {payload_bytes.dtype}: expected "
                             f"{frames} frames of 8 uint8 bytes")
    first = out_ids[:per_cycle].tolist()
    slots = [first.index(f) if first.count(f) == 1 else -1 for f in plan.frame_ids.tolist()]
    ints = np.empty((plan.ints, cycles), dtype=np.int64)
    floats = np.empty((plan.floats, cycles), dtype=np.float64)
    payloads = np.empty((len(slots), cycles), dtype=np.uint64)
    if not cycles or -1 in slots:
        missing = slots.index(-1) if -1 in slots else 0
    else:
        missing = decode_kernel(np.asarray(out_ids, dtype=np.int64), np.ascontiguousarray(payload_bytes).view("<u8")
                                .reshape(-1), per_cycle, np.array(slots, dtype=np.int64), plan.frame_ids,
                                *plan.signals, ints, floats, payloads)
    if missing >= 0:
        raise EstimatorError(f"EST_{plan.shorts[missing].upper()} (0x{int(plan.frame_ids[missing]):03X}) is not in "
                             "every cycle's output")
    sources = {"int": ints, "float": floats, "payload": payloads.view(np.uint8).reshape(len(slots), cycles, 8)}
    columns = {"t": np.asarray(cycle_times, dtype=np.float64)}
    for name, kind, index in plan.columns:
        columns[name] = sources[kind][index]
    return columns


def _arrow_table(columns: dict[str, np.ndarray]):
    import pyarrow as pa

    arrays, names = [], []
    for key, values in columns.items():
        if key.endswith("_payload"):
            arrays.append(pa.FixedSizeBinaryArray.from_buffers(
                pa.binary(8), len(values), [None, pa.py_buffer(np.ascontiguousarray(values))]))
        else:
            arrays.append(pa.array(values))
        names.append(key)
    return pa.Table.from_arrays(arrays, names=names)


def write_parquet(table, path: Path) -> None:
    """The table as a Parquet file, built in memory and written in one call: the bytes pyarrow writes to the file
    itself, without its ~160 small writes and ~85 seeks per log table."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    sink = pa.BufferOutputStream()
    pq.write_table(table, sink)
    path.write_bytes(sink.getvalue())


def write_atomically(path: Path, write, sync_dir: bool = True) -> None:
    """write(temp_path) then fsync and rename onto path: a reader sees the old file, the new one, or none.

    sync_dir False leaves the directory's fsync (which makes the rename itself durable) to the caller, who
    syncs it once for many files (:func:`fsync_dir`); the file's data is always synced before the rename.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    temp = path.with_name(f".{path.name}.tmp-{uuid.uuid4().hex}")
    try:
        write(temp)
        with open(temp, "rb") as handle:
            os.fsync(handle.fileno())
        os.replace(temp, path)
    except BaseException:
        try:
            temp.unlink()
        except OSError:
            pass
        raise
    if sync_dir:
        fsync_dir(path.parent)


def fsync_dir(folder: Path) -> None:
    """fsync a directory, so the renames into it survive a crash (a no-op where the OS cannot)."""
    try:
        dir_fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)
    except OSError:
        pass


# ---------------------------------------------------------------------------------------------- one log
def _one_line(exc: BaseException, path: str | None = None) -> str:
    """One line for a failed row (the log's own path, which the row names already, taken off the front)."""
    text = " ".join(str(exc).split()) or type(exc).__name__
    if path is not None and text.startswith(f"{path}: "):
        text = text[len(path) + 2:]
    return text if isinstance(exc, EstimatorError) else f"{type(exc).__name__}: {text}"


class _quiet:
    """Per-frame warnings of a bad log stay out of the worker's log: they are counted in the row.

    A logger already at ERROR is left alone: each setLevel clears the cache of every logger (~35 us with 88), so
    a task that is quiet as a whole (:func:`process_logs`) makes the quiet of each of its logs free.
    """

    NAMES = ("estimator.logio", "estimator.replay")

    def __enter__(self):
        self.changed = [(logger, logger.level) for logger in map(logging.getLogger, self.NAMES)
                        if logger.level != logging.ERROR]
        for logger, _ in self.changed:
            logger.setLevel(logging.ERROR)

    def __exit__(self, *exc):
        for logger, level in self.changed:
            logger.setLevel(level)
        return False


def _frac(mask: np.ndarray) -> float | None:
    """The fraction of True in a boolean mask, to 4 decimals (None for an empty one)."""
    return round(np.count_nonzero(mask) / mask.size, 4) if mask.size else None


def _rising_edges(masks: np.ndarray) -> int:
    """Bits that went from 0 to 1 from one cycle to the next (inputs not yet heard at the start do not count)."""
    masks = masks.astype(np.int64)
    if masks.size == 0:
        return 0
    previous = np.concatenate((masks[:1], masks[:-1]))
    risen = masks & ~previous
    return int(sum(bin(int(v)).count("1") for v in risen[risen != 0]))


def summarize(job: LogJob, result, columns: dict[str, np.ndarray], metrics_report: dict | None,
              truth_error: str | None) -> dict:
    """The summary row of one replayed log (final values, fractions, percentiles, counts, truth metrics)."""
    from estimator.kernels.slots import OUT

    frames = result.frames
    outputs = result.outputs
    last = outputs[-1]
    counts = frames.summary()
    status = result.status
    beta_valid = outputs[:, OUT.BETA_VALID] > 0.5
    beta_deg = np.degrees(outputs[beta_valid, OUT.BETA])
    first_t = float(frames.timestamps.min()) if len(frames) else math.nan
    if first_t >= EPOCH_MIN_S:
        start, source = first_t, "log"
    else:
        start, source = os.stat(job.path).st_mtime, "file mtime"
    row = {
        "log": job.name, "path": job.path, "vehicle": job.vehicle, "status": "ok", "error": None,
        "start_time": datetime.fromtimestamp(start, tz=timezone.utc).isoformat(timespec="seconds"),
        "start_time_s": start, "start_time_source": source,
        "mode": result.config.estimator.mode, "frames": int(counts["frames"]), "cycles": result.cycles,
        "duration_s": round(result.cycles * result.config.period_s, 3),
        "cf_n_per_rad": float(last[OUT.CF]), "cf_std_n_per_rad": float(last[OUT.CF_STD]),
        "cr_n_per_rad": float(last[OUT.CR]), "cr_std_n_per_rad": float(last[OUT.CR_STD]),
        "cf_valid_final": bool(last[OUT.CF_VALID]), "cr_valid_final": bool(last[OUT.CR_VALID]),
        "converged_fraction": _frac(outputs[:, OUT.CONVERGED] > 0.5),
        "cf_valid_fraction": _frac(outputs[:, OUT.CF_VALID] > 0.5),
        "cr_valid_fraction": _frac(outputs[:, OUT.CR_VALID] > 0.5),
        "beta_valid_fraction": _frac(beta_valid),
    }
    if beta_deg.size:  # one np.percentile call (~0.1 ms each) for β's and |β|'s
        both = np.percentile(np.stack((beta_deg, np.abs(beta_deg))), (*BETA_PERCENTILES, 99), axis=1).tolist()
        row.update({f"beta_p{p}_deg": round(both[k][0], 4) for k, p in enumerate(BETA_PERCENTILES)})
        row["abs_beta_p99_deg"] = round(both[-1][1], 4)
    else:
        row.update({f"beta_p{p}_deg": None for p in BETA_PERCENTILES}, abs_beta_p99_deg=None)
    row.update({
        "e2e_errors": int(status.get("e2e_errors", 0)), "crc_errors": int(status.get("crc_errors", 0)),
        "counter_errors": int(status.get("counter_errors", 0)),
        "unknown_frames": int(status.get("unknown_frames", 0)),
        "timeouts": _rising_edges(columns["status_timeout_mask"]),
        "timeout_cycles": int(np.count_nonzero(columns["status_timeout_mask"])),
        "overruns": int(status.get("overruns", 0)),
        "log_problems": int(sum(counts.get(k, 0) for k in ("corrupt", "truncated", "wrong_dlc"))),
        "frames_out_of_order": int(result.reordered),
    })
    m = metrics_report or {}
    row.update({
        "truth": job.truth, "truth_error": truth_error,
        "beta_rms_deg": (m.get("beta") or {}).get("rms_deg"),
        "beta_max_deg": (m.get("beta") or {}).get("max_deg"),
        "cf_bias_pct": (m.get("cf") or {}).get("bias_pct"),
        "cf_mean_abs_pct": (m.get("cf") or {}).get("mean_abs_pct"),
        "cr_bias_pct": (m.get("cr") or {}).get("bias_pct"),
        "cr_mean_abs_pct": (m.get("cr") or {}).get("mean_abs_pct"),
    })
    return row


def failed_row(job: LogJob, error: str) -> dict:
    return {"log": job.name, "path": job.path, "vehicle": job.vehicle, "status": "failed", "error": error}


PHASES = ("replay_s", "truth_s", "decode_s", "parquet_s", "fsync_s")


def worker_name() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


def process_log(job: LogJob, out_dir: str, every: int, stamp: dict | None, run: str | None = None) -> dict:
    """Run one log (in a worker): replay it, write its table atomically, return its summary row.

    stamp: the log's :func:`fingerprint` for the table's metadata, as the client took it before the run
    (:func:`complete_rows`); None (the client could not stat the log): taken here. run: the run's id, kept in the
    table's metadata beside the fingerprint, so that a retry of the run knows the table for its own
    (:func:`complete_row`).

    Never raises for a bad log: the row then has status 'failed' and the one-line error. Timing fields [s]:
    started_at (epoch), wall_s (this call), cpu_s (this thread's CPU time), the phases of :data:`PHASES` (replay_s:
    ``replay()``, i.e. reading the log and the jitted pass; truth_s: the truth metrics; decode_s: the EST_*
    columns, the summary row and the Arrow table with its metadata; parquet_s: the Parquet write; fsync_s: the
    file's fsync and the rename), estimate_s (the jitted pass alone, inside replay_s) and worker (host:pid).
    """
    started_at = time.time()
    started, cpu = time.perf_counter(), time.thread_time()
    phases: dict[str, float] = {}
    with _quiet():
        row = _process(job, Path(out_dir), every, stamp, phases, run)
    row.update({k: round(v, 5) for k, v in phases.items()})
    row["started_at"] = started_at
    row["wall_s"] = round(time.perf_counter() - started, 5)
    row["cpu_s"] = round(time.thread_time() - cpu, 5)
    row["worker"] = worker_name()
    return row


class _Clock:
    """Wall time [s] between successive marks, added into a dict by phase name."""

    def __init__(self, phases: dict[str, float]):
        self.phases, self.last = phases, time.perf_counter()

    def mark(self, phase: str) -> None:
        now = time.perf_counter()
        self.phases[phase] = self.phases.get(phase, 0.0) + now - self.last
        self.last = now


def _process(job: LogJob, out_dir: Path, every: int, stamp: dict | None, phases: dict[str, float],
             run: str | None = None) -> dict:
    from estimator import metrics
    from estimator.replay import replay, replay_signals

    if job.error is not None or job.config is None:
        return failed_row(job, job.error or "no config")
    clock = _Clock(phases)
    try:
        stamp = stamp or fingerprint(job, every)
        if job.signals_map:
            result = replay_signals(job.path, job.signals_map, job.config)
        else:
            result = replay(job.path, job.config, output=None, truth=None, progress=False)
        clock.mark("replay_s")
        status = result.status
        if status.get("accepted_frames", 0) == 0:
            counts = result.frames.summary()
            raise EstimatorError(f"no input frame accepted: {counts['frames']} frames, "
                                 f"{status.get('unknown_frames', 0)} with IDs unknown to vehicle.dbc, "
                                 f"{status.get('e2e_errors', 0)} rejected (wrong DBC or not this car's bus?)")
        metrics_report, truth_error = None, None
        if job.truth is not None:
            try:
                metrics_report = metrics.evaluate(metrics.load_truth(job.truth), result.estimates())
            except (EstimatorError, OSError, ValueError, KeyError) as exc:
                truth_error = _one_line(exc, job.truth)
        clock.mark("truth_s")
        columns = decode_outputs(result.cycle_times, result.out_ids, result.out_data)
        row = summarize(job, result, columns, metrics_report, truth_error)
        row["estimate_s"] = round(result.estimate_s, 4)
        row["cycles_per_s"] = round(result.cycles / result.estimate_s, 1) if result.estimate_s > 0 else None
        if every > 1:
            columns = {k: v[::every] for k, v in columns.items()}
        table = _arrow_table(columns)
        meta = {"fingerprint": stamp, "row": row, "run": run}
        table = table.replace_schema_metadata({META_KEY: json.dumps(meta, default=_json_default).encode()})
        clock.mark("decode_s")

        def write(temp: Path) -> None:
            write_parquet(table, temp)
            clock.mark("parquet_s")

        # the logs/ folder is synced once at the end of the run (run_fleet): a rename lost in a crash before
        # then leaves the old table or none, never a half-written one, and the rerun redoes that log
        write_atomically(table_path(out_dir, job.name), write, sync_dir=False)
        clock.mark("fsync_s")
        return row
    except Exception as exc:  # noqa: BLE001 - every bad log is one failed row, the run goes on
        log.debug("%s failed", job.path, exc_info=True)
        return failed_row(job, _one_line(exc, job.path))


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


# ---------------------------------------------------------------------------------------------- the run
@dataclass
class FleetResult:
    rows: list[dict]
    skipped: int  # complete from an earlier run
    ran: int
    wall_s: float
    summary_s: float  # [s] writing the summary tables and the trend plots
    paths: dict[str, Path] = field(default_factory=dict)
    dashboard: str | None = None
    warmup: list[dict] = field(default_factory=list)  # warm_workers(): one dict per worker this run warmed
    logs_s: float = 0.0  # [s] from the first log submitted to the last row back (workers already warm)
    fsync_s: float = 0.0  # [s] the logs/ folder's fsync after the workers' renames

    @property
    def failed(self) -> list[dict]:
        return [r for r in self.rows if r["status"] != "ok"]


def complete_row(name: str, out_dir: Path, stamp: dict | None, run: str | None = None) -> dict | None:
    """The summary row kept in the metadata of log ``name``'s table if that table is complete: made from what
    ``stamp`` (its :func:`fingerprint` for this run) says and, with ``run``, written by that run; else None."""
    if stamp is None:
        return None
    meta = read_meta(table_path(out_dir, name))
    if meta is None or meta.get("fingerprint") != stamp or (run is not None and meta.get("run") != run):
        return None
    return meta["row"]


def complete_rows(jobs: list[LogJob], out_dir: Path, every: int, force: bool) -> tuple[dict[str, dict], dict]:
    """{name: row} of the jobs whose table is complete for this run (:func:`complete_row`), and {name: fingerprint}
    of all others (None where the log cannot be stat'ed or has no config)."""
    done: dict[str, dict] = {}
    todo: dict[str, dict | None] = {}
    digests: dict[int, str] = {}  # config_digest by config object: the jobs of one vehicle share theirs
    for job in jobs:
        try:
            stamp = None
            if job.config is not None:
                if id(job.config) not in digests:
                    digests[id(job.config)] = config_digest(job.config)
                stamp = fingerprint(job, every, digests[id(job.config)])
        except OSError:
            stamp = None
        row = None if force else complete_row(job.name, out_dir, stamp)
        if row is not None:
            done[job.name] = dict(row, skipped=True)
            continue
        todo[job.name] = stamp
    return done, todo


def remove_stale_temporaries(out_dir: Path) -> int:
    """Temporary tables left by a killed worker of an earlier run (never taken for complete ones)."""
    removed = 0
    for temp in (out_dir / "logs").glob(".*.parquet.tmp-*"):
        try:
            temp.unlink()
            removed += 1
        except OSError:
            pass
    return removed


def warm_kernels(config=None) -> float:
    """Load (or, after a source change, compile once and cache) the replay and decode kernels in this process [s].

    Done in the client before an embedded LocalCluster starts, so that its workers find numba's cache
    fresh and load the kernels instead of each compiling them at the same time.
    """
    from estimator import config as config_module
    from estimator.core import Estimator

    started = time.perf_counter()
    Estimator(config if config is not None else config_module.default()).run_log(
        np.zeros(1), np.zeros(1, dtype=np.int64), np.zeros(1, dtype=np.int64), np.zeros((1, 8), dtype=np.uint8),
        np.zeros(1, dtype=np.int64))
    frame_ids = decode_plan().frame_ids  # decode_kernel, on one cycle of zero payloads
    decode_outputs(np.zeros(1), frame_ids, np.zeros((frame_ids.size, 8), dtype=np.uint8))
    return time.perf_counter() - started


def warm_worker() -> dict:
    """In a worker, before its first log: import the replay path and load its kernels from numba's cache.

    Returns worker (host:pid), import_s and kernels_s [s]; on a worker that is warm already both are ~0.
    """
    started = time.perf_counter()
    import pyarrow.parquet  # noqa: F401 - the table writer

    from estimator import metrics, replay  # noqa: F401 - the replay path and its DBC tables
    from estimator.core import Estimator  # noqa: F401

    replay.input_lengths()
    output_layout()
    imported = time.perf_counter() - started
    return {"worker": worker_name(), "import_s": imported, "kernels_s": warm_kernels()}


async def _warm_worker_beside_the_loop() -> dict:
    """:func:`warm_worker` in a thread, so that the worker's event loop goes on serving meanwhile."""
    import asyncio

    return await asyncio.get_running_loop().run_in_executor(None, warm_worker)


_WARMED: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()  # Client -> {worker_identity} it has warmed


def worker_identity(address: str, info: dict) -> tuple[str, str | None]:
    """A worker process as the scheduler lists it: its address and its own scratch folder (a worker restarted at
    the same address gets a new one)."""
    return address, info.get("local_directory")


def warm_workers(client, workers: dict | None = None) -> list[dict]:
    """:func:`warm_worker` once on every worker of ``workers`` this client has not warmed yet, all at once
    (``Client.run``, not a task: one broadcast, ~5 ms on warm workers against ~20 for a task on each); one dict per
    worker, with ready_s [s]: the broadcast's round trip from this client (the slowest worker importing and
    loading, all replying).

    workers: the scheduler's worker list (``scheduler_info()["workers"]``), by default fetched now. A worker that
    joins later, or fails now, warms up on its first log instead.
    """
    workers = (client.scheduler_info().get("workers") or {}) if workers is None else workers
    warmed = _WARMED.setdefault(client, set())
    cold = sorted(address for address, info in workers.items() if worker_identity(address, info) not in warmed)
    if not cold:
        return []
    started = time.perf_counter()
    try:
        replies = client.run(_warm_worker_beside_the_loop, workers=cold, on_error="return")
    except Exception as exc:  # noqa: BLE001 - e.g. the scheduler lost a worker meanwhile: its logs go to the others
        log.warning("the workers failed to warm up: %s", _one_line(exc))
        return []
    ready_s = round(time.perf_counter() - started, 4)
    ready = []
    for address, info in replies.items():
        if isinstance(info, BaseException):
            log.warning("worker %s failed to warm up: %s", address, _one_line(info))
        else:
            ready.append(dict(info, ready_s=ready_s))
            warmed.add(worker_identity(address, workers[address]))
    return ready


def quiet_dask() -> None:
    """Dask's start/stop chatter (INFO lines of every distributed.* logger) out of the command's output."""
    for name in list(logging.root.manager.loggerDict):
        if name == "distributed" or name.startswith(("distributed.", "dask")):
            logging.getLogger(name).setLevel(logging.ERROR)


# an embedded cluster's housekeeping, made light. Measured idle with 2 worker processes (load 5.6-6.5): the client
# process (with the scheduler and the nannies) 47-60 -> 12 ms of CPU per s, each worker 32-37 -> 5-7 ms/s; alone,
# the profiler off took a worker 33 -> 22 and the tick the client 47 -> 27, the monitors only told with the others
# (profile + tick: 32 / 12; + the memory monitor: 17 / 8; all four: 12 / 6); per log, the client 16 -> 7 ms of CPU
# and a worker process 65 -> 50 ms (/tmp/h13 experiments of issue 13)
LIGHT_CLUSTER = {
    "distributed.worker.profile.enabled": False,  # the workers' statistical profiler: a stack sample every 10 ms
    "distributed.admin.tick.interval": "1s",  # every server's event-loop watchdog: 20 ms
    "distributed.admin.system-monitor.interval": "5s",  # psutil samples for the dashboard: 500 ms
    "distributed.worker.memory.monitor-interval": "1s",  # the nannies' and workers' memory checks: 100 ms
    # glibc's malloc as it comes, not Dask's MALLOC_TRIM_THRESHOLD_=65536 (which also stops glibc from raising its
    # mmap threshold, so every large array is a fresh mmap): the same replays in a worker 36.5 -> 35.3 ms/log,
    # lower in 6 of 6 interleaved rounds, as fast as in the client process (35.7), load 0.9
    "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None,
}


WORKER_SATURATION = 2.0  # tasks a worker holds per thread: the running one and the next


def local_cluster(workers: int, threads: int = 1, **kwargs):
    """An embedded LocalCluster of worker processes, each holding one task beyond its threads, with light
    housekeeping.

    worker-saturation 2 (:data:`WORKER_SATURATION`): a 1-thread worker holds its running task and the next one, so
    it never waits for a scheduler round trip between two tasks; the other tasks wait on the scheduler and go to
    whichever worker frees a slot first, so the workers finish together. (With inf, each worker was sent a
    contiguous share of the tasks up front and work stealing did not even it out: 2 workers / 1 was 1.76x with
    the slower worker's last log ending 0.31 s after the other's, against 1.98x and 0.12 s.)
    :data:`LIGHT_CLUSTER`: the profiler off and the periodic monitors slower, because on a small machine the
    client, the scheduler and the nannies share the cores with the workers; the workers' malloc untuned.
    """
    import dask
    from distributed import LocalCluster

    import distributed  # noqa: F401 - registers the distributed config defaults

    quiet_dask()
    with dask.config.set({"distributed.scheduler.worker-saturation": WORKER_SATURATION, **LIGHT_CLUSTER}):
        cluster = LocalCluster(n_workers=workers, threads_per_worker=threads, processes=True,
                               silence_logs=logging.ERROR, **kwargs)
    quiet_dask()
    return cluster


class _Cluster:
    """A Dask client: on an existing scheduler, on a given Client, or on an embedded LocalCluster."""

    def __init__(self, workers: int | None, scheduler: str | None, client=None, threads_per_worker: int = 1):
        self.client, self.cluster, self.own = client, None, client is None
        self.workers, self.scheduler, self.threads = workers, scheduler, threads_per_worker

    def __enter__(self):
        if self.client is not None:
            return self.client
        from distributed import Client

        if self.scheduler:
            try:
                self.client = Client(self.scheduler, timeout="20s")
            except (OSError, TimeoutError) as exc:
                raise EstimatorError(f"cannot reach the Dask scheduler {self.scheduler}: {_one_line(exc)}") from exc
        else:
            workers = self.workers or max(1, os.cpu_count() or 1)
            warm_kernels()
            self.cluster = local_cluster(workers, self.threads, dashboard_address=":0")
            self.client = Client(self.cluster)
        return self.client

    def __exit__(self, *exc):
        if self.own and self.client is not None:
            self.client.close()
        if self.cluster is not None:
            self.cluster.close()
        return False


def dashboard_link(client, info: dict) -> str | None:
    """The Dask dashboard's address, when the scheduler serves one (it needs bokeh); info: ``scheduler_info()``."""
    from estimator.benchmarks import missing

    if missing("bokeh") or "dashboard" not in (info.get("services") or {}):
        return None
    try:
        return client.dashboard_link
    except Exception:  # noqa: BLE001
        return None


def run_fleet(inputs, out_dir, *, config=None, vehicles: list[VehicleEntry] | None = None,
              signals_map: str | Path | None = None,
              workers: int | None = None, scheduler: str | None = None, client=None, force: bool = False,
              every: int = 1, truth_suffix: str | None = ".truth.csv", progress: bool = False,
              plots: bool = True, report=print, submit: dict | None = None) -> FleetResult:
    """Run every log of ``inputs`` on Dask; write the tables, the summary and the trend plots into out_dir.

    submit: extra keyword arguments of ``Client.submit`` for every log's task, e.g. ``workers=[address]`` to run
    them on some of the cluster's workers only.
    """
    if every < 1:
        raise ConfigError("--every must be >= 1")
    started = time.perf_counter()
    out_dir = Path(out_dir)
    (out_dir / "logs").mkdir(parents=True, exist_ok=True)
    jobs = plan_jobs(inputs, config=config, vehicles=vehicles, truth_suffix=truth_suffix, signals_map=signals_map)
    if not jobs:
        raise EstimatorError("no log found in " + ", ".join(str(i) for i in inputs))
    remove_stale_temporaries(out_dir)
    done, todo = complete_rows(jobs, out_dir, every, force)
    rows: dict[str, dict] = dict(done)
    dashboard, warmup, logs_s, fsync_s = None, [], 0.0, 0.0
    pending = [job for job in jobs if job.name in todo]
    if pending:
        with _Cluster(workers, scheduler, client) as dask_client:
            info = dask_client.scheduler_info()  # one round trip for the dashboard, the warm-up and the threads
            dashboard = dashboard_link(dask_client, info)
            if dashboard and report:
                report(f"Dask dashboard: {dashboard}")
            worker_list = info.get("workers") or {}
            warmup = warm_workers(dask_client, worker_list)
            if report and warmup:
                report(f"{len(warmup)} workers ready in {max(w['ready_s'] for w in warmup):.1f} s (importing "
                       f"{max(w['import_s'] for w in warmup):.1f} s, loading the cached kernels "
                       f"{max(w['kernels_s'] for w in warmup):.1f} s)")
            logs_started = time.perf_counter()
            submit = submit or {}
            threads = worker_threads(worker_list, submit.get("workers"))  # the logs that run at once
            rows.update(_run_jobs(dask_client, pending, todo, out_dir, every, progress, len(done), submit, threads))
            logs_s = time.perf_counter() - logs_started
        fsync_started = time.perf_counter()
        fsync_dir(out_dir / "logs")  # the workers' renames, once for the run
        fsync_s = time.perf_counter() - fsync_started
    ordered = [rows[job.name] for job in jobs]
    summary_started = time.perf_counter()
    paths = write_summary(ordered, out_dir)
    if plots:
        paths.update(plot_trends(ordered, out_dir))
    summary_s = time.perf_counter() - summary_started
    return FleetResult(rows=ordered, skipped=len(done), ran=len(pending), wall_s=time.perf_counter() - started,
                       summary_s=summary_s, paths=paths, dashboard=dashboard, warmup=warmup, logs_s=logs_s,
                       fsync_s=fsync_s)


def worker_threads(workers: dict, only=None) -> int:
    """The threads of the scheduler's workers (``scheduler_info()["workers"]``), i.e. how many tasks run at once
    (at least 1).

    only: ``Client.submit(workers=...)``'s restriction (addresses, names or hosts): those workers' threads only.
    """
    if isinstance(only, str):
        only = [only]
    wanted = None if only is None else {str(w) for w in only}
    total = 0
    for address, info in (workers or {}).items():
        if wanted is None or wanted & {address, str(info.get("name")), _address_host(address)}:
            total += int(info.get("nthreads") or 1)
    return max(total, 1)


def _address_host(address: str) -> str | None:
    from distributed.comm import get_address_host

    try:
        return get_address_host(address)
    except ValueError:  # e.g. an in-process worker's inproc:// address
        return None


LOGS_PER_TASK = 8  # logs in one Dask task at most (a task costs ~2-3 ms of Dask's time on a 2-core machine)


def task_batches(jobs: list[LogJob], threads: int, most: int = LOGS_PER_TASK) -> list[list[LogJob]]:
    """The jobs in order, each task taking 1 / (2 x threads) of the logs not yet in one (at least 1, at most
    ``most``): large tasks first, smaller ones towards the end, at least the last 2 x threads logs one per task.

    threads: all the workers' threads together (:func:`worker_threads`), the tasks that run at once. Fewer tasks,
    less of Dask's per-task cost; small tasks at the end, so that every thread finishes about when the others do.
    """
    share = 2 * max(threads, 1)
    tasks, start = [], 0
    while start < len(jobs):
        size = max(1, min(most, (len(jobs) - start) // share))
        tasks.append(jobs[start:start + size])
        start += size
    return tasks


class TaskRows(list):
    """A task's summary rows: a list whose size Dask reads from :data:`ROW_BYTES` (:func:`size_task_rows_cheaply`)
    instead of walking every value of every row each time it stores or sends them."""


ROW_BYTES = 7_300  # dask.sizeof of one summary row (58.5 kB for the 8 rows of a bench task)


@lru_cache(maxsize=1)
def size_task_rows_cheaply() -> None:
    """Register :class:`TaskRows`' size with dask.sizeof, once per process. Walking 8 rows costs ~0.5 ms of Python,
    and a worker did it ~4 times per task (the result, its store, each message sending it), much of it in the
    event-loop thread, holding the GIL against the next task."""
    from dask.sizeof import sizeof

    sizeof.register(TaskRows)(lambda rows: ROW_BYTES * len(rows))


def process_logs(jobs: list[LogJob], out_dir: str, every: int, stamps: list[dict | None], run: str | None = None,
                 since_ns: int = 0) -> TaskRows:
    """:func:`process_log` of each job in turn (one Dask task): one row per job, each table written atomically.

    A task that Dask runs again after its worker died finds the tables its lost attempt had finished: a job whose
    table this run wrote already (:func:`written_in_run`) is not run again, its row comes from the table.
    """
    size_task_rows_cheaply()
    rows = TaskRows()
    with _quiet():
        for job, stamp in zip(jobs, stamps):
            row = written_in_run(job.name, Path(out_dir), stamp, run, since_ns) if run else None
            rows.append(process_log(job, out_dir, every, stamp, run) if row is None else row)
    return rows


RUN_CLOCK_MARGIN_NS = 2_000_000_000  # a table's mtime may be a little behind the client's clock (coarse or skewed)


def written_in_run(name: str, out_dir: Path, stamp: dict | None, run: str, since_ns: int) -> dict | None:
    """The row of log ``name``'s table if run ``run`` (started at ``since_ns``, the client's time.time_ns()) wrote
    it complete (:func:`complete_row`), marked ``recovered``; else None.

    One stat decides for a table that is missing or older than the run (a --force rerun's): reading a table's
    metadata costs ~1-3 ms, the stat microseconds. A wrong clock only costs a rerun of the log.
    """
    try:
        if os.stat(table_path(out_dir, name)).st_mtime_ns < since_ns - RUN_CLOCK_MARGIN_NS:
            return None
    except OSError:
        return None
    row = complete_row(name, out_dir, stamp, run)
    return None if row is None else dict(row, recovered=True)


class _Tasks:
    """One run's Dask tasks: their logs by key, and the logs of failed tasks, tried again alone one at a time."""

    def __init__(self, client, stamps: dict[str, dict | None], out_dir: Path, every: int, submit: dict):
        self.client, self.stamps, self.out_dir, self.every, self.submit = client, stamps, out_dir, every, submit
        self.token, self.since_ns = uuid.uuid4().hex, time.time_ns()  # this run's id, in each table's metadata
        self.by_key: dict[str, list[LogJob]] = {}
        self.lost: list[LogJob] = []  # logs of failed tasks, to try again alone
        self.alone: set[str] = set()  # keys of those tries

    def map(self, tasks: list[list[LogJob]]) -> list:
        """Every task in one ``Client.map`` call: one graph sent to the scheduler."""
        keys = [f"estimator-fleet-{task[0].name}-{len(task)}-{self.token[:8]}" for task in tasks]
        self.by_key.update(zip(keys, tasks))
        count = len(tasks)
        return self.client.map(process_logs, tasks, [str(self.out_dir)] * count, [self.every] * count,
                               [[self.stamps[job.name] for job in task] for task in tasks], [self.token] * count,
                               [self.since_ns] * count, key=keys, pure=False, retries=0, **self.submit)

    def results(self, batch: list) -> list[tuple[object, list[dict]]]:
        """(future, rows) of each finished task, fetched with one ``gather``; one by one if one of them failed."""
        try:
            return list(zip(batch, self.client.gather(batch)))
        except Exception:  # noqa: BLE001 - e.g. KilledWorker after Dask's own retries: find which
            return [(future, self._rows_of(future)) for future in batch]

    def _rows_of(self, future) -> list[dict]:
        """A task's rows; for a failed one, those its tables hold (:func:`written_in_run`), its other logs lost
        (or failed rows, when the task was already a try alone)."""
        try:
            return future.result()
        except Exception as exc:  # noqa: BLE001
            task_rows = []
            for job in self.by_key[future.key]:
                row = written_in_run(job.name, self.out_dir, self.stamps[job.name], self.token, self.since_ns)
                if row is not None:
                    task_rows.append(row)
                elif future.key in self.alone:
                    task_rows.append(failed_row(job, f"worker lost: {_one_line(exc)}"))
                else:
                    self.lost.append(job)
            return task_rows

    def try_lost_alone(self):
        """The next lost log in a task of its own, when none is being tried alone: its future, else None."""
        if not self.lost or self.alone:
            return None
        job = self.lost.pop(0)
        key = f"estimator-fleet-{job.name}-alone-{self.token[:8]}"
        self.by_key[key] = [job]
        self.alone.add(key)
        return self.client.submit(process_logs, [job], str(self.out_dir), self.every, [self.stamps[job.name]],
                                  self.token, self.since_ns, key=key, pure=False, retries=0, **self.submit)


def _run_jobs(client, jobs: list[LogJob], stamps: dict[str, dict | None], out_dir: Path, every: int,
              progress: bool, skipped: int, submit: dict, threads: int) -> dict[str, dict]:
    """The jobs in tasks of a few logs (:func:`task_batches`, :class:`_Tasks`), rows gathered in batches of
    finished tasks.

    Each batch is what has finished since the last one, fetched with one ``gather``; a batch holding a task that
    failed (Dask gave up on it after its workers died) is fetched one by one. A log of a failed task whose table
    the task had written before it was lost is done (:func:`written_in_run`: its row from the table); every other
    one is tried again alone, one log at a time: a worker that dies takes every task queued on it down with it
    (they all count a failure), so only the log that kills a worker on its own becomes a failed row.
    """
    from distributed import as_completed

    run = _Tasks(client, stamps, out_dir, every, submit)
    futures = run.map(task_batches(jobs, threads))
    rows: dict[str, dict] = {}
    bar = _Progress(len(jobs), skipped) if progress else None
    cycles, first = 0, time.perf_counter()
    finished = as_completed(futures)
    try:
        for batch in finished.batches():
            for future, task_rows in run.results(batch):
                run.alone.discard(future.key)
                for row in task_rows:
                    rows[row["log"]] = row
                    cycles += int(row.get("cycles") or 0)
                    if bar is not None:
                        bar.update(row, cycles / max(time.perf_counter() - first, 1e-9))
            retry = run.try_lost_alone()
            if retry is not None:
                finished.add(retry)
    finally:
        if bar is not None:
            bar.close()
    return rows


class _Progress:
    """rich progress: logs done / failed / remaining and the fleet's cycles/s."""

    def __init__(self, total: int, skipped: int):
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        self.total, self.done, self.failed = total, 0, 0
        self.bar = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                            TimeElapsedColumn(), transient=False)
        self.bar.start()
        self.task = self.bar.add_task(self._text(0.0) + (f" ({skipped} complete from before)" if skipped else ""),
                                      total=total)
        self.skipped = skipped

    def _text(self, rate: float) -> str:
        return (f"logs: {self.done} done, {self.failed} failed, {self.total - self.done - self.failed} remaining,"
                f" {rate:,.0f} cycles/s")

    def update(self, row: dict, rate: float) -> None:
        if row["status"] == "ok":
            self.done += 1
        else:
            self.failed += 1
        self.bar.update(self.task, advance=1, description=self._text(rate))

    def close(self) -> None:
        self.bar.stop()


# ---------------------------------------------------------------------------------------------- summary
SUMMARY_COLUMNS = (
    "log", "vehicle", "status", "start_time", "duration_s", "cycles", "cf_n_per_rad", "cf_std_n_per_rad",
    "cr_n_per_rad", "cr_std_n_per_rad", "converged_fraction", "cf_valid_fraction", "cr_valid_fraction",
    "beta_valid_fraction", *(f"beta_p{p}_deg" for p in BETA_PERCENTILES), "abs_beta_p99_deg", "e2e_errors",
    "timeouts", "overruns", "beta_rms_deg", "cf_bias_pct", "cr_bias_pct", "error")


def summary_frame_columns(rows: list[dict]) -> list[str]:
    keys: list[str] = []
    for row in rows:
        for key in row:
            if key not in keys:
                keys.append(key)
    return keys


def write_summary(rows: list[dict], out_dir: Path) -> dict[str, Path]:
    """summary.parquet (every field of every row) and summary.md (the main columns), both atomically."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    keys = summary_frame_columns(rows)
    data = {key: [row.get(key) for row in rows] for key in keys}
    table = pa.table({key: pa.array(values) if any(v is not None for v in values) else pa.nulls(len(values),
                      pa.string()) for key, values in data.items()})
    parquet = out_dir / "summary.parquet"
    write_atomically(parquet, lambda temp: pq.write_table(table, temp))
    markdown = out_dir / "summary.md"
    text = summary_markdown(rows)
    write_atomically(markdown, lambda temp: temp.write_text(text, encoding="utf-8"))
    return {"summary_parquet": parquet, "summary_md": markdown}


def _cell(value) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        if not math.isfinite(value):
            return ""
        return f"{value:.0f}" if abs(value) >= 1000 else f"{value:.3g}"
    return str(value).replace("|", "\\|")


def summary_markdown(rows: list[dict]) -> str:
    ok = [r for r in rows if r["status"] == "ok"]
    failed = [r for r in rows if r["status"] != "ok"]
    lines = ["# Fleet summary", "",
             f"{len(rows)} logs: {len(ok)} ok, {len(failed)} failed; "
             f"{sum(int(r.get('cycles') or 0) for r in ok):,} cycles. C in N/rad per tire, β in degrees, "
             "fractions of all cycles; truth metrics where a truth file sits beside the log.", ""]
    header = [c for c in SUMMARY_COLUMNS if c != "error"]
    lines.append("| " + " | ".join(header) + " |")
    lines.append("|" + "---|" * len(header))
    for row in ok:
        lines.append("| " + " | ".join(_cell(row.get(c)) for c in header) + " |")
    if failed:
        lines += ["", "## Failed", "", "| log | vehicle | error |", "|---|---|---|"]
        for row in failed:
            lines.append(f"| {_cell(row['log'])} | {_cell(row.get('vehicle'))} | {_cell(row.get('error'))} |")
    return "\n".join(lines) + "\n"


def plot_trends(rows: list[dict], out_dir: Path) -> dict[str, Path]:
    """One PNG per vehicle: final C_f and C_r of each log against its start time, with +-1 std bands."""
    from estimator.plot import _pyplot

    by_vehicle: dict[str, list[dict]] = {}
    for row in rows:
        if row["status"] == "ok":
            by_vehicle.setdefault(row["vehicle"], []).append(row)
    if not by_vehicle:
        return {}
    plt = _pyplot()
    folder = out_dir / "trends"
    folder.mkdir(exist_ok=True)
    paths = {}
    for vehicle, items in sorted(by_vehicle.items()):
        items = sorted(items, key=lambda r: r["start_time_s"])
        when = [datetime.fromtimestamp(r["start_time_s"], tz=timezone.utc) for r in items]
        fig, ax = plt.subplots(figsize=(10, 4), constrained_layout=True)
        for key, label, color in (("cf", "C_f", "tab:blue"), ("cr", "C_r", "tab:orange")):
            value = np.array([r[f"{key}_n_per_rad"] for r in items])
            std = np.array([r[f"{key}_std_n_per_rad"] for r in items])
            valid = np.array([bool(r[f"{key}_valid_final"]) for r in items])
            ax.fill_between(when, value - std, value + std, color=color, alpha=0.2, lw=0)
            ax.plot(when, value, "-", color=color, lw=1, label=f"{label} (±1 std)")
            ax.plot([w for w, v in zip(when, valid) if v], value[valid], "o", color=color, ms=4)
            ax.plot([w for w, v in zip(when, valid) if not v], value[~valid], "x", color=color, ms=5)
        ax.set_ylabel("cornering stiffness per tire [N/rad]")
        ax.set_xlabel("log start (UTC)" + ("" if items[0]["start_time_source"] == "log" else ", from file mtime"))
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=8, title="o valid at the end, x not", title_fontsize=8)
        fig.suptitle(f"{vehicle}: final C_f, C_r per log ({len(items)} logs)")
        safe = "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in vehicle) or "vehicle"
        path = folder / f"{safe}.png"
        write_atomically(path, lambda temp: fig.savefig(temp, dpi=90, format="png"))
        plt.close(fig)
        paths[f"trend_{vehicle}"] = path
    return paths
