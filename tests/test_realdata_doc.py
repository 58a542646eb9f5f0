"""The docs/real-data.md generator: the linear-KF reference recovers beta on a simulated linear bicycle, and the
band table has every row on the first 30 s of the real run."""
import csv
import gzip
import math

import numpy as np

from estimator import config, realdata
from estimator.reference import linear_kf

VEHICLE = {"mass_kg": 982.0, "lf_m": 1.33, "lr_m": 1.07, "yaw_inertia_kgm2": 1605.0}


def simulate_linear_bicycle(cf: float, cr: float, seconds: float = 40.0, dt_sim: float = 0.0005, seed: int = 3):
    """A linear single-track car integrated with RK4 at 2 kHz (not the filter's ZOH), sampled at 100 Hz, with
    measurement noise on a_y and the yaw rate; the truth is the simulated beta."""
    m, lf, lr, iz = (VEHICLE[k] for k in ("mass_kg", "lf_m", "lr_m", "yaw_inertia_kgm2"))

    def speed(t):
        return 25.0 + 8.0 * math.sin(2 * math.pi * t / 20.0)

    def steer(t):
        return 0.03 * math.sin(2 * math.pi * 0.4 * t) + 0.02 * math.sin(2 * math.pi * 0.13 * t + 1.0)

    def f(t, x):
        v, d = speed(t), steer(t)
        a_f = d - x[0] - lf * x[1] / v
        a_r = -x[0] + lr * x[1] / v
        fy_f, fy_r = cf * a_f, cr * a_r
        return np.array([(fy_f + fy_r) / (m * v) - x[1], (lf * fy_f - lr * fy_r) / iz]), (fy_f + fy_r) / m

    rng = np.random.default_rng(seed)
    x = np.zeros(2)
    per = int(round(0.01 / dt_sim))
    rows = {k: [] for k in ("t_s", "delta_rad", "vx_mps", "yaw_rate_rad_s", "ay_mps2", "beta")}
    for k in range(int(round(seconds / 0.01))):
        t = k * 0.01
        _, ay = f(t, x)
        rows["t_s"].append(t)
        rows["delta_rad"].append(steer(t))
        rows["vx_mps"].append(speed(t))
        rows["yaw_rate_rad_s"].append(x[1] + rng.normal(0.0, math.radians(0.3)))
        rows["ay_mps2"].append(ay + rng.normal(0.0, 0.5))
        rows["beta"].append(x[0])
        for j in range(per):
            s = t + j * dt_sim
            k1 = f(s, x)[0]
            k2 = f(s + dt_sim / 2, x + dt_sim / 2 * k1)[0]
            k3 = f(s + dt_sim / 2, x + dt_sim / 2 * k2)[0]
            k4 = f(s + dt_sim, x + dt_sim * k3)[0]
            x = x + dt_sim / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return {k: np.array(v) for k, v in rows.items()}


def test_linear_kf_recovers_beta_of_a_simulated_linear_bicycle():
    run = simulate_linear_bicycle(70_000.0, 120_000.0)
    beta = linear_kf.run_linear_kf(run, VEHICLE, 70_000.0, 120_000.0)
    truth = run["beta"]
    settled = run["t_s"] >= 2.0
    error = np.degrees(beta - truth)[settled]
    spread = np.degrees(np.std(truth[settled]))
    assert spread > 0.3  # the run does excite beta
    assert np.sqrt(np.mean(error ** 2)) < 0.05, np.sqrt(np.mean(error ** 2))
    assert np.max(np.abs(error)) < 0.2
    # a wrong stiffness must show: the reference is not just echoing its input
    off = linear_kf.run_linear_kf(run, config.VehicleConfig(**{**VEHICLE, "track_m": 1.35}), 49_000.0, 84_000.0)
    assert np.sqrt(np.mean(np.degrees(off - truth)[settled] ** 2)) > 2 * np.sqrt(np.mean(error ** 2))


def test_zoh_discretisation_matches_a_fine_euler_integration():
    a, b, _, _ = linear_kf.bicycle_matrices(20.0, 982.0, 1.33, 1.07, 1605.0, 70_000.0, 120_000.0)
    ad, bd = linear_kf.discretise(a, b, 0.01)
    x, u, h = np.array([0.01, 0.1]), 0.02, 1e-6
    y = x.copy()
    for _ in range(10_000):
        y = y + h * (a @ y + b * u)
    assert np.allclose(ad @ x + bd * u, y, rtol=1e-4, atol=1e-8)


def _first_rows(tmp_path, rows: int):
    head = tmp_path / f"first{rows}.csv.gz"
    with gzip.open(realdata.TABLE, "rt", newline="") as src, gzip.open(head, "wt", newline="") as dst:
        reader, writer = csv.reader(src), csv.writer(dst)
        writer.writerow(next(reader))
        for i, row in enumerate(reader):
            if i >= rows:
                break
            writer.writerow(row)
    return head


def test_band_table_has_every_row_on_the_first_30_s(tmp_path):
    comp = realdata.compute(_first_rows(tmp_path, 3000))
    assert comp.rows == 3000
    assert [m.key for m in comp.methods] == ["hubs", "nohubs", "beta0", "kf", "kf07"]
    for m in comp.methods:
        rmse, valid, within = realdata.figures(m)
        assert rmse[0] is not None and rmse[4] is not None, m.key
        bands = m.report["beta_bands_lat_accel_mps2"]
        for band in realdata.BANDS:
            assert (bands[band]["rmse_deg"] is not None) == (bands[band]["samples"] > 0), (m.key, band)
        assert (valid is None) == (m.key == "beta0")
    rows = realdata.table_rows(comp)
    assert len(rows) == len(comp.methods) + len(realdata.README_ANCHORS) + len(realdata.TARGETS)
    assert all(len(r) == 8 for r in rows)
    md = realdata.write_markdown(comp, tmp_path)
    text = md.read_text()
    assert "not a fair method" in text and "quoted by the data README" in text


def test_cold_start_at_zero_is_the_whole_run_and_later_ones_score_the_same_samples(tmp_path):
    comp = realdata.compute(_first_rows(tmp_path, 4000))
    starts = realdata.cold_starts(comp, maps=(("hubs", realdata.MAP_HUBS),), offsets_s=(0.0, 20.0))
    assert [(s.key, s.offset_s) for s in starts] == [("hubs", 0.0), ("hubs", 20.0)]
    whole = comp.method("hubs").report["beta"]
    assert starts[0].cold["beta"] == whole and starts[0].warm["beta"] == whole
    later = starts[1]
    assert later.cold["beta"]["samples"] == later.warm["beta"]["samples"] == 2000
    # the cold start has not seen the first 20 s: its estimates differ from the warm run's
    assert later.cold["beta"]["rmse_deg"] != later.warm["beta"]["rmse_deg"]
    rows = realdata.cold_start_rows(starts)
    assert all(len(r) == 12 for r in rows)
    text = realdata.write_markdown(comp, tmp_path, starts=starts).read_text()
    assert "## Cold starts mid-run" in text
