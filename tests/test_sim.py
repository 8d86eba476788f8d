import json
import subprocess
import sys

import numpy as np
import pytest

from bldc_core.params import SimParams, sample_params
from bldc_core.recording import read_csv
from bldc_sim import ClosedLoop, Effects, simulate
from bldc_sim.dataset import DatasetSpec, load_dataset, write_dataset
from bldc_sim.effects import EFFECT_GROUPS, effects_from_mapping
from bldc_sim.profiles import fixed_profile, from_file, random_steps, training_profile

NOM = SimParams()


def _const_ref(rpm, seconds=1.5, n=1):
    return np.full((n, int(seconds * 1000)), float(rpm))


def test_training_profile_shape_and_levels():
    rng = np.random.default_rng(0)
    ref = training_profile(50, rng)
    assert ref.shape == (50, 5000)
    assert np.all(ref[:, :500] == 0) and np.all(ref[:, 4500:] == 0)
    assert np.all(ref[:, 500] == ref[:, 2499]) and ref.max() <= 400 and ref.min() >= 0
    steps = random_steps(3, rng, 20.0)
    levels = steps[:, 600]
    assert np.all((levels >= 50) & (levels <= 400))
    assert set(np.unique(fixed_profile()[0])) == {0.0, 100.0, 200.0, 300.0, 150.0}


def test_reference_file_with_nan_names_the_row(tmp_path):
    f = tmp_path / "ref.csv"
    f.write_text("t,r\n0,0\n1,100\n2,nan\n")
    with pytest.raises(ValueError, match="'r' row 4"):
        from_file(f)
    f.write_text("t,r\n0,0\n1,100\n2,50\n")
    ref = from_file(f)
    assert ref.shape[1] == 2001 and ref[0, 1500] == 100 and ref[0, -1] == 50


def test_speed_tracks_reference_and_steady_state_physics():
    res = simulate(NOM, _const_ref(300, 3.0), seed=1)
    log = res.log_100hz
    w = log["omega"][0]
    assert abs(np.mean(w[-50:]) - 300) < 5  # the speed PI integrates the error away
    # steady state in the rotor frame: vq = Rs iq + we psi (no di/dt), vd = -we Ls iq
    we = res.omega_true_rad_s[0, -50:] * NOM.motor.pole_pairs
    # the logged command was computed one PWM period earlier and has been held since: rotate it back
    # to the mid-step frame the plant saw it in
    v = (log["vd"][0, -50:] + 1j * log["vq"][0, -50:]) * np.exp(0.5j * we * NOM.current_pi.ts_s)
    vq_model = NOM.motor.rs_ohm * log["iq"][0, -50:] + we * NOM.motor.psi_wb
    assert np.allclose(v.imag, vq_model, atol=0.01)
    assert np.allclose(v.real, -we * NOM.motor.ls_h * log["iq"][0, -50:], atol=0.01)


def test_exact_discretisation_is_stable_at_high_speed():
    res = simulate(NOM, _const_ref(2000, 2.0), seed=2)
    w = res.log_100hz["omega"][0]
    assert np.all(np.isfinite(w)) and abs(np.mean(w[-20:]) - 2000) < 20
    # current limit holds during the acceleration
    assert np.abs(res.log_100hz["iq"]).max() <= NOM.speed_pi.i_max_a * 1.05


def test_voltage_limit_holds():
    res = simulate(NOM, _const_ref(4000, 1.0), seed=2)  # beyond what 48 V can reach with nominal flux
    v = np.hypot(res.log_100hz["va"], res.log_100hz["vb"])
    assert v.max() <= NOM.drive.v_max_v + 1e-6


def test_batch_equals_individual_runs():
    p = sample_params(3, seed=5)
    ref = _const_ref(200, 0.5, 3)
    batch = simulate(p, ref, seed=0, theta0_rad=0.3)
    for k in range(3):
        one = simulate(p.index(k), ref[k:k + 1], seed=0, theta0_rad=0.3)
        assert np.allclose(one.log_100hz["ia"][0], batch.log_100hz["ia"][k])


@pytest.mark.parametrize("group", [g for g in EFFECT_GROUPS if g != "sensor_noise"])
def test_each_effect_is_switchable_and_changes_the_run(group):
    on = {"parameter_mismatch": dict(rs_scale=1.5, psi_scale=0.8), "dead_time": dict(dead_time_v=0.5),
          "coulomb_friction": dict(coulomb_nm=0.02), "viscous_friction": dict(viscous_nms=1e-4),
          "cogging": dict(cogging_nm=0.01), "current_offset": dict(current_offset_alpha_a=0.05),
          "current_gain": dict(current_gain_alpha=1.1), "input_delay": dict(input_delay_s=3e-4),
          "angle_offset": dict(angle_offset_rad=0.2), "voltage_quantisation": dict(voltage_quant_v=0.117),
          "drive_trip": dict(trip_rate_hz=5.0)}[group]
    ref = _const_ref(150, 1.0)
    base = simulate(NOM, ref, Effects(), seed=3, theta0_rad=0.0)
    fx = effects_from_mapping(on)
    assert fx.active() == [group]
    run = simulate(NOM, ref, fx, seed=3, theta0_rad=0.0)
    diff = max(np.abs(run.log_100hz[c] - base.log_100hz[c]).max() for c in ("ia", "ib", "va", "vb"))
    assert diff > 1e-3


def test_effects_all_off_is_the_clean_model():
    ref = _const_ref(150, 0.5)
    a = simulate(NOM, ref, None, seed=3, theta0_rad=0.0)
    b = simulate(NOM, ref, Effects(), seed=3, theta0_rad=0.0)
    assert np.array_equal(a.log_100hz["va"], b.log_100hz["va"])


def test_current_offset_and_angle_offset_show_in_the_logs():
    ref = np.zeros((1, 300))
    plant = ClosedLoop(NOM, Effects(current_offset_alpha_a=0.05, current_gain_beta=1.1), n=1, theta0_rad=0.0)
    plant.i_dq[:] = 1j * 1.0  # 1 A on q = beta axis at theta 0
    obs = plant.observe(0.0)
    assert obs["ia"][0] == pytest.approx(0.05) and obs["ib"][0] == pytest.approx(1.1)
    # the current loop regulates the measured current, so the real current carries -offset
    plant.i_dq[:] = 0
    for _ in range(200):
        plant.step(0.0)
    assert np.mean(plant.observe(0.0)["ia"]) == pytest.approx(0.0, abs=0.01)
    assert (plant.i_dq * np.exp(1j * 7 * plant.theta_m)).real[0] == pytest.approx(-0.05, abs=0.01)
    res = simulate(NOM, ref, Effects(angle_offset_rad=0.3), seed=0, theta0_rad=1.0)
    assert res.log_100hz["theta_e"][0, 0] == pytest.approx(1.3, abs=1e-6)


def test_drive_trip_opens_the_phases_and_freezes_the_speed_reading():
    res = simulate(NOM, _const_ref(200, 3.0), Effects(trip_rate_hz=2.0, trip_duration_s=0.3), seed=4)
    log = res.log_100hz
    off = (np.hypot(log["va"], log["vb"])[0] < 1e-9) & (np.hypot(log["ia"], log["ib"])[0] < 1e-9)
    assert 5 < off.sum() < 250  # some tripped samples, not all
    k = np.flatnonzero(off)
    k = k[k > 50]
    assert np.all(np.abs(np.diff(log["omega"][0, k[:3]])) == 0)  # the drive's reading is frozen...
    assert np.all(res.omega_true_rad_s[0, k] > 0)  # ...while the shaft coasts


def test_voltage_quantisation_of_the_logged_command():
    res = simulate(NOM, _const_ref(150, 1.0), Effects(voltage_quant_v=0.117), seed=0)
    vd = res.log_100hz["vd"][0]
    assert np.allclose((vd / 0.117 - 0.5), np.round(vd / 0.117 - 0.5), atol=1e-6)


def test_encoder_quantisation():
    res = simulate(NOM, _const_ref(123.4, 1.0), Effects(encoder_quant_rpm=3.0), seed=0)
    w = res.log_100hz["omega"][0]
    assert np.allclose(w / 3.0, np.round(w / 3.0))


def test_bad_effect_and_param_values_name_the_field():
    with pytest.raises(ValueError, match="dead_time"):
        effects_from_mapping({"dead_timev": 0.1})
    with pytest.raises(ValueError, match="input_delay_s"):
        effects_from_mapping({"input_delay_s": -1.0})
    bad = SimParams()
    bad.load.jd_kgm2 = -1.0
    with pytest.raises(ValueError, match="load.jd_kgm2"):
        ClosedLoop(bad)


def test_dataset_written_with_manifest_last(tmp_path):
    spec = DatasetSpec(n=6, duration_s=1.0, shard_size=4, seed=1)
    info = write_dataset(spec, tmp_path, workers=1)
    assert info["shards"] == ["shard_0000.npz", "shard_0001.npz"]
    data = load_dataset(tmp_path)
    assert data["ia"].shape == (6, 100) and "param.motor.rs_ohm" in data
    (tmp_path / "manifest.json").unlink()
    with pytest.raises(FileNotFoundError, match="manifest"):
        load_dataset(tmp_path)


def test_cli_sim_run_writes_a_lab_csv(tmp_path):
    out = tmp_path / "run.csv"
    bldc = [sys.executable, "-m", "bldc_core.cli"]
    r = subprocess.run(bldc + ["sim", "run", "--profile", "fixed", "--duration", "3", "--out", str(out),
                               "--param", "load.jd_kgm2=5e-4", "--effect", "dead_time_v=0.3"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    assert summary["effects"] == ["dead_time"]
    rec = read_csv(out)
    assert len(rec) > 2000 and np.max(rec["omega"]) > 250
    r = subprocess.run(bldc + ["sim", "run", "--out", str(tmp_path / "x.csv"), "--param", "load.jd=1"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "load.jd" in r.stderr and not (tmp_path / "x.csv").exists()


def test_voltage_replay_explains_a_simulated_run_and_calibration_helps_on_the_real_motor(validation_file):
    from bldc_core.params import MotorParams
    from bldc_sim.identify import identify_motor
    from bldc_sim.replay import voltage_replay

    ref = random_steps(1, np.random.default_rng(0), 8.0)
    rec = simulate(NOM, ref, Effects(encoder_quant_rpm=0.0), seed=0).recording(0)
    own = voltage_replay(rec, NOM.motor, NOM.j_total_kgm2)
    wrong = voltage_replay(rec, MotorParams(psi_wb=0.7 * NOM.motor.psi_wb), NOM.j_total_kgm2)
    assert own.current_rmse_a < 0.5 * own.current_rms_a and own.speed_rmse_rpm < 30
    assert wrong.current_rmse_a > 3 * own.current_rmse_a
    real = read_csv(validation_file)
    nominal = voltage_replay(real, MotorParams(), NOM.j_total_kgm2, window=2000)
    p = identify_motor([real])["params"]
    fitted = voltage_replay(real, MotorParams(rs_ohm=p["rs_ohm"], ls_h=p["ls_h"], psi_wb=p["psi_wb"]), p["j_kgm2"],
                            p["b_nms"], p["coulomb_nm"], window=2000)
    assert fitted.current_rmse_a < 0.3 * nominal.current_rmse_a
    assert fitted.speed_rmse_rpm < 0.2 * nominal.speed_rmse_rpm
