import math

import numpy as np
import pytest
import torch

from bldc_core.estimator import Sample, make_estimator, run_estimator
from bldc_core.recording import read_csv
from icl.features import Normalisation, window_features
from icl.infer import rollout
from icl.model import ModelConfig, SpeedTransformer
from icl.stream import IclEstimator, NumpyForward, default_checkpoint, export_onnx
from icl.train import TrainConfig, load_checkpoint, train


def test_reference_configuration_is_the_papers():
    cfg = ModelConfig()
    assert (cfg.n_layer, cfg.n_head, cfg.d_model, cfg.d_mlp, cfg.context, cfg.n_in) == (8, 4, 16, 64, 10, 5)
    m = SpeedTransformer(cfg)
    assert 24_000 <= m.n_params() <= 26_000
    # blocks carry no biases
    assert not [n for n, _ in m.named_parameters() if n.startswith("blocks") and n.endswith("bias")]
    small = SpeedTransformer(ModelConfig(n_layer=2, d_model=8, n_head=2, d_mlp=16))
    assert small.n_params() < m.n_params() / 5


def test_model_is_causal_last_token_output():
    m = SpeedTransformer(ModelConfig()).eval()
    x = torch.randn(3, 10, 5)
    y = m(x)
    x2 = x.clone()
    x2[:, :5] += 1.0  # earlier tokens matter...
    assert not torch.allclose(m(x2), y)
    assert m(x[:, :7]).shape == (3, 1)  # ...and shorter windows are accepted


def test_features_do_not_depend_on_the_rotor_angle():
    rng = np.random.default_rng(0)
    ia, ib, va, vb = rng.normal(size=(4, 10))
    fb = rng.normal(size=10) * 100
    norm = Normalisation()
    f0 = window_features(ia, ib, va, vb, fb, norm)
    rot = np.exp(1j * 1.234)
    i2, v2 = (ia + 1j * ib) * rot, (va + 1j * vb) * rot
    f1 = window_features(i2.real, i2.imag, v2.real, v2.imag, fb, norm)
    assert np.allclose(f0, f1, atol=1e-6)
    assert np.allclose(f0[:, 4], fb / norm.omega_scale_rpm)


@pytest.fixture(scope="module")
def shipped():
    return default_checkpoint("low")


def test_numpy_forward_matches_torch(shipped):
    model, norm, _ = load_checkpoint(shipped)
    x = np.random.default_rng(1).normal(size=(64, 10, 5))
    with torch.inference_mode():
        ref = model(torch.from_numpy(x.astype(np.float32))).numpy()
    assert np.abs(NumpyForward(model.state_dict(), model.cfg)(x) - ref).max() < 1e-5


def test_onnx_matches_torch(shipped, tmp_path):
    assert export_onnx(shipped, tmp_path / "m.onnx") <= 1e-5


def test_stream_equals_batch_rollout_and_handles_bad_input(shipped, validation_file):
    rec = read_csv(validation_file).slice(0, 300)
    est = IclEstimator(shipped, output_tau_s=0.0)
    out = run_estimator(est, rec)
    model, norm, _ = load_checkpoint(shipped)
    batch = rollout(model, *(rec[s][None] for s in ("ia", "ib", "va", "vb")), norm)[0]
    assert np.abs(out - batch).max() < 1e-2
    # the published estimate is the raw one through the checkpoint's first-order low-pass
    tau = IclEstimator(shipped).output_tau_s
    assert tau > 0
    smooth = run_estimator(IclEstimator(shipped), rec)
    a = 0.01 / (0.01 + tau)
    expect = np.zeros_like(out)
    for k in range(len(out)):
        expect[k] = (expect[k - 1] if k else 0.0) + a * (out[k] - (expect[k - 1] if k else 0.0))
    assert np.abs(smooth - expect).max() < 1e-6
    est.reset()
    flags = [est.step(Sample(k * 0.01, 0.1, 0.0, 0.01, 0.0)).valid for k in range(12)]
    assert flags[:9] == [False] * 9 and all(flags[9:])
    last = est.step(Sample(0.12, 1.0, 0.0, 0.1, 0.0))
    for bad in (Sample(0.13, math.nan, 0, 0, 0), Sample(0.14, 0, 0, math.inf, 0), Sample(0.15, 1e6, 0, 0, 0)):
        e = est.step(bad)
        assert not e.valid and math.isfinite(e.omega_rad_s) and e.omega_rad_s == pytest.approx(last.omega_rad_s)
    assert est.rejected == 3


def test_registry_builds_both_estimators():
    assert make_estimator("icl").name == "icl"
    with pytest.raises(ValueError, match="unknown estimator"):
        make_estimator("kalman")


def test_shipped_checkpoint_beats_the_paper_on_real_files(shipped, real_files):
    est = IclEstimator(shipped)
    for f in real_files:
        rec = read_csv(f)
        rmse = np.sqrt(np.mean((run_estimator(est, rec)[:2000] - rec["omega"][:2000]) ** 2))
        meta = np.sqrt(np.mean((rec["omega_meta"][:2000] - rec["omega"][:2000]) ** 2))
        assert rmse < meta, f"{f.name}: icl {rmse:.1f} rpm vs recorded transformer {meta:.1f} rpm"


def test_training_runs_resumes_and_saves_plain_dicts(tmp_path):
    cfg = TrainConfig(n_train=8, n_val=4, duration_s=1.0, steps=30, batch=16, eval_every=15, warmup=5,
                      rollout_from=15, rollout_every=10, rollout_trajectories=4, effects="none",
                      model=ModelConfig(n_layer=2, d_model=8, n_head=2, d_mlp=16).to_dict())
    out = tmp_path / "ck.pt"
    best, hist = train(cfg, out, log=lambda *a, **k: None)
    assert out.exists() and (tmp_path / "ck.last.pt").exists() and len(hist) == 2
    ck = torch.load(out, weights_only=False)
    assert {"state_dict", "model_config", "normalisation", "data_seed", "code_version", "train_config"} <= set(ck)
    assert isinstance(ck["normalisation"], dict) and isinstance(ck["model_config"], dict)
    cfg.steps = 45
    _, hist2 = train(cfg, tmp_path / "ck2.pt", resume=tmp_path / "ck.last.pt", log=lambda *a, **k: None)
    assert hist2[-1]["step"] == 45 and hist2[0]["step"] == 15


def test_node_publishes_estimates_from_the_sample_stream(validation_file, monkeypatch):
    rclpy = pytest.importorskip("rclpy")
    import os
    import time

    from geometry_msgs.msg import TwistWithCovarianceStamped
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import JointState

    from bldc_core import msgconv, rosqos, topics
    from bldc_core.estimator_node import EstimatorNode
    from icl_estimator_node.node import OPTIONS, _make

    monkeypatch.setenv("ROS_DOMAIN_ID", str(100 + os.getpid() % 50))
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    rec = read_csv(validation_file).slice(0, 200)
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx)
    try:
        node = EstimatorNode("icl_estimator_node", _make, OPTIONS, context=ctx)
        peer = rclpy.create_node("icl_test_peer", context=ctx)
        got = []
        peer.create_subscription(TwistWithCovarianceStamped, topics.estimate_topic("icl"), got.append, rosqos.qos("estimate"))
        pub = peer.create_publisher(JointState, topics.SAMPLES, rosqos.qos("samples"))
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(node)
        ex.add_node(peer)
        for _ in range(100):
            ex.spin_once(timeout_sec=0.02)
            if pub.get_subscription_count():
                break
        # a 1 kHz stream made of each 100 Hz sample and 9 copies 1 ms apart: the node must pick the originals
        for k in range(len(rec)):
            for j in range(10):
                s = Sample(rec["t"][k] + j * 1e-3, rec["va"][k], rec["vb"][k], rec["ia"][k], rec["ib"][k])
                if j == 3:
                    s = Sample(s.t_s, math.nan, 0.0, 0.0, 0.0)
                pub.publish(msgconv.sample_to_msg(s))
                ex.spin_once(timeout_sec=0.0)
                ex.spin_once(timeout_sec=0.0)
        deadline = time.monotonic() + 10
        while (len(got) < len(rec) - 9 or node.count < 10 * len(rec)) and time.monotonic() < deadline:
            ex.spin_once(timeout_sec=0.01)
        assert node.bad_messages == len(rec)
        assert len(got) == len(rec) - 9  # warm-up estimates are withheld
        offline = run_estimator(IclEstimator(default_checkpoint("low")), rec)
        online = np.array([m.twist.twist.angular.z for m in got]) * 60 / (2 * np.pi)
        assert np.allclose(online, offline[9:], atol=1e-3)
        assert all(m.header.frame_id == "icl" for m in got)
        ex.shutdown()
        node.destroy_node()
        peer.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)


def _spinning_phasors(omega_rpm, n, v_mag=20.0, pole_pairs=7, ts_s=0.01):
    theta = np.cumsum(np.full(n, omega_rpm * 2 * np.pi / 60 * pole_pairs * ts_s))
    return v_mag * np.exp(1j * theta), 1.0 * np.exp(1j * (theta - 0.3))


def test_phase_lock_keeps_the_branch_and_holds_through_a_trip():
    from icl.phaselock import PhaseLock

    lock = PhaseLock(max_step_rpm=25.0)
    branch = 2 * lock.alias_limit_rpm
    assert branch == pytest.approx(60 / (7 * 0.01))
    v, i = _spinning_phasors(2000.0, 50)
    rng = np.random.default_rng(3)
    prev = 1990.0
    for k in range(1, 50):
        # a model output one branch off (the failure the lock exists for) or merely noisy
        model = 2000.0 - branch if k % 7 == 0 else 2000.0 + rng.normal(0, 60)
        prev = lock.step(model, prev, v[k], v[k - 1], i[k])
        assert prev == pytest.approx(2000.0, abs=1e-6)
    # drive off (trip): nothing measured, the estimate is held, and the branch survives the restart
    assert lock.step(0.0, 2000.0, 0.01 + 0j, v[5], 0.01 + 0j) == 2000.0
    # below the alias limit the model's output passes untouched
    assert lock.step(300.0, 310.0, v[2], v[1], i[2]) == 300.0
    # a speed change larger than half a branch plus max_step in one sample is beyond the lock (documented)
    v2, _ = _spinning_phasors(2000.0 + 0.6 * branch, 2)
    assert abs(lock.step(2000.0, 2000.0, v2[1], v2[0], i[1]) - (2000.0 + 0.6 * branch)) > 100
    with pytest.raises(ValueError, match="phase_lock.max_step_rpm"):
        PhaseLock(max_step_rpm=-1.0)


def test_phase_lock_vectorised_equals_streaming_path():
    from icl.phaselock import PhaseLock

    lock = PhaseLock(max_step_rpm=50.0)
    rng = np.random.default_rng(5)
    n = 400
    model = rng.uniform(-3000, 3000, n)
    prev = model + rng.normal(0, 300, n)
    vn, vp, i_n = (rng.normal(size=n) + 1j * rng.normal(size=n)) * rng.choice([0.1, 5.0, 20.0], (3, n))
    vec = lock.apply(model, prev, vn, vp, i_n)
    one = np.array([lock.step(float(a[0]), float(a[1]), complex(a[2]),
                    complex(a[3]), complex(a[4])) for a in zip(model, prev, vn, vp, i_n)])
    assert np.allclose(vec, one, atol=1e-9)
    # every branch of the rule is exercised: untouched, held, locked
    assert (vec == model).any() and (vec == prev).any() and ((vec != model) & (vec != prev)).any()


def test_shipped_high_speed_checkpoint_locks_and_stream_equals_batch():
    """The shipped high-speed estimator on a short simulated 2000 rpm run: the streaming estimator and
    the batched rollout agree (same lock, same feedback), and the lock beats the model alone."""
    from bldc_core.params import sample_params
    from bldc_sim import simulate
    from bldc_sim.profiles import random_steps
    from icl.phaselock import lock_of

    ck = default_checkpoint("high")
    model, norm, meta = load_checkpoint(ck)
    lock = lock_of(meta, norm)
    assert lock is not None and lock.pole_pairs == norm.demodulate_pole_pairs
    rng = np.random.default_rng(11)
    res = simulate(sample_params(3, rng), random_steps(3, rng, 6.0, 900.0, 2400.0), seed=1)
    log, truth = res.log_100hz, res.omega_true_rad_s * 60 / (2 * np.pi)
    sig = [log[s] for s in ("ia", "ib", "va", "vb")]
    locked = rollout(model, *sig, norm, lock=lock)
    alone = rollout(model, *sig, norm)
    rmse = lambda e: float(np.sqrt(np.mean(e ** 2)))  # noqa: E731
    assert rmse(locked - truth) < 30.0 and rmse(locked - truth) < rmse(alone - truth)
    est = IclEstimator(ck, backend="numpy")
    assert est.lock is not None and IclEstimator(ck, backend="numpy", phase_lock=False).lock is None
    ia, ib, va, vb = (s[0] for s in sig)
    stream = np.array([est.step(Sample(k * 0.01, va=va[k], vb=vb[k], ia=ia[k], ib=ib[k])).omega_rad_s
                       for k in range(len(truth[0]))])
    assert np.abs(stream * 60 / (2 * np.pi) - locked[0]).max() < 1e-2
    # a corrupt sample at speed (never entered): the next advance spans 20 ms, the lock must not read
    # it as 10 ms (that would put the estimate on another branch for good)
    est.reset()
    branch = 2 * lock.alias_limit_rpm
    folded = np.abs((truth[0] + branch / 2) % branch - branch / 2)  # the error a 20 ms advance read as 10 ms gives
    k_bad = int(np.argmax((truth[0] > 1000) & (folded > 200)))
    assert k_bad > 0
    out = []
    for k in range(len(truth[0])):
        smp = Sample(k * 0.01, va=math.nan, vb=vb[k], ia=ia[k], ib=ib[k]) if k == k_bad else \
            Sample(k * 0.01, va=va[k], vb=vb[k], ia=ia[k], ib=ib[k])
        out.append(est.step(smp).omega_rad_s * 60 / (2 * np.pi))
    after = np.array(out[k_bad + 1:]) - truth[0, k_bad + 1:]
    assert est.rejected == 1 and np.abs(after).max() < 100.0 and rmse(after) < 30.0


def test_residual_feedback_head_adds_the_fed_back_estimate_in_every_backend():
    cfg = ModelConfig(residual_feedback=True)
    m = SpeedTransformer(cfg).eval()
    plain = SpeedTransformer(ModelConfig()).eval()
    plain.load_state_dict(m.state_dict())
    x = np.random.default_rng(2).normal(size=(16, 10, 5))
    xt = torch.from_numpy(x.astype(np.float32))
    with torch.inference_mode():
        y, y0 = m(xt).numpy(), plain(xt).numpy()
    assert np.allclose(y - y0, x[:, -1, -1:], atol=1e-5)
    assert np.abs(NumpyForward(m.state_dict(), cfg)(x) - y).max() < 1e-5
