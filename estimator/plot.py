"""PNG plots of a run against truth (matplotlib, Agg backend: no display needed)."""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from estimator.metrics import Estimates


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


RAW_ZORDER = 3  # above the low-passed beta (zorder 2)


def _shade(ax, t: np.ndarray, mask: np.ndarray, color: str, label: str | None) -> None:
    """Shade the spans of t where mask is true."""
    padded = np.concatenate(([False], np.asarray(mask, dtype=bool), [False])).astype(np.int8)
    edges = np.flatnonzero(np.diff(padded))
    for k, (a, b) in enumerate(zip(edges[0::2], edges[1::2])):
        ax.axvspan(t[a], t[min(b, t.size - 1)], color=color, alpha=0.15, lw=0, label=label if k == 0 else None)


def plot_run(path: str | Path, truth: dict[str, np.ndarray] | None, est: Estimates, title: str = "") -> Path:
    """Five panels: beta raw+filtered vs truth; beta error; C_f and C_r vs truth with validity; C errors with
    the span where both are valid shaded.

    Without truth: the three estimate panels only.
    """
    plt = _pyplot()
    if truth is None:
        fig, axes = plt.subplots(3, 1, figsize=(11, 8), sharex=True, constrained_layout=True)
        axes = [axes[0], None, axes[1], axes[2], None]
    else:
        fig, axes = plt.subplots(5, 1, figsize=(11, 13), sharex=True, constrained_layout=True)
    ax = axes[0]
    if truth is not None:
        ax.plot(truth["t"], truth["beta_deg"], "k-", lw=1.6, label="truth")
    # the raw trace is drawn over the low-passed one (it used to hide under it), thin and see-through
    ax.plot(est.t, est.beta_deg, color="tab:blue", lw=1.4, zorder=2, label="estimate, low-pass (51)")
    ax.plot(est.t, est.beta_raw_deg, color="tab:orange", lw=0.7, alpha=0.8, zorder=RAW_ZORDER,
            label="estimate, raw")
    _shade(ax, est.t, ~est.beta_valid, "tab:red", "BETA_VALID = 0")
    ax.set_ylabel("sideslip β [deg]")
    ax.legend(loc="upper right", fontsize=8)

    for ax, label, values, valid, column, color in (
            (axes[2], "C_f", est.cf, est.cf_valid, "cf_n_per_rad", "tab:green"),
            (axes[3], "C_r", est.cr, est.cr_valid, "cr_n_per_rad", "tab:purple")):
        if truth is not None:
            ax.plot(truth["t"], truth[column] / 1000.0, "k-", lw=1.6, label="truth")
        ax.plot(est.t, values / 1000.0, color=color, lw=1.1, label="estimate")
        _shade(ax, est.t, valid, "tab:green", "valid")
        ax.set_ylabel(f"{label} [kN/rad per tire]")
        ax.legend(loc="upper right", fontsize=8)

    if truth is not None:
        t = truth["t"]
        ax = axes[1]
        truth_on_est = np.interp(est.t, t, truth["beta_deg"])
        ax.plot(est.t, est.beta_deg - truth_on_est, color="tab:blue", lw=1.3, zorder=2, label="low-pass")
        ax.plot(est.t, est.beta_raw_deg - truth_on_est, color="tab:orange", lw=0.7, alpha=0.8, zorder=RAW_ZORDER,
                label="raw")
        ax.axhline(0.0, color="k", lw=0.5)
        ax.set_ylabel("β error [deg]")
        ax.legend(loc="upper right", fontsize=8)
        ax = axes[4]
        for label, values, column, color in (("C_f", est.cf, "cf_n_per_rad", "tab:green"),
                                             ("C_r", est.cr, "cr_n_per_rad", "tab:purple")):
            c_true = np.interp(est.t, t, truth[column])
            ax.plot(est.t, 100.0 * (values - c_true) / c_true, color=color, lw=1.0, label=label)
        _shade(ax, est.t, est.cf_valid & est.cr_valid, "tab:green", "C_f and C_r valid")
        ax.axhline(0.0, color="k", lw=0.5)
        for level in (-10.0, 10.0):
            ax.axhline(level, color="grey", lw=0.5, ls="--")
        ax.set_ylabel("stiffness error [%]")
        ax.legend(loc="upper right", fontsize=8)
    [a for a in axes if a is not None][-1].set_xlabel("time [s]")
    return _save(plt, fig, path, title)


def _save(plt, fig, path: str | Path, title: str) -> Path:
    """Title, write the PNG and free the figure."""
    if title:
        fig.suptitle(title)
    path = Path(path)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def plot_lines(path: str | Path, panels: Sequence[dict], title: str = "", xlabel: str = "time [s]") -> Path:
    """Generic stacked panels. Each panel: {"ylabel": str, "lines": [(t, y, label, style_dict), ...]}."""
    plt = _pyplot()
    fig, axes = plt.subplots(len(panels), 1, figsize=(10, 3.2 * len(panels)), sharex=True, squeeze=False,
                             constrained_layout=True)
    for ax, panel in zip(axes[:, 0], panels):
        for t, y, label, style in panel["lines"]:
            ax.plot(t, y, label=label, **(style or {}))
        for level in panel.get("hlines", ()):
            ax.axhline(level, color="grey", lw=0.5, ls="--")
        ax.set_ylabel(panel["ylabel"])
        if any(line[2] for line in panel["lines"]):
            ax.legend(loc="best", fontsize=8)
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel(xlabel)
    return _save(plt, fig, path, title)
