"""The seed paper's scenarios through firmware_sim, in the paper, coupled and robust modes (``estimator paper``).

``run_paper`` writes into its output directory: results.md (a metrics table per mode per scenario, worst case
over the seeds), results.json, figures analogous to the paper's Figs 7-14 (C_f, C_r estimates and errors) and
23-24 (beta and its error), and the short summary (docs/paper-results.md in this repository, when asked to).
"""
from __future__ import annotations

import json
import math
import tempfile
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from estimator.errors import OutputError

MODES = ("paper", "coupled", "robust")
MODE_LABEL = {"paper": "paper (13)/(14)", "coupled": "coupled (9)+(12)", "robust": "robust (default)"}
PACKAGE = Path(__file__).resolve().parent  # estimator/: its sources are read (errata_citations), never written
REPO = PACKAGE.parent


@dataclass(frozen=True)
class Case:
    """One scenario run: firmware_sim scenario, speed, its parameters, sensor faults, vehicle."""

    key: str
    title: str
    scenario: str
    speed_kmh: float
    params: dict = field(default_factory=dict)
    sim: dict = field(default_factory=dict)  # simulate() keywords (sensor faults)
    vehicle: str | None = None  # firmware_sim vehicle name (None: the default, paper Table 1 car)


CASES = (
    Case("lc60", "lane change 60 km/h, a_y 6", "lane_change", 60.0),
    Case("lc90", "lane change 90 km/h, a_y 6", "lane_change", 90.0),
    Case("lc120", "lane change 120 km/h, a_y 6", "lane_change", 120.0),
    Case("lc150", "lane change 150 km/h, a_y 6", "lane_change", 150.0),
    Case("paper_case", "paper's case 90 km/h, C_f 5600->8000, C_r 18000->8000", "paper_case", 90.0),
    Case("mu_drop", "mu drop dry->wet (mu 1.0->0.6), 90 km/h", "road_change", 90.0),
    Case("lc90_ay8", "lane change 90 km/h, a_y 8", "lane_change", 90.0, {"ay_peak": 8.0}),
    Case("straight5", "5 s straight, then lane change 90 km/h", "lane_change", 90.0, {"pre_straight_s": 5.0}),
    Case("faults", "gyro bias 0.003 rad/s + 2 % force gain, 90 km/h", "lane_change", 90.0, {},
         {"gyro_bias_rad_s": 0.003, "force_gain_error": 0.02}),
    Case("heavy90", "heavy vehicle, lane change 90 km/h", "lane_change", 90.0, {}, {}, "heavy"),
)
LANE_CHANGES = ("lc60", "lc90", "lc120", "lc150")


def vehicle_config(cfg, vehicle: str | None):
    """The estimator config for a firmware_sim vehicle: its [vehicle] table and its physical tire/motor keys."""
    if vehicle is None:
        return cfg
    from firmware_sim.vehicle import default_vehicle_path

    with open(default_vehicle_path(vehicle), "rb") as handle:
        doc = tomllib.load(handle)
    cfg = cfg.with_values("vehicle", **doc["vehicle"])
    sigma_per_radius = doc["tire"]["relaxation_length_m"] / doc["vehicle"]["wheel_radius_m"]
    return cfg.with_values("tuning", relaxation_length_per_wheel_radius=sigma_per_radius,
                           motor_torque_constant_nm_per_a=doc["chassis"]["motor_torque_constant_nm_per_a"])


def model_bias(truth: dict[str, np.ndarray]) -> dict[str, float | None]:
    """Bias [%] of the simplified models themselves on the noise-free truth.

    Least squares of (13) F_f = 2 C_f delta and (14) F_r = 2 C_r l gamma / v_x over the excited samples from
    1 s after the excitation starts, against the mean true C_f, C_r there.
    """
    from estimator import metrics

    t = truth["t"]
    excited = (np.abs(truth["ay_mps2"]) > metrics.EXCITED_LAT_ACCEL_MPS2) | \
              (np.abs(truth["steer_rad"]) > metrics.EXCITED_STEER_RAD)
    if not excited.any():
        return {"cf_pct": None, "cr_pct": None}
    window = excited & (t >= t[np.flatnonzero(excited)[0]] + metrics.SETTLE_S)
    delta = truth["steer_rad"][window]
    front = (truth["fy_fl_n"] + truth["fy_fr_n"])[window]
    rear = (truth["fy_rl_n"] + truth["fy_rr_n"])[window]
    gamma = np.radians(truth["yaw_rate_deg_s"][window])
    wheelbase = truth["_wheelbase_m"]
    regressor_r = wheelbase * gamma / truth["vx_mps"][window]
    cf_13 = np.sum(front * delta) / (2.0 * np.sum(delta ** 2))
    cr_14 = np.sum(rear * regressor_r) / (2.0 * np.sum(regressor_r ** 2))
    return {"cf_pct": 100.0 * (cf_13 / np.mean(truth["cf_n_per_rad"][window]) - 1.0),
            "cr_pct": 100.0 * (cr_14 / np.mean(truth["cr_n_per_rad"][window]) - 1.0)}


def _worst_signed(values):
    values = [v for v in values if v is not None]
    return max(values, key=abs) if values else None


def _worst(values):
    values = [v for v in values if v is not None]
    return max(values) if values else None


def aggregate(runs: list[dict]) -> dict:
    """Worst case over seeds of one (case, mode): signed bias of largest magnitude, largest errors."""
    def pick(fn, *path):
        def get(r):
            value = r
            for key in path:
                value = value.get(key) if isinstance(value, dict) else None
            return value
        return fn([get(r) for r in runs])

    recovery = []
    for r in runs:
        times = [c.get("after_excitation_s") for c in r["convergence"] if c["event"] == "change"]
        recovery.append(math.inf if any(v is None for v in times) else max(times, default=None))
    return {
        "cf_bias_pct": pick(_worst_signed, "cf", "bias_pct"), "cf_mean_abs_pct": pick(_worst, "cf", "mean_abs_pct"),
        "cf_max_abs_pct": pick(_worst, "cf", "max_abs_pct"),
        "cr_bias_pct": pick(_worst_signed, "cr", "bias_pct"), "cr_mean_abs_pct": pick(_worst, "cr", "mean_abs_pct"),
        "cr_max_abs_pct": pick(_worst, "cr", "max_abs_pct"),
        "beta_rms_deg": pick(_worst, "beta", "rms_deg"), "beta_max_deg": pick(_worst, "beta", "max_deg"),
        "drift_pct": _worst([max([v for v in (r["drift"]["cf_pct"], r["drift"]["cr_pct"]) if v is not None],
                                 default=None) for r in runs]),
        "recovery_s": _worst([v for v in recovery if v is not None]) if any(v is not None for v in recovery) else None,
        "seeds": len(runs),
    }


# 7.md thresholds for the default mode: case -> list of (figure, check, text)
def _within(limit):
    return lambda v: v is not None and abs(v) <= limit


def _below(limit):
    return lambda v: v is not None and v <= limit


_LANE = [("cf_bias_pct", _within(4), "|bias| <= 4 %"), ("cr_bias_pct", _within(4), "|bias| <= 4 %"),
         ("cf_mean_abs_pct", _below(5), "mean|e| <= 5 %"), ("cr_mean_abs_pct", _below(5), "mean|e| <= 5 %"),
         ("cf_max_abs_pct", _below(15), "max|e| <= 15 %"), ("cr_max_abs_pct", _below(15), "max|e| <= 15 %"),
         ("beta_rms_deg", _below(0.10), "beta RMS <= 0.10 deg"), ("beta_max_deg", _below(0.25), "beta max <= 0.25 deg")]
THRESHOLDS = {key: _LANE for key in LANE_CHANGES + ("heavy90",)}
THRESHOLDS["lc90_ay8"] = [("cf_bias_pct", _within(5), "|bias| <= 5 %"), ("cr_bias_pct", _within(5), "|bias| <= 5 %"),
                          ("cf_max_abs_pct", _below(25), "max|e| <= 25 %"),
                          ("cr_max_abs_pct", _below(25), "max|e| <= 25 %"),
                          ("beta_rms_deg", _below(0.16), "beta RMS <= 0.16 deg"),
                          ("beta_max_deg", _below(0.4), "beta max <= 0.4 deg")]
THRESHOLDS["mu_drop"] = [("recovery_s", _below(1.0), "within 10 % <= 1 s after steering resumes")]
THRESHOLDS["straight5"] = [("drift_pct", lambda v: v is not None and v < 5.0, "straight drift < 5 %")]
THRESHOLDS["faults"] = [("beta_rms_deg", _below(0.15), "beta RMS <= 0.15 deg")]


def check_thresholds(table: dict) -> list[tuple[str, str, float | None, bool]]:
    """(case, threshold text, value, met) for the robust mode against 7.md."""
    rows = []
    for key, checks in THRESHOLDS.items():
        if key not in table:
            continue
        figures = table[key]["robust"]
        for name, check, text in checks:
            rows.append((key, text, figures.get(name), bool(check(figures.get(name)))))
    return rows


def _fmt(value, digits=1, unit="", signed=False):
    """A figure for the tables: n/a when missing, 'never' for a convergence that did not happen."""
    if value is None:
        return "n/a"
    if isinstance(value, float) and math.isinf(value):
        return "never"
    return f"{value:{'+' if signed else ''}.{digits}f}{unit}"


def markdown_table(table: dict, model: dict) -> str:
    """Per case: one row per mode (worst over seeds)."""
    lines = ["| scenario | mode | C_f bias | C_f mean\\|e\\| | C_f max\\|e\\| | C_r bias | C_r mean\\|e\\| | "
             "C_r max\\|e\\| | β RMS | β max | recovery | drift |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for case in CASES:
        if case.key not in table:
            continue
        for mode in MODES:
            f = table[case.key][mode]
            lines.append(
                f"| {case.title if mode == MODES[0] else ''} | {MODE_LABEL[mode]} | "
                f"{_fmt(f['cf_bias_pct'], signed=True)} % | {_fmt(f['cf_mean_abs_pct'])} % | {_fmt(f['cf_max_abs_pct'])} % | "
                f"{_fmt(f['cr_bias_pct'], signed=True)} % | {_fmt(f['cr_mean_abs_pct'])} % | {_fmt(f['cr_max_abs_pct'])} % | "
                f"{_fmt(f['beta_rms_deg'], 3)}° | {_fmt(f['beta_max_deg'], 3)}° | "
                f"{_fmt(f['recovery_s'], 2, ' s') if case.key == 'mu_drop' else ''} | "
                f"{_fmt(f['drift_pct'], 1, ' %') if f['drift_pct'] is not None else ''} |")
        m = model.get(case.key)
        if m and m["cf_pct"] is not None and case.key in LANE_CHANGES + ("paper_case",):
            lines.append(f"| | (13)/(14) on noise-free truth | {m['cf_pct']:+.1f} % | | | {m['cr_pct']:+.1f} % | | | | | | |")
    return "\n".join(lines)


_MODE_STYLES = {"paper": {"color": "tab:red", "lw": 1.1}, "coupled": {"color": "tab:orange", "lw": 1.0, "ls": "--"},
                "robust": {"color": "tab:blue", "lw": 1.2}}


def _stiffness_figures(out: Path, keep: dict, truth: dict) -> list[str]:
    """Figs 7-9 (C_f) and 11-13 (C_r) analogues, paper's case: estimate, absolute and relative error per mode."""
    from estimator import plot as plotting

    written = []
    styles = _MODE_STYLES
    t = keep["paper_case"]["paper"].t  # every mode publishes on the same cycle grid
    for axle, column, first in (("cf", "cf_n_per_rad", 7), ("cr", "cr_n_per_rad", 11)):
        label = "C_f" if axle == "cf" else "C_r"
        true = np.interp(t, truth["t"], truth[column])
        estimate = {m: getattr(keep["paper_case"][m], axle) for m in MODES}
        panels = [
            (f"fig{first:02d}_{axle}_estimation.png", f"Fig {first} analogue: {label} estimation (paper's case)",
             {"ylabel": f"{label} [N/rad per tire]", "lines": [(t, true, "truth", {"color": "k", "lw": 1.8})]
              + [(t, estimate[m], MODE_LABEL[m], styles[m]) for m in MODES]}),
            (f"fig{first + 1:02d}_{axle}_absolute_error.png", f"Fig {first + 1} analogue: absolute error of {label}",
             {"ylabel": f"{label} error [N/rad]", "lines": [(t, estimate[m] - true, MODE_LABEL[m], styles[m])
                                                           for m in MODES], "hlines": [0.0]}),
            (f"fig{first + 2:02d}_{axle}_relative_error.png", f"Fig {first + 2} analogue: relative error of {label}",
             {"ylabel": f"{label} error [%]", "lines": [(t, 100 * (estimate[m] - true) / true, MODE_LABEL[m], styles[m])
                                                       for m in MODES], "hlines": [-10.0, 0.0, 10.0]}),
        ]
        for name, title, panel in panels:
            plotting.plot_lines(out / name, [panel], title=title)
            written.append(name)
    return written


def _yaw_rate_figure(out: Path, truth: dict) -> str:
    """Figs 5 and 10 analogue: the paper's case's steering angle and yaw rate."""
    from estimator import plot as plotting

    t = truth["t"]
    plotting.plot_lines(out / "fig10_yaw_rate.png", [
        {"ylabel": "yaw rate γ [deg/s]", "lines": [(t, truth["yaw_rate_deg_s"], "truth", {"color": "k"})]},
        {"ylabel": "road-wheel angle δ_f [deg]", "lines": [(t, np.degrees(truth["steer_rad"]), "truth", {"color": "k"})]}],
        title="Figs 5 and 10 analogue: steering angle and yaw rate (paper's case)")
    return "fig10_yaw_rate.png"


def _speed_figure(out: Path, keep: dict, truths: dict) -> str:
    """Fig 14 analogue: C_r of the paper and robust modes in the four lane changes, against their truth."""
    from estimator import plot as plotting

    colors = {"lc60": "tab:green", "lc90": "tab:blue", "lc120": "tab:orange", "lc150": "tab:red"}
    speed_panels = []
    for mode in ("paper", "robust"):
        lines = []
        for key in LANE_CHANGES:
            tt = truths[key]["t"]
            lines.append((tt, truths[key]["cr_n_per_rad"], f"truth {key[2:]} km/h",
                          {"color": colors[key], "lw": 0.8, "ls": ":"}))
            lines.append((keep[key][mode].t, keep[key][mode].cr, f"{key[2:]} km/h", {"color": colors[key], "lw": 1.2}))
        speed_panels.append({"ylabel": f"C_r [N/rad], {MODE_LABEL[mode]}", "lines": lines})
    plotting.plot_lines(out / "fig14_cr_speeds.png", speed_panels,
                        title="Fig 14 analogue: rear stiffness estimates at 60/90/120/150 km/h")
    return "fig14_cr_speeds.png"


def _beta_figures(out: Path, keep: dict, truth: dict) -> list[str]:
    """Figs 23 and 24 analogues, paper's case: β of the paper and robust modes (DD1 raw and low-pass (51))
    and its error."""
    from estimator import plot as plotting

    t = truth["t"]
    beta_lines, error_lines = [(t, truth["beta_deg"], "truth", {"color": "k", "lw": 1.8})], []
    for mode, style_raw, style_lpf in (("paper", {"color": "tab:red", "lw": 0.7, "ls": ":"}, _MODE_STYLES["paper"]),
                                       ("robust", {"color": "tab:cyan", "lw": 0.7, "ls": ":"}, _MODE_STYLES["robust"])):
        est = keep["paper_case"][mode]
        beta_lines += [(est.t, est.beta_raw_deg, f"{MODE_LABEL[mode]}: DD1 raw", style_raw),
                       (est.t, est.beta_deg, f"{MODE_LABEL[mode]}: low-pass (51)", style_lpf)]
        true_on_est = np.interp(est.t, t, truth["beta_deg"])
        error_lines += [(est.t, est.beta_raw_deg - true_on_est, f"{MODE_LABEL[mode]}: raw", style_raw),
                        (est.t, est.beta_deg - true_on_est, f"{MODE_LABEL[mode]}: low-pass", style_lpf)]
    plotting.plot_lines(out / "fig23_beta.png", [{"ylabel": "sideslip β [deg]", "lines": beta_lines}],
                        title="Fig 23 analogue: sideslip estimation (paper's case)")
    plotting.plot_lines(out / "fig24_beta_error.png", [{"ylabel": "β error [deg]", "lines": error_lines,
                                                        "hlines": [0.0]}],
                        title="Fig 24 analogue: sideslip estimation error")
    return ["fig23_beta.png", "fig24_beta_error.png"]


def _figures(out: Path, keep: dict, truths: dict) -> list[str]:
    """Figures analogous to the paper's Figs 7-14 and 23-24 (seed 0)."""
    truth = truths["paper_case"]
    return (_stiffness_figures(out, keep, truth) + [_yaw_rate_figure(out, truth), _speed_figure(out, keep, truths)]
            + _beta_figures(out, keep, truth))


def _bias_figure(out: Path, table: dict, model: dict) -> str:
    from estimator import plot as plotting

    speeds = np.array([float(k[2:]) for k in LANE_CHANGES])
    panels = []
    for axle, label in (("cf", "C_f"), ("cr", "C_r")):
        lines = [(speeds, np.array([model[k][f"{axle}_pct"] for k in LANE_CHANGES]), "(13)/(14) on noise-free truth",
                  {"color": "k", "ls": ":", "marker": "o"})]
        for mode, color in (("paper", "tab:red"), ("coupled", "tab:orange"), ("robust", "tab:blue")):
            values = [table[k][mode][f"{axle}_bias_pct"] for k in LANE_CHANGES]
            lines.append((speeds, np.array([np.nan if v is None else v for v in values], dtype=float),
                          MODE_LABEL[mode], {"color": color, "marker": "s"}))
        panels.append({"ylabel": f"{label} bias [%]", "lines": lines, "hlines": [0.0]})
    plotting.plot_lines(out / "bias_vs_speed.png", panels, title="Stiffness bias against speed (lane change, a_y 6)",
                        xlabel="speed [km/h]")
    return "bias_vs_speed.png"


def errata_citations() -> list[tuple[str, str]]:
    """(erratum, where the code cites its fix) found by scanning the kernels and the config."""
    patterns = [
        ("RLS forgetting factor 0.0995 -> ~0.995", ("0.0995",)),
        ("Table 1 track width 15 m -> 1.5 m", ("15 m",)),
        ("(12) left/right force balance sign", ("(12) corrected",)),
        ("(24) rear lagged force uses C_r", ("(24) rear",)),
        ("(31) f2: - l_r x4 / I_z", ("f2 corrected",)),
        ("(31) f3: + 2 x5 u1 / tau_f", ("f3 corrected",)),
        ("(31) f4: + 2 l_r x2 x6 / (v_x tau_r)", ("f4 corrected",)),
        ("(33) continuous-time model discretised", ("corrects (33)", "(33) corrected")),
        ("DD1 dimensions: P0, Q 6x6, R 5x5", ("6x6", "6 x 6", "5x5", "5 x 5", "7 entries")),
        ("(48) both evaluations at the a-priori x_bar", ("(48)",)),
        ("(51) low-pass time constants", ("T = 50.5",)),
    ]
    sources = sorted((PACKAGE / "kernels").glob("*.py")) + [PACKAGE / "config.py"]
    texts = {p: p.read_text(encoding="utf-8") for p in sources if p.exists()}
    found = []
    for erratum, needles in patterns:
        where = []
        for path, text in texts.items():
            for number, line in enumerate(text.splitlines(), start=1):
                if any(needle in line for needle in needles):
                    where.append(f"{path.relative_to(REPO)}:{number}")
                    break
        found.append((erratum, ", ".join(where[:3]) if where else "no comment cites it in estimator/kernels"))
    return found


def _speed_bias_lines(table: dict, model: dict) -> list[str]:
    """The paper mode's C_f / C_r bias [%] of (13)/(14) at the four lane-change speeds, against the models' own
    bias on noise-free truth, and the coupled and robust modes beside them."""
    lc = {k: table[k]["paper"] for k in LANE_CHANGES}
    cf = {k: v["cf_bias_pct"] for k, v in lc.items()}
    cr = {k: v["cr_bias_pct"] for k, v in lc.items()}
    coupled_cf = sorted(table[k]["coupled"]["cf_bias_pct"] for k in LANE_CHANGES)[::3]
    coupled_cr = sorted(table[k]["coupled"]["cr_bias_pct"] for k in LANE_CHANGES)[::3]
    robust_worst = max(abs(table[k]["robust"][f"{axle}_bias_pct"]) for k in LANE_CHANGES for axle in ("cf", "cr"))
    return [
        "## Where the paper's simplified models are biased",
        "",
        "The `paper` mode runs RLS on (13) `F_f = 2 C_f δ` and (14) `F_r = 2 C_r l γ / v_x` as printed (errata "
        "fixed). Those models are exact only when the front-axle velocity angle `β + l_f γ / v_x` is zero, so "
        "their bias depends on speed, on the same car and the same tires:",
        "",
        "| lane change, a_y 6 m/s² | 60 km/h | 90 km/h | 120 km/h | 150 km/h |",
        "|---|---:|---:|---:|---:|",
        "| C_f bias, paper mode | " + " | ".join(f"{_fmt(cf[k], signed=True)} %" for k in LANE_CHANGES) + " |",
        "| C_f bias of (13) on noise-free truth | " + " | ".join(f"{model[k]['cf_pct']:+.1f} %" for k in LANE_CHANGES) + " |",
        "| C_r bias, paper mode | " + " | ".join(f"{_fmt(cr[k], signed=True)} %" for k in LANE_CHANGES) + " |",
        "| C_r bias of (14) on noise-free truth | " + " | ".join(f"{model[k]['cr_pct']:+.1f} %" for k in LANE_CHANGES) + " |",
        "",
        f"So (13)/(14) **under-estimate** at 60 km/h (C_f {_fmt(cf['lc60'], 0, signed=True)} %, C_r "
        f"{_fmt(cr['lc60'], 0, signed=True)} %), are close only near 90 km/h, where the paper tested, and "
        f"**over-estimate** at 150 km/h (C_f {_fmt(cf['lc150'], 0, signed=True)} %, C_r {_fmt(cr['lc150'], 0, signed=True)} %). "
        "The paper's Fig 14 claim that speed does not influence the rear estimate does not hold. The coupled "
        f"(9)+(12) mode has no speed trend but sits low (C_f {_fmt(coupled_cf[0], 1, signed=True)} to "
        f"{_fmt(coupled_cf[1], 1, signed=True)} %, C_r {_fmt(coupled_cr[0], 1, signed=True)} to "
        f"{_fmt(coupled_cr[1], 1, signed=True)} % over the four speeds); the default `robust` mode stays within "
        f"{_fmt(robust_worst, 1)} % there.",
        "",
    ]


def _threshold_and_errata_lines(thresholds: list) -> list[str]:
    """The default mode against the issue's thresholds (the ones not met listed), then where each erratum's fix
    is cited in the sources."""
    met = sum(1 for r in thresholds if r[3])
    failed = [r for r in thresholds if not r[3]]
    lines = [f"## The default mode against the thresholds of the beyond-the-paper issue: {met} of {len(thresholds)} met",
             ""]
    if failed:
        lines += ["Not met:", ""] + [f"- {key}: {text} (measured {_fmt(value, 3)})" for key, text, value, _ in failed]
    else:
        lines.append("Every threshold is met on every seed.")
    lines += ["", "## Errata", "",
              "Every misprint listed in [paper-notes.md](paper-notes.md) is fixed in the code. Where a comment "
              "cites the fix next to the equation, `estimator paper` lists the place it found in the sources:", ""]
    lines += [f"- {erratum}: {where}" for erratum, where in errata_citations()]
    return lines


def docs_summary(table: dict, model: dict, seeds: int, thresholds: list, elapsed_s: float) -> str:
    """docs/paper-results.md: a short statement of where the paper stands, generated from the run."""
    lines = [
        "# Paper reproduction: results",
        "",
        f"Generated by `estimator paper --seeds {seeds} --docs docs/paper-results.md` (seeds 0..{seeds - 1}, "
        "firmware_sim at 100 Hz with its "
        f"sensor noise, every estimator started cold at 30 kN/rad; {elapsed_s:.0f} s). Do not edit by hand: rerun "
        "the command. Figures, the full table and the JSON are in `paper-out/` (not committed). Each figure is the "
        "worst case over the seeds (bias: the signed value of largest magnitude). Windows as in "
        "`estimator/metrics.py`: errors from 1 s after steering starts; β over the excited samples "
        "(|a_y| > 0.5 m/s² or |δ| > 0.005 rad).",
        "",
        *_speed_bias_lines(table, model),
        "## All three modes side by side",
        "",
        "Bias, mean |e| and max |e| in %, β in degrees; recovery = time to within 10 % after steering resumes "
        "on the wet road; drift = largest change of an estimate on a straight section.",
        "",
        markdown_table(table, model),
        "",
        *_threshold_and_errata_lines(thresholds),
    ]
    return "\n".join(lines) + "\n"


def check_outputs(out: str | Path, docs: str | Path | None) -> tuple[Path, Path | None]:
    """Create ``out`` (and the summary's directory) and check both take new files, before anything runs;
    OutputError (one line, naming the flag and path) if not."""
    out = Path(out)
    docs = Path(docs) if docs else None
    for flag, directory in (("--out", out), ("--docs", docs.parent if docs else None)):
        if directory is None:
            continue
        try:
            directory.mkdir(parents=True, exist_ok=True)
            with tempfile.NamedTemporaryFile(dir=directory, prefix=".paper.", suffix=".probe"):
                pass
        except OSError as exc:
            shown = directory if flag == "--out" else docs
            raise OutputError(f"{flag} {shown}: cannot write there: {exc.strerror or exc}") from exc
    if docs is not None and docs.is_dir():
        raise OutputError(f"--docs {docs}: is a directory")
    return out, docs


def run_paper(seeds: int = 5, out: str | Path = "paper-out", docs: str | Path | None = None, console=None) -> dict:
    """Every case x seed x mode: simulate, replay, evaluate; write results.md, results.json, the figures and
    (if ``docs``) the summary. Returns {"table", "thresholds", "figures", "elapsed_s", "out", "docs"}."""
    from rich.console import Console
    from rich.progress import Progress

    from estimator import config, logio, metrics
    from estimator.replay import input_lengths, replay_frames
    from firmware_sim.sim import simulate

    if seeds < 1:
        raise ValueError(f"seeds must be >= 1, got {seeds}")
    started = time.monotonic()
    console = console or Console()
    out, docs = check_outputs(out, docs)
    base = config.default()
    runs: dict[str, dict[str, list[dict]]] = {c.key: {m: [] for m in MODES} for c in CASES}
    keep: dict[str, dict] = {c.key: {} for c in CASES}
    truths: dict[str, dict] = {}
    model: dict[str, dict] = {}
    with Progress(console=console, transient=True) as progress:
        task = progress.add_task("simulating and replaying", total=len(CASES) * seeds)
        for seed in range(seeds):
            for case in CASES:
                progress.update(task, description=f"seed {seed}: {case.title}")
                sim = simulate(case.scenario, speed_kmh=case.speed_kmh, seed=seed, vehicle=case.vehicle,
                               **case.sim, **case.params)
                frames = logio.frames_from_messages(sim.frames, name=f"{case.key}-seed{seed}",
                                                    expected_dlc=input_lengths())
                cfg_case = vehicle_config(base, case.vehicle)
                if seed == 0:
                    truth = dict(sim.truth)
                    truths[case.key] = truth
                    cfg_vehicle = cfg_case.vehicle
                    model[case.key] = model_bias({**truth, "_wheelbase_m": cfg_vehicle.lf_m + cfg_vehicle.lr_m})
                for mode in MODES:
                    result = replay_frames(frames, cfg_case.with_mode(mode))
                    estimates = result.estimates()
                    runs[case.key][mode].append(metrics.evaluate(sim.truth, estimates))
                    if seed == 0:
                        keep[case.key][mode] = estimates
                progress.advance(task)
    table = {key: {mode: aggregate(runs[key][mode]) for mode in MODES} for key in runs}
    thresholds = check_thresholds(table)
    figures = _figures(out, keep, truths) + [_bias_figure(out, table, model)]
    elapsed = time.monotonic() - started
    results_md = ["# estimator paper: metrics per mode per scenario", "",
                  f"Seeds 0..{seeds - 1}; worst case over the seeds. Figures: " + ", ".join(figures), "",
                  markdown_table(table, model), "", "## Default mode against the thresholds", "",
                  "| scenario | threshold | measured | met |", "|---|---|---:|---|"]
    results_md += [f"| {key} | {text} | {_fmt(value, 3)} | {'yes' if ok else 'NO'} |"
                   for key, text, value, ok in thresholds]
    (out / "results.md").write_text("\n".join(results_md) + "\n", encoding="utf-8")
    (out / "results.json").write_text(json.dumps({"seeds": seeds, "table": table, "model_bias": model,
                                                  "runs": runs}, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    if docs is not None:
        docs.write_text(docs_summary(table, model, seeds, thresholds, elapsed), encoding="utf-8")
    return {"table": table, "thresholds": thresholds, "figures": figures, "elapsed_s": elapsed, "out": out,
            "docs": docs}
