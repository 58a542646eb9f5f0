"""Metrics on synthetic truth/estimate series whose errors are known in closed form."""
import math

import numpy as np
import pytest

from estimator import metrics
from estimator.kernels.slots import N_OUTPUTS, OUT

DT = 0.01  # [s] truth sample time


def _truth(duration=20.0, steer_from=5.0, steer_to=10.0, cf=40000.0, cr=50000.0, change_at=None,
           change_factor=0.8, resume_at=None):
    """Straight, a 1 Hz sine steer on [steer_from, steer_to) (and on [resume_at, +3 s)), straight again."""
    t = np.arange(0.0, duration, DT)
    steer = np.zeros_like(t)
    on = (t >= steer_from) & (t < steer_to)
    steer[on] = 0.03 * np.sin(2 * np.pi * (t[on] - steer_from))
    if resume_at is not None:
        on2 = (t >= resume_at) & (t < resume_at + 3.0)
        steer[on2] = 0.03 * np.sin(2 * np.pi * (t[on2] - resume_at))
    ay = 200.0 * steer  # 6 m/s^2 peak
    cf_true = np.full_like(t, cf)
    cr_true = np.full_like(t, cr)
    mu = np.ones_like(t)
    if change_at is not None:
        cf_true[t >= change_at] *= change_factor
        cr_true[t >= change_at] *= change_factor
        mu[t >= change_at] = 0.6
    return {"t": t, "beta_deg": 2.0 * np.degrees(steer), "steer_rad": steer, "ay_mps2": ay,
            "vx_mps": np.full_like(t, 25.0), "cf_n_per_rad": cf_true, "cr_n_per_rad": cr_true, "mu": mu}


def _estimates(truth, cf=None, cr=None, beta=None, offset_s=0.0):
    t = truth["t"] + offset_s
    out = np.zeros((t.size, N_OUTPUTS))
    out[:, OUT.CF] = truth["cf_n_per_rad"] if cf is None else cf
    out[:, OUT.CR] = truth["cr_n_per_rad"] if cr is None else cr
    beta_deg = truth["beta_deg"] if beta is None else beta
    out[:, OUT.BETA] = np.radians(beta_deg)
    out[:, OUT.BETA_RAW] = np.radians(beta_deg)
    out[:, [OUT.CF_VALID, OUT.CR_VALID, OUT.BETA_VALID]] = 1.0
    return metrics.Estimates.from_outputs(t, out)


def test_perfect_estimates_have_zero_error():
    truth = _truth()
    report = metrics.evaluate(truth, _estimates(truth))
    assert report["excitation_start_s"] == pytest.approx(5.0 + DT, abs=0.02)
    assert report["beta"]["rms_deg"] == 0.0 and report["beta"]["max_deg"] == 0.0
    for axle in ("cf", "cr"):
        assert report[axle]["bias_pct"] == 0.0 and report[axle]["max_abs_pct"] == 0.0
        assert report[axle]["valid_fraction"] == 1.0
    assert report["drift"]["cf_pct"] == 0.0
    assert "0.5 m/s^2" in report["windows"]["excited"] and "0.005 rad" in report["windows"]["excited"]


def test_constant_relative_error_is_the_bias():
    truth = _truth()
    report = metrics.evaluate(truth, _estimates(truth, cf=truth["cf_n_per_rad"] * 1.03,
                                                cr=truth["cr_n_per_rad"] * 0.95))
    assert report["cf"]["bias_pct"] == pytest.approx(3.0, abs=1e-9)
    assert report["cf"]["mean_abs_pct"] == pytest.approx(3.0, abs=1e-9)
    assert report["cr"]["bias_pct"] == pytest.approx(-5.0, abs=1e-9)
    assert report["cr"]["max_abs_pct"] == pytest.approx(5.0, abs=1e-9)


def test_alternating_error_has_zero_bias_but_a_mean_absolute_error():
    truth = _truth()
    sign = np.where(np.arange(truth["t"].size) % 2 == 0, 1.0, -1.0)
    report = metrics.evaluate(truth, _estimates(truth, cf=truth["cf_n_per_rad"] * (1 + 0.04 * sign)))
    assert report["cf"]["bias_pct"] == pytest.approx(0.0, abs=0.01)
    assert report["cf"]["mean_abs_pct"] == pytest.approx(4.0, abs=1e-9)


def test_beta_rms_of_a_sine_error_over_the_excited_window():
    truth = _truth(steer_from=5.0, steer_to=25.0, duration=30.0)
    t = truth["t"]
    amplitude = 0.1  # [deg]
    report = metrics.evaluate(truth, _estimates(truth, beta=truth["beta_deg"] + amplitude * np.sin(2 * np.pi * 3.1 * t)))
    # the window holds many periods of the 3.1 Hz error: RMS = A / sqrt(2)
    assert report["beta"]["rms_deg"] == pytest.approx(amplitude / math.sqrt(2), rel=0.03)
    assert report["beta"]["max_deg"] == pytest.approx(amplitude, rel=0.01)


def test_beta_error_outside_the_excited_window_is_ignored():
    truth = _truth()
    beta = truth["beta_deg"].copy()
    beta[truth["t"] < 4.0] += 5.0  # big error on the straight before the manoeuvre
    beta[truth["t"] > 12.0] += 5.0  # and after it
    report = metrics.evaluate(truth, _estimates(truth, beta=beta))
    assert report["beta"]["max_deg"] == 0.0


def test_error_in_the_first_second_after_excitation_starts_is_ignored():
    truth = _truth()
    cf = truth["cf_n_per_rad"].copy()
    t = truth["t"]
    cf[(t > 5.0) & (t < 5.9)] *= 1.5
    report = metrics.evaluate(truth, _estimates(truth, cf=cf))
    assert report["cf"]["max_abs_pct"] == 0.0


def test_convergence_time_of_an_exponential_approach():
    truth = _truth(duration=20.0, steer_from=2.0, steer_to=15.0)
    t = truth["t"]
    start = 2.0 + DT  # first excited sample (sin(0) = 0 at 2.0)
    tau = 0.8  # [s]
    rel = np.where(t < start, -0.5, -0.5 * np.exp(-(t - start) / tau))  # -50 % -> 0
    report = metrics.evaluate(truth, _estimates(truth, cf=truth["cf_n_per_rad"] * (1 + rel)))
    (cf_start,) = [c for c in report["convergence"] if c["axle"] == "cf" and c["event"] == "start"]
    # |e| = 50 % exp(-t/tau) <= 10 %  <=>  t >= tau ln 5
    assert cf_start["after_event_s"] == pytest.approx(tau * math.log(5.0), abs=0.02)
    (cr_start,) = [c for c in report["convergence"] if c["axle"] == "cr" and c["event"] == "start"]
    assert cr_start["after_event_s"] == 0.0


def test_convergence_after_a_stiffness_change_counts_from_the_resumed_steering():
    truth = _truth(duration=25.0, steer_from=2.0, steer_to=6.0, change_at=8.0, resume_at=12.0)
    t = truth["t"]
    resume = 12.0 + DT
    # the estimate holds the dry value until steering resumes, then jumps to the wet value 0.4 s later
    cf = np.where(t < resume + 0.4, 40000.0, truth["cf_n_per_rad"])
    report = metrics.evaluate(truth, _estimates(truth, cf=cf))
    assert report["stiffness_changes_s"] == [pytest.approx(8.0, abs=DT)]
    (change,) = [c for c in report["convergence"] if c["axle"] == "cf" and c["event"] == "change"]
    assert change["t_excitation_s"] == pytest.approx(resume, abs=0.011)
    assert change["after_excitation_s"] == pytest.approx(0.4, abs=0.015)
    assert change["after_event_s"] == pytest.approx(resume + 0.4 - 8.0, abs=0.015)
    # the held dry value (+25 % of the wet truth) falls in the recovery period: not in the error figures
    assert report["cf"]["max_abs_pct"] == pytest.approx(0.0, abs=1e-9)


def test_never_converging_is_reported_as_none():
    truth = _truth()
    report = metrics.evaluate(truth, _estimates(truth, cf=truth["cf_n_per_rad"] * 1.2))
    (cf_start,) = [c for c in report["convergence"] if c["axle"] == "cf"]
    assert cf_start["after_event_s"] is None


def test_drift_over_the_straight_before_the_manoeuvre():
    truth = _truth(duration=20.0, steer_from=8.0, steer_to=12.0)
    t = truth["t"]
    cf = 30000.0 * (1 + 0.01 * t)  # +1 %/s ramp on the straight (cold start value 30 kN/rad)
    cf = np.where(t < 7.0, cf, truth["cf_n_per_rad"])
    report = metrics.evaluate(truth, _estimates(truth, cf=cf))
    first = report["drift"]["sections_s"][0]
    assert first[0] == 0.0 and first[1] == pytest.approx(8.0 - metrics.STRAIGHT_MARGIN_S, abs=0.02)
    # section [0, 7.5 s): the ramp reaches 6.99 % at t = 6.99 s, then the estimate jumps to 40 kN/rad (+33 %)
    assert report["drift"]["cf_pct"] == pytest.approx(100 * (40000.0 - 30000.0) / 30000.0, abs=0.01)
    assert report["drift"]["cr_pct"] == 0.0


def test_drift_of_a_pure_ramp():
    truth = _truth(duration=20.0, steer_from=8.0, steer_to=12.0)
    t = truth["t"]
    cf = np.where(t < 8.0, 30000.0 * (1 + 0.005 * t), truth["cf_n_per_rad"])
    report = metrics.evaluate(truth, _estimates(truth, cf=cf))
    # longest straight with the ramp: [0, 7.5 s) -> 0.5 %/s x 7.49 s
    assert report["drift"]["cf_pct"] == pytest.approx(0.5 * (8.0 - metrics.STRAIGHT_MARGIN_S - DT), abs=0.02)


def test_a_slower_estimate_stream_is_evaluated_at_its_own_instants():
    truth = _truth()
    t_est = truth["t"][::10]  # 10 Hz estimates
    out = np.zeros((t_est.size, N_OUTPUTS))
    out[:, OUT.CF] = 44000.0
    out[:, OUT.CR] = 50000.0
    est = metrics.Estimates.from_outputs(t_est, out)
    report = metrics.evaluate(truth, est)
    assert report["cf"]["bias_pct"] == pytest.approx(10.0, abs=1e-9)
    assert report["cr"]["bias_pct"] == pytest.approx(0.0, abs=1e-9)


def test_estimates_decoded_from_est_frames():
    import cantools

    from estimator.dbc import ESTIMATOR_DBC

    db = cantools.database.load_file(str(ESTIMATOR_DBC))
    stiff, side = db.get_message_by_name("EST_STIFFNESS"), db.get_message_by_name("EST_SIDESLIP")
    frames = []
    for k in range(3):
        frames.append((0.01 * k, stiff.frame_id, stiff.encode(
            {"CHECKSUM": 0, "COUNTER": k, "CF_VALID": 1, "CR_VALID": 0, "CF": 40000 + 2 * k, "CR": 50000,
             "CF_STD": 800, "CR_STD": 1200})))
        frames.append((0.01 * k, side.frame_id, side.encode(
            {"CHECKSUM": 0, "COUNTER": k, "BETA_VALID": 1, "BETA": -1.5 + k * 0.001, "BETA_RAW": -1.6,
             "BETA_STD": 0.05})))
    data = np.array([list(f[2]) for f in frames], dtype=np.uint8)
    est = metrics.Estimates.from_frames(np.array([f[0] for f in frames]), np.array([f[1] for f in frames]), data)
    assert est.t.tolist() == [0.0, 0.01, 0.02]
    assert est.cf.tolist() == [40000, 40002, 40004]
    assert est.beta_deg.tolist() == pytest.approx([-1.5, -1.499, -1.498])
    assert est.cf_valid.all() and not est.cr_valid.any()


def test_truth_csv_round_trip(tmp_path):
    truth = _truth()
    path = tmp_path / "truth.csv"
    names = list(truth)
    np.savetxt(path, np.column_stack([truth[n] for n in names]), delimiter=",", header=",".join(names), comments="")
    loaded = metrics.load_truth(path)
    assert set(loaded) == set(names)
    np.testing.assert_allclose(loaded["cf_n_per_rad"], truth["cf_n_per_rad"])


def test_table_rows_name_every_figure():
    truth = _truth(duration=25.0, steer_from=2.0, steer_to=6.0, change_at=8.0, resume_at=12.0)
    names = [name for name, _ in metrics.table_rows(metrics.evaluate(truth, _estimates(truth)))]
    assert any("beta RMS" in n for n in names) and any("C_r bias" in n for n in names)
    assert any("after change" in n for n in names) and any("drift" in n for n in names)


def test_a_ramped_road_change_is_one_change_at_its_start():
    truth = _truth(duration=25.0, steer_from=2.0, steer_to=6.0, resume_at=12.0)
    t = truth["t"]
    ramp = np.clip((t - 8.0) / 0.3, 0.0, 1.0)  # dry -> wet over 0.3 s, as firmware_sim's road tables do
    truth["mu"] = 1.0 - 0.4 * ramp
    truth["cf_n_per_rad"] = 40000.0 * (1.0 - 0.2 * ramp)
    assert metrics.stiffness_changes(truth) == [pytest.approx(8.0 + DT, abs=1e-9)]
    truth["mu"] = 1.0 - 0.01 * ramp  # too small to be a road change
    truth["cf_n_per_rad"] = np.full_like(t, 40000.0)
    assert metrics.stiffness_changes(truth) == []


def test_convergence_needs_the_error_to_stay_within_10_percent_for_a_second():
    truth = _truth(duration=20.0, steer_from=2.0, steer_to=15.0)
    t = truth["t"]
    rel = np.full_like(t, 0.3)
    rel[t >= 3.0] = 0.0  # enters at 3.0 s ...
    rel[(t >= 3.5) & (t < 3.6)] = 0.2  # ... leaves for 0.1 s after 0.5 s: not converged yet
    rel[(t >= 8.0) & (t < 8.2)] = 0.2  # a later excursion, 4.4 s after converging: does not undo it
    report = metrics.evaluate(truth, _estimates(truth, cf=truth["cf_n_per_rad"] * (1 + rel)))
    (cf_start,) = [c for c in report["convergence"] if c["axle"] == "cf"]
    assert cf_start["after_event_s"] == pytest.approx(3.6 - report["excitation_start_s"], abs=1e-6)


@pytest.mark.parametrize("text, expected", [
    ("", "truth CSV is empty"),
    ("t,beta_deg,cf_n_per_rad,cr_n_per_rad\r\n", "header but no data row (line 2)"),
    ("t,beta_deg,cf_n_per_rad,cr_n_per_rad\n0.0,0.1,5e4,4e4\n0.01,,5e4,4e4\n",
     "column 'beta_deg', row 2 (line 3): '' is not a number"),
    ("t,beta_deg,cf_n_per_rad,cr_n_per_rad\n0.0,0.1,5e4,4e4\n0.01,0.1,NaN,4e4\n",
     "column 'cf_n_per_rad', row 2 (line 3): 'NaN' is not a finite number"),
    ("t,beta_deg,cf_n_per_rad,cr_n_per_rad\n0.0,0.1,5e4,4e4\n0.01,0.1,5e4,4e4\n0.01,0.1,5e4,4e4\n",
     "column 't', row 3 (line 4): time not increasing (0.01 after 0.01)"),
    ("t,beta_deg,cf_n_per_rad,cr_n_per_rad\n0.0,0.1,5e4\n", "row 1 (line 2): 3 cells, the header has 4"),
    ("t,beta_deg,cf_n_per_rad\n0.0,0.1,5e4\n", "lacks the column 'cr_n_per_rad'"),
])
def test_a_bad_truth_csv_is_one_truth_error_line(tmp_path, text, expected):
    path = tmp_path / "truth.csv"
    path.write_text(text)
    with pytest.raises(metrics.TruthError) as caught:
        metrics.load_truth(path)
    message = str(caught.value)
    assert "\n" not in message and message.startswith(f"{path}: ") and expected in message, message


def test_a_truth_csv_that_is_not_utf8_names_the_line(tmp_path):
    path = tmp_path / "truth.csv"
    path.write_bytes(b"t,beta_deg,cf_n_per_rad,cr_n_per_rad\n0.0,0.1,5e4,4e4\n\xff\xfe\n")
    with pytest.raises(metrics.TruthError, match=r"truth\.csv: line 3: truth CSV is not UTF-8 text"):
        metrics.load_truth(path)
