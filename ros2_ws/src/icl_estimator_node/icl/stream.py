"""Streaming transformer estimator: O(1) work per 100 Hz step, never a NaN out.

Warm-up: the window starts as the zero history the model was trained with (motor at rest); the
first `context - 1` estimates are marked `valid=False`. A sample with NaN/inf or out-of-range values
is rejected (not entered into the window) and the last good estimate is returned with valid=False.
Backends: `onnx` (onnxruntime; fastest for one window, see `bldc bench icl`), `numpy` (a
hand-written forward pass of the same model, no extra dependency) and `torch`; `auto` picks onnx
when onnxruntime is installed, else numpy.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from bldc_core.estimator import Estimate, Sample
from bldc_core.units import RAD_S_PER_RPM, TS_ESTIMATOR_S

from .features import output_rpm, window_features

CHECKPOINTS = {"low": "icl_low.pt", "high": "icl_high.pt"}
I_LIMIT_A = 50.0  # beyond any current this drive can produce: a corrupt sample
V_LIMIT_V = 100.0


def default_checkpoint(kind: str = "low") -> Path:
    """The shipped checkpoint: inside the package (pip/venv) or the ament share dir (colcon)."""
    here = Path(__file__).parent / "checkpoints" / CHECKPOINTS[kind]
    if here.exists():
        return here
    try:
        from ament_index_python.packages import get_package_share_directory

        share = Path(get_package_share_directory("icl_estimator_node")) / "checkpoints" / CHECKPOINTS[kind]
        if share.exists():
            return share
    except Exception:  # noqa: BLE001 - ament index absent or package not found: fall through to the error
        pass
    raise FileNotFoundError(f"shipped checkpoint {CHECKPOINTS[kind]!r} not found next to {here.parent}")


class NumpyForward:
    """The SpeedTransformer forward pass for windows (..., context, n_in) in numpy float64."""

    def __init__(self, state_dict, cfg):
        from scipy.special import erf

        self._erf = erf
        w = {k: v.detach().cpu().numpy().astype(np.float64) for k, v in state_dict.items()}
        self.cfg = cfg
        self.emb_w, self.emb_b, self.pos = w["embed.weight"].T, w["embed.bias"], w["pos"]
        self.blocks = [tuple(w[f"blocks.{i}.{n}"] for n in ("ln1.weight", "attn.qkv.weight", "attn.proj.weight",
                                                              "ln2.weight", "mlp.0.weight", "mlp.2.weight"))
                       for i in range(cfg.n_layer)]
        self.blocks = [(a, b.T, c.T, d, e.T, f.T) for a, b, c, d, e, f in self.blocks]
        self.lnf, self.head_w, self.head_b = w["ln_f.weight"], w["head.weight"].T, w["head.bias"]
        t = cfg.context
        self.mask = np.triu(np.full((t, t), -np.inf), 1)

    @staticmethod
    def _ln(x, g):
        mu = x.mean(-1, keepdims=True)
        xc = x - mu
        return xc / np.sqrt((xc * xc).mean(-1, keepdims=True) + 1e-5) * g

    def __call__(self, x):
        t = x.shape[-2]
        nh, d = self.cfg.n_head, self.cfg.d_model
        hd = d // nh
        h = x @ self.emb_w + self.emb_b + self.pos[-t:]
        lead = h.shape[:-2]
        mask = self.mask[-t:, -t:]
        scale = 1.0 / math.sqrt(hd)
        for ln1, wqkv, wproj, ln2, w1, w2 in self.blocks:
            qkv = self._ln(h, ln1) @ wqkv
            qkv = qkv.reshape(lead + (t, 3, nh, hd))
            q = np.moveaxis(qkv[..., 0, :, :], -2, -3)
            k = np.moveaxis(qkv[..., 1, :, :], -2, -3)
            v = np.moveaxis(qkv[..., 2, :, :], -2, -3)
            s = q @ np.swapaxes(k, -1, -2) * scale + mask
            s = np.exp(s - s.max(-1, keepdims=True))
            y = (s / s.sum(-1, keepdims=True)) @ v
            h = h + np.moveaxis(y, -3, -2).reshape(lead + (t, d)) @ wproj
            z = self._ln(h, ln2) @ w1
            h = h + (0.5 * z * (1.0 + self._erf(z * 0.7071067811865476))) @ w2
        out = self._ln(h[..., -1, :], self.lnf) @ self.head_w + self.head_b
        return out + x[..., -1, -1:] if self.cfg.residual_feedback else out


class IclEstimator:
    """Streaming estimator. The published estimate passes a first-order low-pass of time constant
    `output_tau_s` (stored in the checkpoint, tuned on the validation recording by `bldc icl
    tune-filter`; 0 = raw); the model's fed-back 5th input is always the unfiltered estimate, as in
    training. A checkpoint with a `phase_lock` (the high-speed one, `bldc icl tune-lock`) passes the model
    output through it (`icl.phaselock`); `phase_lock=False` gives the model's output alone."""

    def __init__(self, checkpoint=None, backend: str = "auto", name: str | None = None,
                 output_tau_s: float | None = None, phase_lock: bool = True):
        from .phaselock import lock_of
        from .train import load_checkpoint

        path = Path(checkpoint) if checkpoint else default_checkpoint("low")
        self.model, self.norm, self.meta = load_checkpoint(path)
        self.lock = lock_of(self.meta, self.norm) if phase_lock else None
        self.output_tau_s = float(self.meta.get("output_tau_s", 0.0) if output_tau_s is None else output_tau_s)
        if self.output_tau_s < 0:
            raise ValueError(f"output_tau_s must be >= 0 s, got {self.output_tau_s}")
        self._alpha = TS_ESTIMATOR_S / (TS_ESTIMATOR_S + self.output_tau_s)
        self.checkpoint = path
        self.name = name or ("icl_high" if self.meta["train_config"].get("high_speed") else "icl")
        self.context = self.model.cfg.context
        if backend == "auto":
            try:
                import onnxruntime  # noqa: F401 - fastest for one window (bldc bench icl)
                backend = "onnx"
            except ImportError:
                backend = "numpy"
        self.backend = backend
        if self.backend == "numpy":
            self._fwd = NumpyForward(self.model.state_dict(), self.model.cfg)
        elif self.backend == "torch":
            import torch

            def fwd(x):
                with torch.inference_mode():
                    return self.model(torch.from_numpy(x[None].astype(np.float32))).numpy()[0]
            self._fwd = fwd
        elif self.backend == "onnx":
            self._fwd = _onnx_forward(path, self.model)
        else:
            raise ValueError(f"unknown backend {backend!r}; choose auto, numpy, torch or onnx")
        self._fwd(np.zeros((self.context, self.model.cfg.n_in), np.float32))  # first call allocates: not on a live sample
        self.reset()

    def reset(self) -> None:
        c = self.context
        self._sig = np.zeros((4, c))  # ia, ib, va, vb of the last c steps
        self._fb = np.zeros(c)        # estimate of the step before each of them (rpm)
        self._n = 0
        self._last_rpm = 0.0  # unfiltered estimate (fed back)
        self._t_prev = None   # stamp of the last sample entered into the window
        self._out_rpm = 0.0   # published, low-passed
        self.rejected = 0

    def step(self, s: Sample) -> Estimate:
        vals = (s.ia, s.ib, s.va, s.vb)
        if not s.is_finite() or abs(s.ia) > I_LIMIT_A or abs(s.ib) > I_LIMIT_A or abs(s.va) > V_LIMIT_V \
                or abs(s.vb) > V_LIMIT_V:
            self.rejected += 1
            return Estimate(s.t_s if math.isfinite(s.t_s) else float("nan"), self._out_rpm * RAD_S_PER_RPM,
                            name=self.name, valid=False)
        self._sig[:, :-1] = self._sig[:, 1:]
        self._sig[:, -1] = vals
        self._fb[:-1] = self._fb[1:]
        self._fb[-1] = self._last_rpm
        x = window_features(self._sig[0], self._sig[1], self._sig[2], self._sig[3], self._fb, self.norm)
        y = float(output_rpm(np.asarray(self._fwd(x)).ravel()[0], self.norm))
        if self.lock is not None and math.isfinite(y):
            sg = self._sig
            # the advance is measured over one sample period only: after a gap (rejected or missing
            # samples) the previous phasor is not 10 ms old and the lock falls back to the model
            dt = s.t_s - self._t_prev if self._t_prev is not None else float("nan")
            v_prev = complex(sg[2, -2], sg[3, -2]) if abs(dt - self.lock.ts_s) < 0.25 * self.lock.ts_s else 0j
            y = self.lock.step(y, self._last_rpm, complex(sg[2, -1], sg[3, -1]), v_prev, complex(sg[0, -1], sg[1, -1]))
        self._t_prev = s.t_s
        if not math.isfinite(y):  # cannot happen with finite inputs; never let a NaN out regardless
            self.rejected += 1
            return Estimate(s.t_s, self._out_rpm * RAD_S_PER_RPM, name=self.name, valid=False)
        self._last_rpm = y
        self._out_rpm += self._alpha * (y - self._out_rpm)
        self._n += 1
        return Estimate(s.t_s, self._out_rpm * RAD_S_PER_RPM, name=self.name, valid=self._n >= self.context)


def onnx_path_for(checkpoint) -> Path:
    """The ONNX twin of a checkpoint, named by the checkpoint's hash so a stale export is never used:
    beside the checkpoint (shipped ones come with theirs) or else in ~/.cache/bldc-icl."""
    import hashlib

    path = Path(checkpoint)
    digest = hashlib.sha256(path.read_bytes()).hexdigest()[:12]
    name = f"{path.stem}-{digest}.onnx"
    beside = path.with_name(name)
    if beside.exists() or os.access(path.parent, os.W_OK):
        return beside
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "bldc-icl" / name


def _onnx_forward(path, model):
    import onnxruntime as ort

    onnx_path = onnx_path_for(path)
    if not onnx_path.exists():
        onnx_path.parent.mkdir(parents=True, exist_ok=True)
        err = export_onnx(path, onnx_path)
        if err > 1e-5:
            raise RuntimeError(f"ONNX export of {path} differs from torch by {err:.2e} (> 1e-5)")
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    sess = ort.InferenceSession(str(onnx_path), opts, providers=["CPUExecutionProvider"])
    run = sess.run

    def fwd(x):
        return run(None, {"x": x[None]})[0][0]
    return fwd


def export_onnx(checkpoint, out) -> float:
    """Export and return the max |onnx - torch| over random windows (checked against 1e-5)."""
    import onnxruntime as ort
    import torch

    from .train import load_checkpoint

    model, _, _ = load_checkpoint(checkpoint)
    c, n_in = model.cfg.context, model.cfg.n_in
    x = torch.randn(64, c, n_in)
    for blk in model.blocks:
        blk.attn.fused = False  # explicit attention: a third fewer ONNX nodes, same numbers
    # static shape (one window): ORT folds the shape arithmetic away, ~40 % faster per call
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # tracer notes on the constant scale / mask slices: intended
        torch.onnx.export(model, (x[:1],), str(out), input_names=["x"], output_names=["y"], opset_version=17,
                          dynamo=False)
    sess = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    with torch.inference_mode():
        ref = model(x).numpy()
    got = np.concatenate([sess.run(None, {"x": x[i:i + 1].numpy()})[0] for i in range(len(x))])
    return float(np.max(np.abs(got - ref)))


def make_low_speed(**options):
    return IclEstimator(options.pop("checkpoint", None) or default_checkpoint("low"), **options)


def make_high_speed(**options):
    return IclEstimator(options.pop("checkpoint", None) or default_checkpoint("high"), name="icl_high", **options)
