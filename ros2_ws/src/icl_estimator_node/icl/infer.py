"""Causal inference over whole trajectories, batched over motors: each estimate is fed back as the
next step's 5th input, exactly as the streaming estimator does one step at a time (including the
high-speed model's phase lock, when given)."""

from __future__ import annotations

import numpy as np
import torch

from .features import Normalisation, output_rpm, window_features


def pad_history(x: np.ndarray, context: int) -> np.ndarray:
    """Prepend context-1 zero samples (motor at rest, drive idle) along the time axis."""
    pad = np.zeros(x.shape[:-1] + (context - 1,), x.dtype)
    return np.concatenate([pad, x], axis=-1)


@torch.inference_mode()
def rollout(model, ia, ib, va, vb, norm: Normalisation, batch: int = 4096, lock=None) -> np.ndarray:
    """ia..vb: (n, T) at 100 Hz -> closed-loop estimates (n, T) in rpm. `lock`: a `PhaseLock` or None."""
    model.eval()
    c = model.cfg.context
    sig = [pad_history(np.atleast_2d(np.asarray(s, np.float64)), c) for s in (ia, ib, va, vb)]
    n, t_pad = sig[0].shape
    t = t_pad - (c - 1)
    est = np.zeros((n, t + c), np.float64)  # est[:, j + c] = estimate at step j; earlier = 0
    for k in range(t):
        fb = est[:, k:k + c]  # estimates of steps k-c .. k-1 (token j gets the estimate of j-1)
        x = window_features(*(s[:, k:k + c] for s in sig), fb, norm)
        outs = [model(torch.from_numpy(x[i:i + batch])).numpy()[:, 0] for i in range(0, n, batch)]
        w = output_rpm(np.concatenate(outs), norm)
        if lock is not None:
            j = k + c - 1  # this step in the padded signals
            w = lock.apply(w, est[:, k + c - 1], sig[2][:, j] + 1j * sig[3][:, j],
                           sig[2][:, j - 1] + 1j * sig[3][:, j - 1], sig[0][:, j] + 1j * sig[1][:, j])
        est[:, k + c] = w
    return est[:, c:]
