import numpy as np
import pytest

from bldc_core import frames
from bldc_core.params import ParamRanges, SimParams, params_from_mapping, sample_params
from bldc_core.recording import RecordingError, read_csv, write_csv, Recording, REQUIRED
from bldc_core.units import alias_limit_rpm, rad_s_to_rpm, rpm_to_rad_s


def test_clarke_park_round_trip():
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=100), rng.normal(size=100)
    c = -a - b
    al, be = frames.clarke(a, b, c)
    a2, b2, c2 = frames.inv_clarke(al, be)
    assert np.allclose([a, b, c], [a2, b2, c2])
    th = rng.uniform(-np.pi, np.pi, 100)
    d, q = frames.park(al, be, th)
    al2, be2 = frames.inv_park(d, q, th)
    assert np.allclose(al, al2) and np.allclose(be, be2)


def test_amplitude_invariant_clarke():
    th = np.linspace(0, 2 * np.pi, 50)
    al, be = frames.clarke(np.cos(th), np.cos(th - 2 * np.pi / 3), np.cos(th + 2 * np.pi / 3))
    assert np.allclose(np.hypot(al, be), 1.0)


def test_units_and_alias_limit():
    assert rad_s_to_rpm(rpm_to_rad_s(123.0)) == pytest.approx(123.0)
    assert alias_limit_rpm(7) == pytest.approx(428.57, abs=0.01)


def test_sample_params_ranges_and_seed():
    p = sample_params(2000, seed=3)
    nom = SimParams()
    ratio = p.motor.rs_ohm / nom.motor.rs_ohm
    assert 0.5 <= ratio.min() and ratio.max() <= 1.5 and ratio.std() > 0.2
    jd = p.load.jd_kgm2 / nom.load.jd_kgm2
    assert jd.min() >= 0.1 and jd.max() <= 10.0
    assert np.array_equal(sample_params(5, seed=3).motor.ls_h, sample_params(5, seed=3).motor.ls_h)
    assert not np.array_equal(sample_params(5, seed=3).motor.ls_h, sample_params(5, seed=4).motor.ls_h)
    assert p.batch_size() == 2000
    assert ParamRanges().jd == (0.1, 10.0)


def test_unknown_and_negative_parameters_name_the_field():
    with pytest.raises(ValueError, match="motor.rs"):
        params_from_mapping({"motor.rs": 0.3})
    with pytest.raises(ValueError, match="load.jd_kgm2"):
        params_from_mapping({"load.jd_kgm2": -1e-3})
    p = params_from_mapping({"motor.rs_ohm": 0.5})
    assert p.motor.rs_ohm == 0.5 and p.motor.ls_h == SimParams().motor.ls_h


def test_read_real_csv(real_files):
    rec = read_csv(real_files[0])
    assert len(rec) == 2201 and set(REQUIRED) <= set(rec.columns)
    assert rec.ts_s == pytest.approx(0.01)
    assert "omega_meta" in rec


def _write(tmp_path, header, rows):
    p = tmp_path / "x.csv"
    p.write_text(",".join(header) + "\n" + "\n".join(",".join(map(str, r)) for r in rows) + "\n")
    return p


def test_csv_errors_name_the_column(tmp_path):
    cols = list(REQUIRED)
    with pytest.raises(RecordingError, match="omega"):
        read_csv(_write(tmp_path, cols[:-1], [[0] * 6, [0.01] + [0] * 5]))
    bad = [[0, 0, 0, 0, 0, 0, 0], [0.01, 0, "abc", 0, 0, 0, 0]]
    with pytest.raises(RecordingError, match="'ib'.*row 3"):
        read_csv(_write(tmp_path, cols, bad))
    # any order, extra columns ignored
    rec = read_csv(_write(tmp_path, ["omega", "foo"] + cols[:-1], [[1, 9] + [0, 0, 0, 0, 0, 0], [2, 9, 0.01, 0, 0, 0, 0, 0]]))
    assert list(rec["omega"]) == [1.0, 2.0] and "foo" not in rec


def test_write_csv_atomic_round_trip(tmp_path):
    cols = {c: np.arange(5, dtype=float) * (i + 1) for i, c in enumerate(REQUIRED)}
    out = write_csv(Recording(cols), tmp_path / "r.csv")
    back = read_csv(out)
    assert np.allclose(back["omega"], cols["omega"])
    assert not list(tmp_path.glob("*.part"))


def test_decimator_stays_on_the_grid_for_hours_of_wall_clock_stamps():
    from bldc_core.estimator import Decimator

    d = Decimator(0.01)
    t0 = 1_797_000_000.0  # wall-clock stamps (s since 1970)
    # 70 minutes of a 1 kHz stream
    sel = [k for k in range(4_200_000) if d.accept(t0 + k * 1e-3)]
    assert sel[:3] == [0, 10, 20] and len(sel) == 420_000
    assert all(k % 10 == 0 for k in sel)
    # a late sample keeps the stream going, a jump back re-locks
    d.reset()
    assert d.accept(0.0) and not d.accept(0.001) and d.accept(0.0105) and d.accept(0.02) and d.accept(0.005)


def test_results_page_summarises_the_sim_evaluations_present(tmp_path):
    import json

    from bldc_core.results import sim_eval_lines

    assert sim_eval_lines(tmp_path) == []
    (tmp_path / "icl_sim_eval_high.json").write_text(json.dumps(
        {"profile": "random steps 250-2500 rpm, 20 s", "n_motors": 200, "seed": 7, "rmse_rpm": 39.81,
         "median_motor_rmse_rpm": 5.43, "p90_motor_rmse_rpm": 9.88}))
    rows = [ln for ln in sim_eval_lines(tmp_path) if ln.startswith("| icl_high")]
    assert rows == ["| icl_high (phase lock) | random steps 250-2500 rpm, 20 s, 200 motors, seed 7 | 39.8 | 5.4 | 9.9 | "
                    "[icl_sim_eval_high.json](icl_sim_eval_high.json) |"]
