"""Accuracy of the estimates against firmware_sim ground truth.

Every published estimate is compared with the truth at its own instant (the 100 Hz truth interpolated
linearly). The windows are defined from the truth only, and their definitions are written into the report:

* excited: ``|a_y| > 0.5 m/s^2`` or ``|delta_f| > 0.005 rad``, and ``v_x`` above 3 m/s;
* excitation start: the first excited sample ("steering starts");
* beta window: excited samples from 1 s after the excitation start;
* stiffness window: every sample from 1 s after the excitation start, except each recovery period (from a
  stiffness change until 1 s after excitation resumes after it), which the convergence figures cover;
* straight sections: runs of at least 1 s with no excitation within 0.5 s of them.

Errors: ``e_beta = beta_est - beta_true`` [deg]; ``e_C = (C_est - C_true) / C_true`` [%].
Convergence time: from a reference instant, the time until ``|e_C|`` enters 10 % and stays there for 1 s
(or until the next stiffness change or the end of the run, if sooner). Drift: the largest change of the estimate within a straight
section, relative to its value at the section's start [%].
"""
from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from estimator.errors import EstimatorError
from estimator.kernels.slots import OUT

# window thresholds (truth)
EXCITED_LAT_ACCEL_MPS2 = 0.5  # [m/s^2]
EXCITED_STEER_RAD = 0.005  # [rad] road-wheel angle
MIN_SPEED_MPS = 3.0  # [m/s]
SETTLE_S = 1.0  # [s] after the excitation starts (and resumes after a change)
STRAIGHT_MARGIN_S = 0.5  # [s] no excitation this close to a straight section
STRAIGHT_MIN_S = 1.0  # [s]
CONVERGED_PCT = 10.0  # [%]
CONVERGED_HOLD_S = 1.0  # [s] the error must stay within CONVERGED_PCT this long (or until the next change)
# a stiffness change: mu moving (a road change), or a jump of the true stiffness within one truth sample
MU_STEP = 0.05  # [-] total change of mu
STIFFNESS_STEP_REL = 0.02  # [-] per truth sample
EVENT_MERGE_S = 0.5  # [s] steps closer than this are one change

WINDOW_DEFINITIONS = {
    "excited": f"|a_y| > {EXCITED_LAT_ACCEL_MPS2} m/s^2 or |delta_f| > {EXCITED_STEER_RAD} rad (truth), "
               f"and v_x > {MIN_SPEED_MPS} m/s",
    "excitation_start": "first excited truth sample (steering starts)",
    "beta": f"excited samples from {SETTLE_S} s after the excitation start; e = beta_est - beta_true [deg]",
    "stiffness": f"all samples with v_x > {MIN_SPEED_MPS} m/s from {SETTLE_S} s after the excitation start, "
                 f"without the recovery periods (stiffness change -> {SETTLE_S} s after excitation resumes); "
                 "e = (C_est - C_true) / C_true [%]; within_3std_of_valid: share of those with *_VALID = 1 and "
                 "|C_est - C_true| <= 3 *_STD",
    "stiffness_change": f"start of a change of mu by more than {MU_STEP} (a step or a ramp), or a jump of "
                        f"|delta C_true| / C_true > {STIFFNESS_STEP_REL} within one truth sample; changes closer "
                        f"than {EVENT_MERGE_S} s are one",
    "convergence": f"time from the reference until |e_C| <= {CONVERGED_PCT} % and stays so for {CONVERGED_HOLD_S} s "
                   "(or until the next change or the end, if sooner); reference = excitation start, or the change "
                   "and the resumed excitation after it",
    "straight": f"runs of >= {STRAIGHT_MIN_S} s with no excited sample within {STRAIGHT_MARGIN_S} s; drift = max "
                "|C_est(t) - C_est(t0)| / C_est(t0) inside the run [%]",
}


@dataclass
class Estimates:
    """Estimator outputs over time, in the units of the output DBC (deg, N/rad); t [s] on the log's clock."""

    t: np.ndarray
    beta_deg: np.ndarray
    beta_raw_deg: np.ndarray
    beta_std_deg: np.ndarray
    cf: np.ndarray  # [N/rad] per tire
    cr: np.ndarray
    cf_std: np.ndarray
    cr_std: np.ndarray
    cf_valid: np.ndarray  # bool
    cr_valid: np.ndarray
    beta_valid: np.ndarray

    @classmethod
    def from_outputs(cls, t: np.ndarray, outputs: np.ndarray) -> "Estimates":
        """From the kernels' OUT rows [n, N_OUTPUTS] (SI, rad) at times t [s]."""
        outputs = np.asarray(outputs, dtype=np.float64)
        return cls(
            t=np.asarray(t, dtype=np.float64),
            beta_deg=np.degrees(outputs[:, OUT.BETA]),
            beta_raw_deg=np.degrees(outputs[:, OUT.BETA_RAW]),
            beta_std_deg=np.degrees(outputs[:, OUT.BETA_STD]),
            cf=outputs[:, OUT.CF].copy(), cr=outputs[:, OUT.CR].copy(),
            cf_std=outputs[:, OUT.CF_STD].copy(), cr_std=outputs[:, OUT.CR_STD].copy(),
            cf_valid=outputs[:, OUT.CF_VALID] > 0.5, cr_valid=outputs[:, OUT.CR_VALID] > 0.5,
            beta_valid=outputs[:, OUT.BETA_VALID] > 0.5,
        )

    @classmethod
    def from_frames(cls, timestamps: np.ndarray, ids: np.ndarray, data: np.ndarray,
                    dbc_path: str | Path | None = None) -> "Estimates":
        """Decode EST_STIFFNESS / EST_SIDESLIP frames (cantools) into estimates, one row per EST_SIDESLIP.

        Each row carries the latest EST_STIFFNESS at or before it. Other frames are ignored.
        """
        import cantools

        if dbc_path is None:
            from estimator.dbc import ESTIMATOR_DBC as dbc_path
        db = cantools.database.load_file(str(dbc_path))
        stiffness = db.get_message_by_name("EST_STIFFNESS")
        sideslip = db.get_message_by_name("EST_SIDESLIP")
        rows: list[tuple[float, ...]] = []
        last_c = (math.nan, math.nan, math.nan, math.nan, 0.0, 0.0)
        for t, can_id, payload in zip(np.asarray(timestamps).tolist(), np.asarray(ids).tolist(),
                                      np.asarray(data, dtype=np.uint8)):
            if can_id == stiffness.frame_id:
                s = stiffness.decode(payload.tobytes(), decode_choices=False)
                last_c = (s["CF"], s["CR"], s["CF_STD"], s["CR_STD"], s["CF_VALID"], s["CR_VALID"])
            elif can_id == sideslip.frame_id:
                s = sideslip.decode(payload.tobytes(), decode_choices=False)
                rows.append((t, s["BETA"], s["BETA_RAW"], s["BETA_STD"], *last_c, s["BETA_VALID"]))
        if not rows:
            raise EstimatorError("no EST_SIDESLIP frame among the frames given")
        a = np.asarray(rows, dtype=np.float64)
        return cls(t=a[:, 0], beta_deg=a[:, 1], beta_raw_deg=a[:, 2], beta_std_deg=a[:, 3],
                   cf=a[:, 4], cr=a[:, 5], cf_std=a[:, 6], cr_std=a[:, 7],
                   cf_valid=a[:, 8] > 0.5, cr_valid=a[:, 9] > 0.5, beta_valid=a[:, 10] > 0.5)


TRUTH_COLUMNS = ("t", "beta_deg", "cf_n_per_rad", "cr_n_per_rad")  # the columns evaluate() needs


class TruthError(EstimatorError, ValueError):
    """A truth CSV that cannot be used (bad user input); the message names the file, column and row/line."""


def load_truth(path: str | Path) -> dict[str, np.ndarray]:
    """The firmware_sim truth CSV as a dict of float arrays (one per column).

    TruthError (one line naming the file, column and row/line) if the file is empty or not UTF-8, has no data
    row, a row of the wrong length, a cell that is not a finite number, or a time column ``t`` [s] that does
    not strictly increase.
    """
    path = Path(path)
    header, lines, rows = _truth_records(path)
    names = [name.strip() for name in header]
    for column in TRUTH_COLUMNS:
        if column not in names:
            raise TruthError(f"{path}: truth CSV lacks the column {column!r} (header on line 1)")
    if not rows:
        raise TruthError(f"{path}: truth CSV has a header but no data row (line 2)")
    for row, cells in enumerate(rows):
        if len(cells) != len(names):
            raise TruthError(f"{path}: row {row + 1} (line {lines[row]}): {len(cells)} cells, the header has "
                             f"{len(names)}")
    values = _truth_values(path, names, lines, rows)
    truth = {name: values[:, i] for i, name in enumerate(names)}
    steps = np.flatnonzero(np.diff(truth["t"]) <= 0.0)
    if steps.size:
        row = int(steps[0]) + 1
        raise TruthError(f"{path}: column 't', row {row + 1} (line {lines[row]}): time not increasing "
                         f"({float(truth['t'][row])!r} after {float(truth['t'][row - 1])!r})")
    return truth


def _truth_records(path: Path) -> tuple[list[str], list[int], list[list[str]]]:
    """(header, the line number of each data row, the data rows) of a CSV, blank lines skipped."""
    try:
        data = path.read_bytes()
        reader = csv.reader(io.StringIO(data.decode("utf-8"), newline=""))
        header = next(reader, None)
        lines, rows = [], []
        for cells in reader:
            if cells:
                lines.append(reader.line_num)
                rows.append(cells)
    except OSError as exc:
        raise TruthError(f"{path}: cannot read truth CSV: {exc.strerror or exc}") from exc
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        raise TruthError(f"{path}: line {line}: truth CSV is not UTF-8 text (byte {exc.start} of the file: "
                         f"{exc.reason})") from exc
    except csv.Error as exc:
        raise TruthError(f"{path}: line {reader.line_num}: truth CSV is not CSV text ({exc})") from exc
    if header is None:
        raise TruthError(f"{path}: truth CSV is empty (no header line, no data)")
    return header, lines, rows


def _truth_values(path: Path, names: list[str], lines: list[int], rows: list[list[str]]) -> np.ndarray:
    """The cells as float64 [rows, columns]; TruthError naming the first cell that is not a finite number."""
    def where(row: int, column: int) -> str:
        return f"{path}: column {names[column]!r}, row {row + 1} (line {lines[row]}): {rows[row][column].strip()!r}"

    def number(row: int, column: int) -> float:
        try:
            return float(rows[row][column])
        except ValueError:
            raise TruthError(f"{where(row, column)} is not a number") from None

    try:
        values = np.asarray(rows, dtype=np.float64)
    except ValueError:
        values = np.array([[number(row, column) for column in range(len(names))] for row in range(len(rows))])
    bad = np.argwhere(~np.isfinite(values))
    if bad.size:
        raise TruthError(f"{where(int(bad[0][0]), int(bad[0][1]))} is not a finite number (a missing sample?)")
    return values


def _lateral_accel(truth: dict[str, np.ndarray]) -> np.ndarray:
    """a_y [m/s^2] from the truth (its own column, else dv_y/dt + v_x gamma)."""
    if "ay_mps2" in truth:
        return truth["ay_mps2"]
    t = truth["t"]
    return np.gradient(truth["vy_mps"], t) + truth["vx_mps"] * np.radians(truth["yaw_rate_deg_s"])


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) index pairs of the True runs of a boolean array."""
    padded = np.concatenate(([False], mask, [False])).astype(np.int8)
    edges = np.flatnonzero(np.diff(padded))
    return list(zip(edges[0::2].tolist(), edges[1::2].tolist()))


def _dilate(mask: np.ndarray, samples: int) -> np.ndarray:
    if samples <= 0 or not mask.any():
        return mask.copy()
    kernel = np.ones(2 * samples + 1)
    return np.convolve(mask.astype(np.float64), kernel, mode="same") > 0.5


def stiffness_changes(truth: dict[str, np.ndarray]) -> list[float]:
    """Start times [s] of road / stiffness changes in the truth (see WINDOW_DEFINITIONS['stiffness_change'])."""
    t = truth["t"]
    starts: list[float] = []
    if "mu" in truth:  # a road change: mu moves (a step or a short ramp) by more than MU_STEP in all
        mu = truth["mu"]
        moving = np.flatnonzero(np.abs(np.diff(mu)) > 1e-6)
        group: list[int] = []
        for i in moving.tolist() + [None]:
            if group and (i is None or t[i] - t[group[-1]] > EVENT_MERGE_S):
                if abs(mu[group[-1] + 1] - mu[group[0]]) > MU_STEP:
                    starts.append(float(t[group[0] + 1]))
                group = []
            if i is not None:
                group.append(i)
    for column in ("cf_n_per_rad", "cr_n_per_rad"):  # a step of the stiffness itself
        c = truth[column]
        jumps = np.abs(np.diff(c)) > STIFFNESS_STEP_REL * np.maximum(np.abs(c[:-1]), 1.0)
        starts += [float(t[i + 1]) for i in np.flatnonzero(jumps).tolist()]
    events: list[float] = []
    for start in sorted(starts):
        if not events or start - events[-1] > EVENT_MERGE_S:
            events.append(start)
    return events


def _error_stats(error: np.ndarray) -> dict[str, float | None]:
    if error.size == 0:
        return {"bias": None, "mean_abs": None, "max_abs": None}
    return {"bias": float(np.mean(error)), "mean_abs": float(np.mean(np.abs(error))),
            "max_abs": float(np.max(np.abs(error)))}


def _round(value: float | None, digits: int = 4) -> float | None:
    return None if value is None or not math.isfinite(value) else round(float(value), digits)


def _convergence_time(t: np.ndarray, within: np.ndarray, start: int, stop: int) -> float | None:
    """Seconds from t[start] until `within` holds for CONVERGED_HOLD_S (or up to `stop`); None if never."""
    segment = within[start:stop]
    if segment.size == 0:
        return None
    times = t[start:stop]
    outside = np.flatnonzero(~segment)
    candidates = np.flatnonzero(segment)
    # the first sample outside at or after each candidate (segment.size: none before `stop`)
    next_outside = np.append(outside, segment.size)[np.searchsorted(outside, candidates)]
    end_time = np.where(next_outside < segment.size, times[np.minimum(next_outside, segment.size - 1)], np.inf)
    holds = (end_time - times[candidates] >= CONVERGED_HOLD_S - 1e-9) | (next_outside == segment.size)
    if not holds.any():
        return None
    return float(times[candidates[np.argmax(holds)]] - times[0])


def truth_at(truth: dict[str, np.ndarray], t: np.ndarray) -> dict[str, np.ndarray]:
    """Every truth column linearly interpolated at times t [s] (the truth is smooth at 100 Hz)."""
    t_truth = np.asarray(truth["t"], dtype=np.float64)
    sampled = {name: np.interp(t, t_truth, np.asarray(values, dtype=np.float64))
               for name, values in truth.items() if name != "t" and np.ndim(values) == 1
               and np.shape(values)[0] == t_truth.shape[0]}
    if "ay_mps2" not in sampled and {"vy_mps", "vx_mps", "yaw_rate_deg_s"} <= set(truth):
        sampled["ay_mps2"] = np.interp(t, t_truth, _lateral_accel(truth))
    sampled["t"] = np.asarray(t, dtype=np.float64)
    return sampled


def _excited_samples(sampled: dict[str, np.ndarray], t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(moving, excited) masks over the instants t from the truth sampled there (WINDOW_DEFINITIONS['excited'])."""
    vx = sampled.get("vx_mps", np.full(t.shape, np.inf))
    steer = sampled.get("steer_rad", np.zeros(t.shape))
    ay = sampled.get("ay_mps2", np.zeros(t.shape))
    moving = vx > MIN_SPEED_MPS
    excited = ((np.abs(ay) > EXCITED_LAT_ACCEL_MPS2) | (np.abs(steer) > EXCITED_STEER_RAD)) & moving
    return moving, excited


def _beta_report(beta_true: np.ndarray, values: dict[str, np.ndarray], beta_mask: np.ndarray) -> dict:
    """RMS and max error [deg] of the published and the raw beta over beta_mask, its samples, valid share."""
    beta = {}
    for name, series in (("", values["beta_deg"]), ("raw_", values["beta_raw_deg"])):
        error = series[beta_mask] - beta_true[beta_mask]
        beta[f"{name}rms_deg"] = _round(float(np.sqrt(np.mean(error ** 2))) if error.size else None)
        beta[f"{name}max_deg"] = _round(float(np.max(np.abs(error))) if error.size else None)
    beta["samples"] = int(beta_mask.sum())
    beta["valid_fraction"] = _round(float(np.mean(values["beta_valid"][beta_mask]))
                                    if beta_mask.any() else None, 3)
    return beta


def _recovery_periods(t: np.ndarray, excited: np.ndarray, events: list[float]) -> tuple[np.ndarray, list]:
    """(mask of the recovery periods, the time [s] excitation resumes after each change or None)."""
    recovery = np.zeros(t.shape, dtype=bool)
    resumes: list[float | None] = []
    for event in events:
        after = np.flatnonzero(excited & (t >= event))
        resume = float(t[after[0]]) if after.size else None
        resumes.append(resume)
        recovery |= (t >= event) & (t < (resume + SETTLE_S if resume is not None else math.inf))
    return recovery, resumes


def _stiffness_report(values: dict[str, np.ndarray], axle: str, c_true: np.ndarray,
                      stiffness_mask: np.ndarray) -> tuple[dict, np.ndarray]:
    """(error figures [%] of one axle's stiffness over stiffness_mask, mask of |e_C| <= CONVERGED_PCT)."""
    c_est = values[axle]
    error_pct = 100.0 * (c_est - c_true) / c_true
    stats = _error_stats(error_pct[stiffness_mask])
    judged = stiffness_mask & values[f"{axle}_valid"]
    # issue 10 item 3: the published std is calibrated when the truth lies within 3 std while valid
    consistent = np.abs(c_est - c_true)[judged] <= 3.0 * values[f"{axle}_std"][judged]
    report = {
        "bias_pct": _round(stats["bias"], 3), "mean_abs_pct": _round(stats["mean_abs"], 3),
        "max_abs_pct": _round(stats["max_abs"], 3), "samples": int(stiffness_mask.sum()),
        "valid_fraction": _round(float(np.mean(values[f"{axle}_valid"][stiffness_mask]))
                                 if stiffness_mask.any() else None, 3),
        "within_3std_of_valid": _round(float(np.mean(consistent)), 4) if judged.any() else None,
    }
    within = np.abs(np.nan_to_num(error_pct, nan=np.inf)) <= CONVERGED_PCT
    return report, within


def _convergence_entries(axle: str, t: np.ndarray, within: np.ndarray, boundaries: list[float],
                         resumes: list) -> list[dict]:
    """One axle's convergence times [s] from each reference: boundaries = [excitation start] + changes."""
    entries = []
    for k, reference in enumerate(boundaries):
        if not math.isfinite(reference):
            continue
        stop_time = boundaries[k + 1] if k + 1 < len(boundaries) else math.inf
        start = int(np.searchsorted(t, reference))
        stop = int(np.searchsorted(t, stop_time)) if math.isfinite(stop_time) else t.size
        entry = {"axle": axle, "event": "start" if k == 0 else "change", "t_event_s": _round(reference, 3),
                 "after_event_s": _round(_convergence_time(t, within, start, stop), 3)}
        if k > 0:
            resume = resumes[k - 1]
            entry["t_excitation_s"] = _round(resume, 3)
            if resume is not None:
                entry["after_excitation_s"] = _round(
                    _convergence_time(t, within, int(np.searchsorted(t, resume)), stop), 3)
            else:
                entry["after_excitation_s"] = None
        entries.append(entry)
    return entries


def _drift_report(t: np.ndarray, not_straight: np.ndarray, values: dict[str, np.ndarray]) -> dict:
    """The straight sections [s] (away from every not_straight sample) and the largest drift [%] in them."""
    dt = float(np.median(np.diff(t))) if t.size > 1 else 0.01
    near_excitation = _dilate(not_straight, int(round(STRAIGHT_MARGIN_S / dt)))
    sections = [(a, b) for a, b in _runs(~near_excitation) if (b - a) * dt >= STRAIGHT_MIN_S - 1e-9]
    drift = {"sections_s": [[_round(float(t[a]), 3), _round(float(t[b - 1]), 3)] for a, b in sections]}
    for axle in ("cf", "cr"):
        worst = None
        for a, b in sections:
            section = values[axle][a:b]
            change = 100.0 * np.max(np.abs(section - section[0])) / abs(section[0]) if section[0] else math.inf
            worst = change if worst is None else max(worst, change)
        drift[f"{axle}_pct"] = _round(worst, 3)
    return drift


def evaluate(truth: dict[str, np.ndarray], est: Estimates) -> dict:
    """All accuracy figures of one run (a JSON-ready dict; units in the key names).

    Every published estimate inside the truth's time span is compared with the truth at its own instant.
    """
    t_truth = np.asarray(truth["t"], dtype=np.float64)
    inside = (est.t >= t_truth[0] - 1e-9) & (est.t <= t_truth[-1] + 1e-9)
    if not inside.any():
        raise EstimatorError("the estimates do not overlap the truth in time")
    t = est.t[inside]
    sampled = truth_at(truth, t)
    moving, excited = _excited_samples(sampled, t)
    values = {name: np.asarray(getattr(est, name))[inside] for name in
              ("beta_deg", "beta_raw_deg", "cf", "cr", "cf_std", "cr_std", "cf_valid", "cr_valid", "beta_valid")}
    report: dict = {"windows": dict(WINDOW_DEFINITIONS), "duration_s": _round(float(t_truth[-1] - t_truth[0]), 3),
                    "estimates": int(t.size)}
    excited_idx = np.flatnonzero(excited)
    if excited_idx.size == 0:
        report["excitation_start_s"] = None
        report["note"] = "no excitation in the truth: only drift is evaluated"
        excitation_start = math.inf
    else:
        excitation_start = float(t[excited_idx[0]])
        report["excitation_start_s"] = _round(excitation_start, 3)
    settled = t >= excitation_start + SETTLE_S

    # beta over the excited windows
    report["beta"] = _beta_report(sampled["beta_deg"], values, excited & settled)

    # stiffness: changes, recovery periods, errors, convergence
    events = stiffness_changes(sampled)
    report["stiffness_changes_s"] = [_round(e, 3) for e in events]
    recovery, resumes = _recovery_periods(t, excited, events)
    stiffness_mask = settled & moving & ~recovery
    convergence = []
    for axle, column in (("cf", "cf_n_per_rad"), ("cr", "cr_n_per_rad")):
        report[axle], within = _stiffness_report(values, axle, sampled[column], stiffness_mask)
        convergence += _convergence_entries(axle, t, within, [excitation_start] + events, resumes)
    report["convergence"] = convergence

    # drift over straight sections
    report["drift"] = _drift_report(t, excited | ~moving, values)
    return report


def table_rows(report: dict) -> list[tuple[str, str]]:
    """(figure, value) pairs for a printed table."""
    def fmt(value, unit="", digits=3):
        return "n/a" if value is None else f"{value:.{digits}f}{unit}"

    rows = [("excitation start", fmt(report.get("excitation_start_s"), " s", 2))]
    beta = report["beta"]
    rows += [("beta RMS / max", f"{fmt(beta['rms_deg'], '')} / {fmt(beta['max_deg'], ' deg')}"),
             ("beta raw RMS / max", f"{fmt(beta['raw_rms_deg'], '')} / {fmt(beta['raw_max_deg'], ' deg')}")]
    for axle, label in (("cf", "C_f"), ("cr", "C_r")):
        m = report[axle]
        rows.append((f"{label} bias / mean|e| / max|e|",
                     f"{fmt(m['bias_pct'], '', 2)} / {fmt(m['mean_abs_pct'], '', 2)} / {fmt(m['max_abs_pct'], ' %', 2)}"))
    for entry in report["convergence"]:
        label = f"{'C_f' if entry['axle'] == 'cf' else 'C_r'} to 10 % after {entry['event']} @ {entry['t_event_s']} s"
        value = fmt(entry["after_event_s"], " s", 2)
        if "after_excitation_s" in entry:
            value += f" ({fmt(entry['after_excitation_s'], ' s', 2)} after steering resumes)"
        rows.append((label, value))
    drift = report["drift"]
    rows.append(("straight drift C_f / C_r", f"{fmt(drift['cf_pct'], '', 2)} / {fmt(drift['cr_pct'], ' %', 2)}"
                 f" over {len(drift['sections_s'])} sections"))
    return rows


def print_table(report: dict, title: str = "accuracy against truth", console=None) -> None:
    """The metrics as a rich table."""
    _print_rows(table_rows(report), title, console)


def _print_rows(rows: list[tuple[str, str]], title: str, console=None, width: int | None = None) -> None:
    """(figure, value) rows as a two-column rich table, on console or a new one ``width`` wide."""
    from rich.console import Console
    from rich.table import Table

    table = Table(title=title)
    table.add_column("figure")
    table.add_column("value", justify="right")
    for name, value in rows:
        table.add_row(name, value)
    (console or Console(width=width)).print(table)


# ---------------------------------------------------------------- real data (a measured run, truth = beta only)

LAT_ACCEL_BANDS_MPS2 = ((0.0, 4.0), (4.0, 8.0), (8.0, math.inf))  # [m/s^2] bands of the measured |a_y|
STIFFNESS_SETTLE_S = 30.0  # [s] C_f, C_r figures from this long after the first estimate
STIFFNESS_PERCENTILES = (1, 5, 50, 95, 99)
CLAMP_TOLERANCE_REL = 1e-6  # an estimate this close to a clamp touches it
MEDIAN_BAND_REL = 0.15  # share of C within +/-15 % of its own median


def _band_label(lo: float, hi: float) -> str:
    return f"<{hi:g}" if lo == 0.0 else (f">{lo:g}" if not math.isfinite(hi) else f"{lo:g}-{hi:g}")


def _beta_figures(error_deg: np.ndarray, valid: np.ndarray, std_deg: np.ndarray) -> dict:
    n = int(error_deg.size)
    consistent = np.abs(error_deg[valid]) <= 3.0 * std_deg[valid]
    return {
        "samples": n,
        "rmse_deg": _round(float(np.sqrt(np.mean(error_deg ** 2)))) if n else None,
        "max_abs_deg": _round(float(np.max(np.abs(error_deg)))) if n else None,
        "valid_fraction": _round(float(np.mean(valid)), 4) if n else None,
        "valid_samples": int(valid.sum()),
        "rmse_valid_deg": _round(float(np.sqrt(np.mean(error_deg[valid] ** 2)))) if valid.any() else None,
        "within_3std_of_valid": _round(float(np.mean(consistent)), 4) if valid.any() else None,
    }


def _stiffness_figures(c: np.ndarray, bounds: tuple[float, float] | None) -> dict:
    if c.size == 0:
        return {"samples": 0}
    median = float(np.median(c))
    out = {"samples": int(c.size),
           **{f"p{p}_n_per_rad": _round(float(np.percentile(c, p)), 1) for p in STIFFNESS_PERCENTILES},
           "min_n_per_rad": _round(float(np.min(c)), 1), "max_n_per_rad": _round(float(np.max(c)), 1),
           "within_15pct_of_median": _round(float(np.mean(np.abs(c - median) <= MEDIAN_BAND_REL * abs(median))), 4)}
    if bounds is not None:
        lo, hi = bounds
        at_lo = c <= lo * (1.0 + CLAMP_TOLERANCE_REL)
        at_hi = c >= hi * (1.0 - CLAMP_TOLERANCE_REL)
        out.update({"clamp_min_n_per_rad": lo, "clamp_max_n_per_rad": hi,
                    "touches_clamp": bool(at_lo.any() or at_hi.any()),
                    "at_min_fraction": _round(float(np.mean(at_lo)), 4),
                    "at_max_fraction": _round(float(np.mean(at_hi)), 4)})
    return out


def real_data_metrics(est, truth_t, truth_beta_rad, lat_accel_mps2=None, *,
                      stiffness_bounds: tuple[float, float] | None = None,
                      settle_s: float = STIFFNESS_SETTLE_S) -> dict:
    """Accuracy on a measured run whose only truth is beta (a JSON-ready dict; units in the key names).

    ``truth_t`` [s], ``truth_beta_rad`` [rad] and ``lat_accel_mps2`` (the measured a_y, or None) share one time
    grid; they are interpolated linearly to every published estimate's instant inside the truth's span. The error
    is ``e = BETA - beta_true`` [deg] over every sample (valid or not): RMSE and max |e|, overall and in bands of
    the measured |a_y| (< 4, 4-8, > 8 m/s^2); the share of samples with BETA_VALID = 1; the share of the valid
    ones with |e| <= 3 BETA_STD. C_f, C_r: percentiles and the clamp contacts of every estimate from ``settle_s``
    after the first one (``stiffness_bounds`` = the config's clamps).

    ``est`` is an :class:`Estimates`, or a replay result (anything with ``estimates()``; its config's clamps are
    then the default ``stiffness_bounds``).
    """
    if not isinstance(est, Estimates):
        if stiffness_bounds is None and getattr(est, "config", None) is not None:
            tuning = est.config.tuning
            stiffness_bounds = (tuning.stiffness_min_n_per_rad, tuning.stiffness_max_n_per_rad)
        est = est.estimates()
    truth_t = np.asarray(truth_t, dtype=np.float64)
    inside = (est.t >= truth_t[0] - 1e-9) & (est.t <= truth_t[-1] + 1e-9)
    if not inside.any():
        raise EstimatorError("the estimates do not overlap the truth in time")
    t = est.t[inside]
    error = est.beta_deg[inside] - np.degrees(np.interp(t, truth_t, np.asarray(truth_beta_rad, dtype=np.float64)))
    valid, std = est.beta_valid[inside], est.beta_std_deg[inside]
    report: dict = {"definitions": {
        "e": "BETA - beta_true [deg], truth interpolated linearly to each output cycle, every sample (valid or not)",
        "bands": "by the measured |a_y| (the column feeding IMU.LAT_ACCEL) at the same instant [m/s^2]",
        "within_3std_of_valid": "share of the BETA_VALID = 1 samples with |e| <= 3 BETA_STD",
        "stiffness": f"every published C_f, C_r from {settle_s:g} s after the first estimate; touches_clamp: within "
                     f"{CLAMP_TOLERANCE_REL:g} (relative) of [tuning] stiffness_min/max_n_per_rad"},
        "compared_s": [_round(float(t[0]), 3), _round(float(t[-1]), 3)],
        "stiffness_settle_s": settle_s,
        "estimates_outside_truth": int((~inside).sum()),
        "beta": _beta_figures(error, valid, std)}
    bands = {}
    if lat_accel_mps2 is not None:
        ay = np.abs(np.interp(t, truth_t, np.asarray(lat_accel_mps2, dtype=np.float64)))
        for lo, hi in LAT_ACCEL_BANDS_MPS2:
            mask = (ay >= lo) & (ay < hi) if lo == 0.0 else ((ay >= lo) & (ay <= hi) if math.isfinite(hi) else ay > lo)
            bands[_band_label(lo, hi)] = _beta_figures(error[mask], valid[mask], std[mask])
    report["beta_bands_lat_accel_mps2"] = bands
    settled = est.t >= est.t[0] + settle_s
    report["cf"] = _stiffness_figures(est.cf[settled], stiffness_bounds)
    report["cr"] = _stiffness_figures(est.cr[settled], stiffness_bounds)
    return report


def real_data_rows(report: dict) -> list[tuple[str, str]]:
    """(figure, value) pairs of :func:`real_data_metrics` for a printed table."""
    def fmt(value, digits=3):
        return "n/a" if value is None else f"{value:.{digits}f}"

    def beta_row(label, b):
        return (label, f"{fmt(b['rmse_deg'])} / {fmt(b['max_abs_deg'], 2)} deg, n {b['samples']}, valid "
                       f"{fmt(100 * b['valid_fraction'] if b['valid_fraction'] is not None else None, 1)} %, "
                       f"|e|<=3std {fmt(100 * b['within_3std_of_valid'] if b['within_3std_of_valid'] is not None else None, 1)} %")

    settle = report.get("stiffness_settle_s", STIFFNESS_SETTLE_S)
    rows = [beta_row("beta RMSE / max |e|, all", report["beta"])]
    rows += [beta_row(f"  |a_y| {label} m/s^2", b) for label, b in report["beta_bands_lat_accel_mps2"].items()]
    for axle, label in (("cf", "C_f"), ("cr", "C_r")):
        c = report[axle]
        if not c["samples"]:
            rows.append((f"{label} after {settle:g} s", "no samples"))
            continue
        clamp = ("" if "touches_clamp" not in c else
                 f", {'TOUCHES' if c['touches_clamp'] else 'off'} the clamps (min {100 * c['at_min_fraction']:.1f} %,"
                 f" max {100 * c['at_max_fraction']:.1f} %)")
        rows.append((f"{label} p5 / p50 / p95 after {settle:g} s",
                     f"{c['p5_n_per_rad']:.0f} / {c['p50_n_per_rad']:.0f} / {c['p95_n_per_rad']:.0f} N/rad, "
                     f"{100 * c['within_15pct_of_median']:.1f} % within 15 % of the median{clamp}"))
    return rows


def print_real_data_table(report: dict, title: str = "accuracy on real data", console=None) -> None:
    """The real-data metrics as a rich table (160 columns wide on a new console)."""
    _print_rows(real_data_rows(report), title, console, width=160)
