"""Sim-to-real diagnosis (sim2real): the residual model against the simulator's effect definitions,
blind verdicts on simulated recordings with a hidden effect (with and without the true effect among
the candidates), the real-data verdict and the CLI contract."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from bldc_core.recording import Recording, write_csv
from sim2real.diagnose import decide, run_diagnosis, to_json
from sim2real.effects_fit import CANDIDATES, ELECTRICAL, MECHANICAL
from sim2real.localise import harmonic_shares
from sim2real.signals import prepare
from sim2real.withheld import CLASSES, _param_error, make_cases

REPO = Path(__file__).resolve().parents[1]
BLDC = [sys.executable, "-c", "import sys; from bldc_core.cli import main; sys.exit(main())"]


@pytest.fixture(scope="module")
def cases():
    """One case per class (10 motors x 2 runs of 15 s, one batch of the simulator)."""
    return make_cases(1, seed=11, duration_s=15.0)


@pytest.fixture(scope="module")
def diagnosed(cases):
    # without the closed-loop replay (it costs a simulator batch per case; tested on two cases below)
    return [run_diagnosis([c["fit"]], [c["holdout"]], closed_loop=False) for c in cases]


@pytest.fixture(scope="module")
def diagnosed_loop(cases):
    """With the closed-loop replay: a mechanical (Coulomb) and an electrical (dead-time) case."""
    return {c["cls"]: run_diagnosis([c["fit"]], [c["holdout"]]) for c in cases
            if c["cls"] in ("coulomb_friction", "dead_time")}


def test_residual_model_recovers_each_effect_of_the_simulator(cases, diagnosed):
    """The simulator is the reference definition: every effect's fitted physical parameter matches the
    value the simulator ran with."""
    tol = {"dead_time": 0.25, "current_offset": 0.25, "current_gain": 0.35, "input_delay": 0.05,
           "angle_offset": 0.05, "coulomb_friction": 0.1, "viscous_friction": 0.15, "cogging": 0.35}
    checked = 0
    for c, r in zip(cases, diagnosed):
        if c["cls"] in tol:
            ent = next(e for e in r["effects"] if e["name"] == c["cls"])
            err = _param_error(c["cls"], c["effect"], ent["params"])
            assert err is not None and err < tol[c["cls"]], (c["cls"], c["effect"], ent["params"], err)
            checked += 1
        if c["cls"] == "parameter_mismatch":
            pm = next(e for e in r["effects"] if e["name"] == "parameter_mismatch")
            for k, v in c["effect"].items():
                fac = {"rs_scale": "rs", "ls_scale": "ls", "psi_scale": "psi", "j_scale": "jm"}[k]
                true = v * c["nuisance"][fac] if k != "j_scale" else v
                if k != "ls_scale":  # Ls is weakly identifiable at 100 Hz and small currents
                    assert abs(pm["params"][k] / true - 1) < 0.08, (k, true, pm["params"])
    assert checked == len(tol)


def test_blind_verdicts_and_no_confident_wrong_claim_without_the_true_effect(cases, diagnosed):
    verdicts = [(c["cls"], r["verdict"]) for c, r in zip(cases, diagnosed)]
    correct = sum(t == v for t, v in verdicts)
    assert correct >= 9, verdicts
    for c, r in zip(cases, diagnosed):
        if r["verdict"] == c["cls"] and c["cls"] != "none":
            assert r["effects"][0]["name"] == c["cls"]  # the list is sorted best first
            assert r["effects"][0]["shrink"] > 0.2
        if c["cls"] == "none":
            continue
        it = r["_internal"]
        d = decide(it["entries"], it["pm"], [x for x in CANDIDATES if x != c["cls"]], it["g_base"], it["structure"])
        assert d["verdict"] == "none", (c["cls"], d["verdict"])   # never a wrong effect with confidence
    # and the model check really can fail: a clean motor explained by nothing
    none_case = next(r for c, r in zip(cases, diagnosed) if c["cls"] == "none")
    assert none_case["verdict"] == "none" and not any(e.get("supported") for e in none_case["effects"]
                                                      if e["name"] not in ("none",))


def test_gap_localisation_and_json_contract(cases, diagnosed):
    k = [c["cls"] for c in cases].index("current_offset")
    out = to_json(diagnosed[k])
    json.dumps(out)  # plain JSON
    assert set(["verdict", "effects", "where", "gap"]) <= set(out)
    for e in out["effects"]:
        assert {"name", "params", "gap_before", "gap_after", "shrink"} <= set(e)
    assert {"fit", "holdout"} <= set(out["gap"])
    assert out["gap"]["holdout"]["verdict"]["current_a"] < 0.5 * out["gap"]["holdout"]["calibrated"]["current_a"]
    freq = {w["region"]: w["share"] for w in out["where"] if w["kind"] == "frequency" and w["channel"] == "current"}
    # a current-sensor offset is constant in the stationary frame: the -1x harmonic in the rotor frame
    assert max(freq, key=freq.get).startswith("-1x"), freq
    kinds = {w["kind"] for w in out["where"]}
    assert {"speed_band", "current_band", "motion", "time", "frequency"} <= kinds


def test_closed_loop_current_residual_sees_friction_and_ignores_electrical_effects(cases, diagnosed_loop):
    """Replaying the reference through the simulated speed controller: a hidden Coulomb friction shows
    in the q current the calibrated model needs (the real drive pushes Tc / kt more), far above the
    replay's floor, and the fitted friction removes it; an electrical effect leaves it unchanged."""
    cou, dt = diagnosed_loop["coulomb_friction"], diagnosed_loop["dead_time"]
    assert cou["verdict"] == "coulomb_friction" and dt["verdict"] == "dead_time"
    for part in ("fit", "holdout"):
        gc, gd = cou["gap"][part], dt["gap"][part]
        floor = gd["calibrated"]["iq_loop_a"]               # no load torque missing: the replay's floor
        assert floor < 0.015, gd["calibrated"]
        assert gc["calibrated"]["iq_loop_a"] > 5 * floor, (gc["calibrated"], floor)
        tc = next(c for c in cases if c["cls"] == "coulomb_friction")["effect"]["coulomb_nm"]
        kt = 1.5 * 7 * cou["calibration"]["fit"]["psi_wb"]
        assert abs(gc["calibrated"]["iq_loop_a"] / (tc / kt) - 1) < 0.2   # ~ the steady Tc / kt
        # the stiff-controller limit (torque balance in amperes) agrees with the replay
        assert abs(gc["calibrated"]["iq_locked_a"] / gc["calibrated"]["iq_loop_a"] - 1) < 0.2
        sh = gc["verdict_shrink_vs_calibrated"]
        assert sh["iq_loop"] >= 0.7 and sh["current_model"] >= 0.7, sh
        assert sh["current"] == pytest.approx(0.0, abs=0.02)             # the voltage replay cannot see it
        # electrical effect: the closed-loop residual hardly moves, the combined follows the voltage replay
        shd = gd["verdict_shrink_vs_calibrated"]
        assert abs(shd["iq_loop"]) < 0.3 and abs(shd["current_model"] - shd["current"]) < 0.1, shd
    # JSON contract: every gap dict carries the closed-loop keys, the combined is their quadrature sum
    out = to_json(cou)
    json.dumps(out)
    dicts = [g for part in ("fit", "holdout") for k, g in out["gap"][part].items() if isinstance(g, dict) and "current_a" in g]
    dicts += [e[w][part] for e in out["effects"] for w in ("gap_before", "gap_after") for part in e[w]]
    assert len(dicts) > 20
    for g in dicts:
        assert {"iq_loop_a", "current_model_a", "iq_locked_a", "current_a"} <= set(g), g
        assert g["current_model_a"] == pytest.approx(np.hypot(g["current_a"], g["iq_loop_a"]), rel=1e-3, abs=2e-6)
    for f in out["gap"]["holdout_per_recording"]:
        assert {"calibrated", "verdict", "shrink"} <= set(f["current_model"])
    assert out["closed_loop"]["on"]
    for r in out["closed_loop"]["recordings"]:   # the speed PI identified from the recording (simulator: 0.1)
        assert abs(r["kp_a_per_rad_s"] / 0.1 - 1) < 0.15 and 1.0 < r["i_max_a"] < 1.3, r


def test_harmonic_split_and_angle_reconstruction():
    rng = np.random.default_rng(0)
    th = np.cumsum(rng.uniform(0.2, 2.5, 3000))
    e = 0.1 * np.exp(-1j * th) + 0.01 * (rng.standard_normal(3000) + 1j * rng.standard_normal(3000))
    sh = harmonic_shares(e, th)
    assert sh["-1x (stationary-frame constant)"] > 0.9
    # a drive that logs its extrapolated angle with late corrections is recognised and repaired
    t = np.arange(2000) * 0.01
    w = 2 * np.pi * 100 / 60 * (1 + 0.6 * np.sin(4.0 * t))       # mechanical rad/s
    th_true = 7 * np.cumsum(w) * 0.01
    th_log, held = th_true.copy(), w.copy()
    for k in range(1, 2000):
        if k % 12:  # capture every 12th sample only; in between the drive extrapolates with the held speed
            th_log[k] = th_log[k - 1] + 7 * held[k - 1] * 0.01
            held[k] = held[k - 1]
    rec = Recording({"t": t, "ia": np.zeros(2000) + 0.1, "ib": np.zeros(2000), "va": np.ones(2000),
                     "vb": np.zeros(2000), "theta_e": th_log % (2 * np.pi), "omega": held * 60 / (2 * np.pi)})
    s = prepare(rec)
    assert s.meta["angle_extrapolated"]
    err_log = np.abs(np.angle(np.exp(1j * (th_log - th_true))))
    err_rec = np.abs(np.angle(np.exp(1j * (s.theta_u - th_true))))
    assert err_rec[50:-50].mean() < 0.3 * err_log[50:-50].mean()


def test_real_motor_verdict_shrinks_the_gap_on_held_out_files(real_files, validation_file):
    from bldc_core.recording import load_recording

    fit = [load_recording(validation_file)]
    ho = [load_recording(f) for f in real_files if f != validation_file]
    r = run_diagnosis(fit, ho, closed_loop=False)   # the real-data bar is on the speed gap
    assert r["wall_s"] < 60
    assert r["verdict"] == "coulomb_friction", [(e["name"], e["shrink"]) for e in r["effects"]]
    tc = r["effects"][0]["params"]["coulomb_nm"]
    assert 0.005 < tc < 0.02
    for f in r["gap"]["holdout_per_recording"]:
        assert f["shrink"] >= 0.25, f      # the bar: >= 25 % below the parameter-only calibration
    cal = r["calibration"]["fit"]
    assert 0.6 < cal["psi_wb"] / 0.0176 < 0.8  # the real flux linkage is ~0.7 x nominal
    assert r["noise_reaction"]["on"]            # the lab drive's current loop reacts to sensor noise


def test_cli_diagnose_writes_json_and_report_and_rejects_bad_input(cases, tmp_path):
    c = next(c for c in cases if c["cls"] == "input_delay")
    f1, f2 = write_csv(c["fit"], tmp_path / "fit.csv"), write_csv(c["holdout"], tmp_path / "ho.csv")
    out = tmp_path / "d.json"
    r = subprocess.run(BLDC + ["diagnose", str(f1), "--holdout", str(f2), "--json", str(out), "--report",
                               str(tmp_path / "rep"), "--closed-loop", "off"], capture_output=True, text=True, timeout=120,
                       cwd=REPO)
    assert r.returncode == 0, r.stderr
    j = json.loads(out.read_text())
    assert j["verdict"] == "input_delay"
    assert abs(j["effects"][0]["params"]["input_delay_s"] - c["effect"]["input_delay_s"]) < 3e-5
    assert all((tmp_path / "rep" / n).stat().st_size > 1000 for n in
               ("residual_time.png", "residual_map.png", "residual_spectrum.png", "effects.png"))
    r = subprocess.run(BLDC + ["diagnose", str(f1), "--json", str(out), "--candidates", "dead_time,bogus"],
                       capture_output=True, text=True, timeout=60, cwd=REPO)
    assert r.returncode == 2 and "bogus" in r.stderr
    r = subprocess.run(BLDC + ["diagnose", str(tmp_path / "missing.csv"), "--json", str(out)],
                       capture_output=True, text=True, timeout=60, cwd=REPO)
    assert r.returncode == 2 and "missing.csv" in r.stderr


def test_class_list_is_the_library_plus_none():
    assert set(CLASSES) == set(ELECTRICAL) | set(MECHANICAL) | {"parameter_mismatch", "none"}
