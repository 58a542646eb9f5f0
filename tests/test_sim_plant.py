"""Plant physics sanity checks against independent references (linear bicycle model, tire finite
differences, friction circle), and determinism."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

import firmware_sim
from firmware_sim import load_vehicle, simulate
from firmware_sim.errors import ScenarioError, VehicleFileError
from firmware_sim.scenarios import REGISTRY, SURFACES
from firmware_sim.tires import lateral_force
from firmware_sim.vehicle import GRAVITY, VP, sprung_cg_height

KMH = 1 / 3.6
WHEELS = ("fl", "fr", "rl", "rr")


def fd_slope(vp, fz, friction_scale=1.0, stiffness_scale=1.0, h=1e-5):
    """Central finite difference dFy/dalpha at alpha = 0 of the tire model [N/rad]."""
    f = lateral_force(vp, [-h, h], fz, friction_scale, stiffness_scale)
    return (f[1] - f[0]) / (2 * h)


def test_default_vehicle_is_paper_table_1():
    veh = load_vehicle()
    assert veh[VP.MASS] == 1159.0 and veh[VP.LF] == 1.04 and veh[VP.LR] == 1.56
    assert veh[VP.TRACK] == 1.5 and veh[VP.CG_HEIGHT] == 0.5 and veh[VP.YAW_INERTIA] == 1750.0
    assert veh[VP.WHEEL_RADIUS] == 0.30 and veh[VP.WHEEL_INERTIA] == 1.2 and veh[VP.STEERING_RATIO] == 16.0


def test_vehicle_files_use_the_estimator_vehicle_keys():
    import tomllib
    keys = {"mass_kg", "lf_m", "lr_m", "track_m", "cg_height_m", "yaw_inertia_kgm2", "wheel_radius_m",
            "wheel_inertia_kgm2", "steering_ratio"}
    for name in ("default", "heavy"):
        path = Path(firmware_sim.__file__).parent / "vehicles" / f"{name}.toml"
        assert set(tomllib.loads(path.read_text())["vehicle"]) == keys


def test_bad_vehicle_file_names_the_key(tmp_path):
    text = (Path(firmware_sim.__file__).parent / "vehicles" / "default.toml").read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace("mass_kg = 1159.0", "mass_kg = -3.0"))
    with pytest.raises(VehicleFileError, match="mass_kg"):
        load_vehicle(bad)
    bad.write_text(text.replace("lf_m = 1.04\n", ""))
    with pytest.raises(VehicleFileError, match="lf_m"):
        load_vehicle(bad)


def test_static_cornering_stiffness_is_realistic():
    veh = load_vehicle()
    fz = veh.static_loads_n()
    cf, cr = fd_slope(veh.params, fz[0]), fd_slope(veh.params, fz[2])
    assert 30e3 < cr < cf < 80e3  # tens of kN/rad per tire, front (more load) stiffer
    assert veh[VP.LR] * cr > veh[VP.LF] * cf  # understeering car


def test_truth_stiffness_is_the_tire_model_slope_at_current_load_and_road():
    res = simulate("road_change", seed=1, sequence="dry,wet")
    tr = res.truth
    veh = res.vehicle
    t = tr["t"]
    dry = np.flatnonzero((t > 1.0) & (t < 5.0))[::25]
    wet = np.flatnonzero(t > 10.0)[::25]
    mu_wet, k_wet = SURFACES["wet"]
    for rows, mu, k in ((dry, 1.0, 1.0), (wet, mu_wet, k_wet)):
        for i in rows:
            cf = 0.5 * (fd_slope(veh.params, tr["fz_fl_n"][i], mu, k) + fd_slope(veh.params, tr["fz_fr_n"][i], mu, k))
            cr = 0.5 * (fd_slope(veh.params, tr["fz_rl_n"][i], mu, k) + fd_slope(veh.params, tr["fz_rr_n"][i], mu, k))
            assert tr["cf_n_per_rad"][i] == pytest.approx(cf, rel=1e-4)
            assert tr["cr_n_per_rad"][i] == pytest.approx(cr, rel=1e-4)
    # wet: stiffness -20 % (at equal load), friction 0.6
    assert np.mean(tr["cf_n_per_rad"][wet]) / np.mean(tr["cf_n_per_rad"][dry]) == pytest.approx(0.8, abs=0.02)
    assert np.mean(tr["mu"][wet]) == pytest.approx(0.6, abs=0.02)


def test_straight_zero_steer_has_no_lateral_motion():
    tr = simulate("straight_cruise", duration_s=20.0).truth
    for key in ("vy_mps", "yaw_rate_deg_s", "beta_deg", "ay_mps2", "y_m"):
        assert np.max(np.abs(tr[key])) < 1e-9, key
    for w in WHEELS:
        assert np.max(np.abs(tr[f"fy_{w}_n"])) < 1e-6
    assert tr["vx_mps"] == pytest.approx(100 * KMH, abs=0.05)  # speed controller holds the speed


@pytest.mark.parametrize("speed_kmh", [60.0, 120.0])
def test_small_ay_steady_cornering_matches_linear_bicycle_yaw_gain(speed_kmh):
    res = simulate("step_steer", speed_kmh=speed_kmh, ay_target=1.0, hold_s=6.0)
    tr = res.truth
    veh = res.vehicle
    last = slice(-100, None)  # the final second: steady state
    delta = np.mean(tr["steer_rad"][last])
    yaw = math.radians(np.mean(tr["yaw_rate_deg_s"][last]))
    vx = np.mean(tr["vx_mps"][last])
    cf, cr = np.mean(tr["cf_n_per_rad"][last]), np.mean(tr["cr_n_per_rad"][last])
    m, lf, lr = veh[VP.MASS], veh[VP.LF], veh[VP.LR]
    wheelbase = lf + lr
    understeer = m / wheelbase * (lr / (2 * cf) - lf / (2 * cr))  # [rad s^2/m]
    linear_gain = vx / (wheelbase + understeer * vx * vx)  # yaw rate / road-wheel angle
    assert yaw / delta == pytest.approx(linear_gain, rel=0.03)
    assert np.std(tr["yaw_rate_deg_s"][last]) < 0.01  # really steady


def test_friction_limit_is_respected_in_hard_manoeuvres():
    for scenario, kwargs in (("step_steer", {"ay_target": 11.0, "speed_kmh": 100.0}),
                             ("mu_split", {}), ("lane_change", {"ay_peak": 8.0, "speed_kmh": 150.0})):
        tr = simulate(scenario, **kwargs).truth
        for w in WHEELS:
            force = np.hypot(tr[f"fx_{w}_n"], tr[f"fy_{w}_n"])
            assert np.all(force <= tr[f"mu_{w}"] * tr[f"fz_{w}_n"] * (1 + 1e-9) + 1e-9), (scenario, w)
        ay = np.abs(tr["ay_mps2"])
        assert ay.max() < 1.05 * 9.81 * tr["mu"].max()


def test_lane_change_reaches_the_calibrated_peak_with_plausible_sideslip():
    for speed in (60.0, 90.0, 150.0):
        tr = simulate("lane_change", speed_kmh=speed, ay_peak=6.0).truth
        assert np.max(np.abs(tr["ay_mps2"])) == pytest.approx(6.0, rel=0.02)
        steer_start = tr["t"][np.argmax(np.abs(tr["steer_rad"]) > 1e-6)]
        assert steer_start == pytest.approx(1.0, abs=0.02)
    tr = simulate("lane_change", speed_kmh=150.0, ay_peak=8.0).truth
    assert np.max(np.abs(tr["ay_mps2"])) == pytest.approx(8.0, rel=0.02)
    assert 2.0 < np.max(np.abs(tr["beta_deg"])) < 5.0


def test_lateral_load_transfer_and_relaxation_lag():
    res = simulate("step_steer", speed_kmh=80.0, ay_target=5.0, roll_dynamics=True)
    tr = res.truth
    veh = res.vehicle
    last = slice(-50, None)
    ay = np.mean(tr["ay_mps2"][last])
    transfer = (np.mean(tr["fz_fr_n"][last] + tr["fz_rr_n"][last] - tr["fz_fl_n"][last] - tr["fz_rl_n"][last])) / 2
    # turning left loads the right (outer) wheels by m a_y h / track in total, plus (roll dynamics on) the
    # lateral shift of the sprung CG, m_s g e sin(phi) / track
    phi = math.radians(np.mean(tr["roll_deg"][last]))
    m_s = veh[VP.MASS] * veh[VP.SPRUNG_SHARE]
    arm = sprung_cg_height(veh.params) - veh[VP.ROLL_AXIS_HEIGHT]
    expected = (veh[VP.MASS] * ay * veh[VP.CG_HEIGHT] + m_s * 9.81 * arm * math.sin(phi)) / veh[VP.TRACK]
    assert transfer == pytest.approx(expected, rel=0.03)
    rigid = simulate("step_steer", speed_kmh=80.0, ay_target=5.0, roll_dynamics=False).truth
    transfer = (np.mean(rigid["fz_fr_n"][last] + rigid["fz_rr_n"][last] - rigid["fz_fl_n"][last]
                        - rigid["fz_rl_n"][last])) / 2
    assert transfer == pytest.approx(veh[VP.MASS] * np.mean(rigid["ay_mps2"][last]) * veh[VP.CG_HEIGHT]
                                     / veh[VP.TRACK], rel=0.03)
    # the lateral force lags the steering (relaxation + yaw build-up): not at steady state 20 ms after ramp end
    i_end = int(round((1.0 + 0.2) / 0.01))
    assert abs(tr["fy_rl_n"][i_end + 2]) < 0.8 * abs(np.mean(tr["fy_rl_n"][last]))


def test_paper_case_stiffness_ranges():
    tr = simulate("paper_case").truth
    t = tr["t"]
    early, late = t < 1.0, t > t[-1] - 1.0
    assert np.mean(tr["cf_n_per_rad"][early]) == pytest.approx(5600, rel=0.02)
    assert np.mean(tr["cr_n_per_rad"][early]) == pytest.approx(18000, rel=0.02)
    assert np.mean(tr["cf_n_per_rad"][late]) == pytest.approx(8000, rel=0.02)
    assert np.mean(tr["cr_n_per_rad"][late]) == pytest.approx(8000, rel=0.02)


def test_every_scenario_runs_and_is_finite():
    for name in REGISTRY:
        kwargs = {"duration_s": 5.0} if name == "straight_cruise" else {}
        res = simulate(name, seed=3, **kwargs)
        assert res.frames and REGISTRY[name].description
        for key, col in res.truth.items():
            assert np.all(np.isfinite(col)), (name, key)
        assert res.truth["vx_mps"].min() > 1.0, name


def test_heavy_vehicle_differs():
    a = simulate("lane_change", speed_kmh=90.0).truth
    b = simulate("lane_change", speed_kmh=90.0, vehicle="heavy").truth
    assert np.mean(b["cf_n_per_rad"]) > 1.3 * np.mean(a["cf_n_per_rad"])
    assert np.max(b["fz_fl_n"]) > np.max(a["fz_fl_n"])


def test_bad_scenario_arguments():
    with pytest.raises(ScenarioError, match="unknown scenario"):
        simulate("no_such")
    with pytest.raises(ScenarioError, match="ay_pek"):
        simulate("lane_change", ay_pek=3.0)
    with pytest.raises(ScenarioError, match="1 kHz"):
        simulate("lane_change", plant_hz=500.0)


def test_tire_load_sensitivity_and_combined_slip():
    from firmware_sim.tires import tire_forces
    vp = load_vehicle().params
    k = [fd_slope(vp, fz) for fz in (1000.0, 3000.0, 6000.0)]
    assert k[0] < k[1] < k[2] and k[0] / 1000.0 > k[1] / 3000.0 > k[2] / 6000.0  # degressive with load
    fx0, fy0 = tire_forces(vp, 0.03, 0.0, 3000.0, 1.0, 1.0)
    fx1, fy1 = tire_forces(vp, 0.03, 0.05, 3000.0, 1.0, 1.0)
    assert fx0 == 0.0 and fx1 > 0 and 0 < fy1 < fy0  # driving slip takes lateral grip away
    peak = max(abs(tire_forces(vp, a, 0.0, 3000.0, 1.0, 1.0)[1]) for a in np.linspace(0, 0.4, 200))
    assert peak == pytest.approx(3000.0 * vp[VP.MU], rel=0.01)  # D = mu Fz at the nominal load


def test_direct_yaw_moment_from_left_right_torque_split():
    plain = simulate("step_steer", ay_target=3.0)
    dyc = simulate("step_steer", ay_target=3.0, yaw_moment_nm=400.0)
    tr = dyc.truth
    last = slice(-50, None)
    veh = dyc.vehicle
    diff = np.mean(tr["torque_fr_nm"][last] - tr["torque_fl_nm"][last])
    assert diff == pytest.approx(2 * veh[VP.WHEEL_RADIUS] * 400.0 / (2 * veh[VP.TRACK]), rel=0.02)
    # eq (3): M_z = (d/2)(Fx_fr + Fx_rr - Fx_fl - Fx_rl), positive (left) helps the left turn: less steer
    fx = {w: np.mean(tr[f"fx_{w}_n"][last]) for w in WHEELS}
    assert veh[VP.TRACK] / 2 * (fx["fr"] + fx["rr"] - fx["fl"] - fx["rl"]) == pytest.approx(400.0, rel=0.05)
    assert dyc.steer_amplitudes_rad[0] < plain.steer_amplitudes_rad[0]


def test_rk4_at_1khz_is_converged():
    a = simulate("lane_change", speed_kmh=120.0).truth
    b = simulate("lane_change", speed_kmh=120.0, plant_hz=4000.0).truth
    assert np.max(np.abs(a["yaw_rate_deg_s"] - b["yaw_rate_deg_s"])) < 0.05  # of a ~15 deg/s peak
    assert np.max(np.abs(a["beta_deg"] - b["beta_deg"])) < 0.01
    assert np.max(np.abs(a["fy_fl_n"] - b["fy_fl_n"])) < 20.0


def test_short_run_ends_before_the_manoeuvre():
    res = simulate("lane_change", duration_s=0.5)
    assert res.steer_amplitudes_rad == [0.0] and np.all(res.truth["steer_rad"] == 0.0)


# ---------------------------------------------------------------- real effects: roll, bank, grade, speed profiles
@pytest.mark.parametrize("vehicle", ["default", "heavy"])
def test_roll_gradient_and_the_tilted_imu(vehicle):
    res = simulate("step_steer", vehicle=vehicle, speed_kmh=80.0, ay_target=6.0, roll_dynamics=True)
    tr, veh = res.truth, res.vehicle
    assert 4.0 <= veh.roll_gradient_deg_per_g <= 6.0
    last = slice(-50, None)
    ay, phi = np.mean(tr["ay_mps2"][last]), np.mean(tr["roll_deg"][last])
    assert phi / (ay / GRAVITY) == pytest.approx(veh.roll_gradient_deg_per_g, rel=0.02)  # rolls outward
    # the body-fixed accelerometer reads f_y cos(phi) + g sin(phi): ~8 % more than the road-plane a_y
    phi_rad = math.radians(phi)
    assert np.mean(tr["ay_imu_mps2"][last]) == pytest.approx(ay * math.cos(phi_rad) + GRAVITY * math.sin(phi_rad),
                                                              rel=1e-3)
    assert np.mean(tr["ay_imu_mps2"][last]) / ay > 1.06
    # the roll is dynamic: it lags and overshoots a little after the 0.2 s steer ramp (damping ratio ~0.5)
    assert np.max(tr["roll_deg"]) > phi * 1.01
    # the IMU frames carry the tilted a_y and the body-frame yaw rate
    ts, lat = _imu(res)
    inside = ts > tr["t"][-50]
    assert np.mean(lat["LAT_ACCEL"][inside]) == pytest.approx(np.mean(tr["ay_imu_mps2"][last]), abs=0.03)


def _imu(res):
    import cantools
    db = cantools.database.load_file(str(Path(__file__).resolve().parent.parent / "dbc" / "vehicle.dbc"))
    fid = db.get_message_by_name("IMU").frame_id
    rows = [(m.timestamp, db.decode_message(fid, bytes(m.data))) for m in res.frames if m.arbitration_id == fid]
    return np.array([t for t, _ in rows]), {k: np.array([r[k] for _, r in rows]) for k in rows[0][1]}


def test_roll_switch_off_is_the_rigid_body():
    on = simulate("lane_change", speed_kmh=90.0, roll_dynamics=True)
    off = simulate("lane_change", speed_kmh=90.0, roll_dynamics=False)
    assert np.all(off.truth["roll_deg"] == 0.0)
    assert np.array_equal(off.truth["ay_imu_mps2"], off.truth["ay_mps2"])
    assert np.max(np.abs(on.truth["roll_deg"])) > 2.0
    # the roll hardly changes the road-plane dynamics (the calibrated a_y peak is the same)
    assert np.max(np.abs(on.truth["ay_mps2"])) == pytest.approx(np.max(np.abs(off.truth["ay_mps2"])), rel=0.02)


def test_bank_acts_on_the_kinematics_not_on_the_accelerometer():
    res = simulate("corner_brake", bank_deg=5.0, decel_mps2=4.0, ay_target=5.0, corner_s=4.0, seed=1)
    tr = res.truth
    t = tr["t"]
    bank = np.radians(tr["bank_deg"])
    grade = np.radians(tr["grade_deg"])
    assert np.max(tr["bank_deg"]) == pytest.approx(5.0)
    # kinematics: dv_y/dt = a_y(specific) - gamma v_x + g cos(grade) sin(bank)
    dvy = np.gradient(tr["vy_mps"], t)
    rhs = tr["ay_mps2"] - np.radians(tr["yaw_rate_deg_s"]) * tr["vx_mps"] + GRAVITY * np.cos(grade) * np.sin(bank)
    assert np.max(np.abs(dvy - rhs)[5:-5]) < 0.05
    assert np.allclose(tr["ay_kin_mps2"], tr["ay_mps2"] + GRAVITY * np.cos(grade) * np.sin(bank))
    # in the banked corner the car turns on less tire force than v^2 / R: the IMU (specific force) misses g sin(bank)
    corner = np.abs(tr["bank_deg"] - 5.0) < 1e-9
    kin = np.mean(tr["ay_kin_mps2"][corner])
    spec = np.mean(tr["ay_mps2"][corner])
    assert kin - spec == pytest.approx(GRAVITY * math.sin(math.radians(5.0)), rel=1e-3)
    assert np.mean(tr["vx_mps"][corner] * np.radians(tr["yaw_rate_deg_s"][corner])) == pytest.approx(kin, rel=0.03)
    sum_fy = sum(tr[f"fy_{w}_n"][corner] for w in WHEELS)
    assert np.mean(sum_fy) / res.vehicle[VP.MASS] == pytest.approx(spec, rel=0.05)


def test_grade_slows_the_car_and_the_driver_holds_speed():
    res = simulate("corner_brake", grade_deg=4.0, straight_s=4.0, seed=2)
    tr = res.truth
    early = tr["t"] < 2.0
    assert np.allclose(tr["ax_kin_mps2"], tr["ax_mps2"] - GRAVITY * np.sin(np.radians(tr["grade_deg"])))
    # holding speed uphill: the tires push (specific force + g sin(grade)), the speed stays on the plan
    window = early & (tr["t"] > 1.0)  # the grade ramps in over the first straight
    assert np.mean(tr["ax_mps2"][window]) == pytest.approx(
        np.mean(GRAVITY * np.sin(np.radians(tr["grade_deg"][window]))), abs=0.1)
    assert tr["grade_deg"][window].max() > 1.5
    assert np.max(np.abs(tr["vx_mps"][early] - 100 * KMH)) < 0.5


@pytest.mark.parametrize("vehicle", ["default", "heavy"])
def test_corner_brake_brakes_into_and_through_the_corner_and_accelerates_out(vehicle):
    res = simulate("corner_brake", vehicle=vehicle, decel_mps2=7.0, ay_target=7.0, seed=3)
    tr, veh = res.truth, res.vehicle
    ax, ay = tr["ax_mps2"], np.abs(tr["ay_mps2"])
    assert -ax.min() == pytest.approx(7.0, abs=0.6)  # the braking zone
    assert np.any((ax < -2.5) & (ay > 4.0))  # trail braking: braking while the lateral force builds
    assert ay.max() == pytest.approx(7.0, rel=0.08)
    assert np.any((ax > 2.0) & (ay > 2.0))  # accelerating out of the corner
    # regenerative braking: the motor torques go negative and carry the braking
    torque = sum(tr[f"torque_{w}_nm"] for w in WHEELS)
    assert torque.min() < -0.8 * 7.0 * veh[VP.MASS] * veh[VP.WHEEL_RADIUS]


@pytest.mark.parametrize("vehicle", ["default", "heavy"])
def test_track_lap(vehicle):
    res = simulate("track", vehicle=vehicle, seed=0)
    tr = res.truth
    assert 60.0 <= res.duration_s <= 90.0
    v = tr["vx_mps"]
    assert v.min() < 18.0 and v.max() > 40.0 and 15.0 <= v.min() and v.max() <= 45.0
    ay = tr["ay_mps2"]
    long_corners = 0
    for sign in (1, -1):  # long corners (> 2.5 s above 8 m/s^2), both directions
        above = np.concatenate(([0], (sign * ay > 8.0).astype(int), [0]))
        edges = np.flatnonzero(np.diff(above))
        long_corners += int(np.sum((edges[1::2] - edges[0::2]) * 0.01 > 2.5))
    assert long_corners >= 4
    assert np.abs(ay).max() < 12.0
    assert -tr["ax_mps2"].min() > 6.5 and tr["ax_mps2"].max() > 2.5  # braking zones, acceleration
    assert 2.5 <= np.max(np.abs(tr["bank_deg"])) <= 5.0 and np.max(np.abs(tr["grade_deg"])) > 1.0
    assert np.max(np.abs(tr["roll_deg"])) > 3.5
    # about one full turn (at the limit the cars run a little wide of the planned path)
    assert np.degrees(tr["heading_rad"][-1]) == pytest.approx(360.0, rel=0.15)
    for key, col in tr.items():
        assert np.all(np.isfinite(col)), key
    for w in WHEELS:
        force = np.hypot(tr[f"fx_{w}_n"], tr[f"fy_{w}_n"])
        assert np.all(force <= tr[f"mu_{w}"] * tr[f"fz_{w}_n"] * (1 + 1e-9) + 1e-9)


def test_bad_roll_keys_are_named(tmp_path):
    text = (Path(firmware_sim.__file__).parent / "vehicles" / "default.toml").read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace("roll_dynamics = false", "roll_dynamics = 1"))
    with pytest.raises(VehicleFileError, match="roll_dynamics"):
        load_vehicle(bad)
    bad.write_text(text.replace("roll_stiffness_nm_per_rad = 54000.0", "roll_stiffness_nm_per_rad = 1000.0"))
    with pytest.raises(VehicleFileError, match="roll_stiffness_nm_per_rad"):
        load_vehicle(bad)
