"""estimator/plot.py (issue 14 item 17): raw beta drawn over the low-passed one; C-error panel shaded."""
from __future__ import annotations

import numpy as np

from estimator import plot
from estimator.metrics import Estimates


def _figure(monkeypatch, tmp_path):
    captured = {}

    def save(plt, fig, path, title):
        captured["fig"] = fig
        return path

    monkeypatch.setattr(plot, "_save", save)
    t = np.linspace(0.0, 4.0, 401)
    valid = (t > 1.0) & (t < 3.0)
    est = Estimates(t=t, beta_deg=np.sin(t), beta_raw_deg=np.sin(t) + 0.01, beta_std_deg=np.full_like(t, 0.1),
                    cf=np.full_like(t, 30e3), cr=np.full_like(t, 40e3), cf_std=np.zeros_like(t),
                    cr_std=np.zeros_like(t), cf_valid=valid, cr_valid=valid | (t > 2.0), beta_valid=valid)
    truth = {"t": t, "beta_deg": np.sin(t), "cf_n_per_rad": np.full_like(t, 31e3), "cr_n_per_rad": np.full_like(t, 39e3)}
    plot.plot_run(tmp_path / "p.png", truth, est)
    return captured["fig"]


def test_raw_beta_is_drawn_over_the_low_passed_one(monkeypatch, tmp_path):
    fig = _figure(monkeypatch, tmp_path)
    for ax in fig.axes[:2]:
        lines = {line.get_label(): line for line in ax.get_lines()}
        raw = next(v for k, v in lines.items() if "raw" in k)
        low = next(v for k, v in lines.items() if "low-pass" in k)
        assert raw.get_zorder() > low.get_zorder()
        assert raw.get_linewidth() < low.get_linewidth()


def test_stiffness_error_panel_has_the_validity_shading(monkeypatch, tmp_path):
    fig = _figure(monkeypatch, tmp_path)
    ax = fig.axes[4]
    assert ax.get_ylabel() == "stiffness error [%]"
    spans = [p for p in ax.patches if p.get_label() == "C_f and C_r valid"]
    assert len(spans) == 1
    box = spans[0].get_window_extent().transformed(ax.transData.inverted())  # Rectangle or Polygon alike
    x0, x1 = box.x0, box.x1
    assert abs(x0 - 1.01) < 0.02 and abs(x1 - 3.0) < 0.02
