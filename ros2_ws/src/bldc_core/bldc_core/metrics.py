"""Scoring, the paper's way: error of a speed estimate against the encoder over a window."""

import numpy as np

#: The paper scores the first 2000 samples (20 s at 100 Hz).
PAPER_WINDOW = 2000


def errors(estimate_rpm, truth_rpm, window=PAPER_WINDOW):
    est = np.asarray(estimate_rpm, dtype=float)[:window]
    ref = np.asarray(truth_rpm, dtype=float)[:window]
    n = min(len(est), len(ref))
    return est[:n] - ref[:n]


def score(estimate_rpm, truth_rpm, window=PAPER_WINDOW) -> dict:
    e = errors(estimate_rpm, truth_rpm, window)
    e = e[np.isfinite(e)]
    if e.size == 0:
        return {"rmse_rpm": float("nan"), "mae_rpm": float("nan"), "max_rpm": float("nan"), "n": 0}
    return {"rmse_rpm": float(np.sqrt(np.mean(e ** 2))), "mae_rpm": float(np.mean(np.abs(e))),
            "max_rpm": float(np.max(np.abs(e))), "n": int(e.size)}


def rmse(estimate, truth, window=None):
    e = errors(estimate, truth, window if window is not None else len(np.asarray(truth)))
    return float(np.sqrt(np.nanmean(e ** 2)))
