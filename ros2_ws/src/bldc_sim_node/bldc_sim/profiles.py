"""Speed reference profiles, sampled at the speed-loop rate (1 kHz), in rpm, shape (n_motors, n_steps)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

TS_REF_S = 1e-3


def _steps(n_steps_1k: int) -> np.ndarray:
    return np.arange(n_steps_1k) * TS_REF_S


def training_profile(n: int, rng: np.random.Generator, duration_s: float = 5.0,
                     r_max_rpm: float = 400.0, r_min_rpm: float = 0.0) -> np.ndarray:
    """The paper's training profile: 0 until 0.5 s, r1 until 2.5 s, r2 until 4.5 s, then 0."""
    t = _steps(int(round(duration_s / TS_REF_S)))
    r1 = rng.uniform(r_min_rpm, r_max_rpm, (n, 1))
    r2 = rng.uniform(r_min_rpm, r_max_rpm, (n, 1))
    s = duration_s / 5.0
    ref = np.where(t < 0.5 * s, 0.0, np.where(t < 2.5 * s, r1, np.where(t < 4.5 * s, r2, 0.0)))
    return np.broadcast_to(ref, (n, t.size)).copy()


def random_steps(n: int, rng: np.random.Generator, duration_s: float = 20.0, lo_rpm: float = 50.0,
                 hi_rpm: float = 400.0, hold_s=(3.0, 5.0), start_zero_s: float = 0.5) -> np.ndarray:
    """Random levels in [lo, hi] held 3-5 s, like the lab's real test runs."""
    t = _steps(int(round(duration_s / TS_REF_S)))
    ref = np.zeros((n, t.size))
    for i in range(n):
        t0 = start_zero_s
        while t0 < duration_s:
            t1 = t0 + rng.uniform(*hold_s)
            ref[i, (t >= t0) & (t < t1)] = rng.uniform(lo_rpm, hi_rpm)
            t0 = t1
    return ref


def fixed_profile(n: int = 1, levels_rpm=(100.0, 200.0, 300.0, 150.0), hold_s: float = 5.0,
                  start_zero_s: float = 0.5) -> np.ndarray:
    """The paper's fixed profile 100/200/300/150 rpm."""
    duration = start_zero_s + hold_s * len(levels_rpm)
    t = _steps(int(round(duration / TS_REF_S)))
    ref = np.zeros(t.size)
    for k, lvl in enumerate(levels_rpm):
        ref[(t >= start_zero_s + k * hold_s) & (t < start_zero_s + (k + 1) * hold_s)] = lvl
    return np.broadcast_to(ref, (n, t.size)).copy()


def from_file(path: str | Path, n: int = 1) -> np.ndarray:
    """A user reference file: CSV with columns t (s) and r (rpm), zero-order hold onto 1 kHz."""
    path = Path(path)
    try:
        rows = np.genfromtxt(path, delimiter=",", names=True)
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path}: cannot read reference file ({exc}); expected CSV columns t,r") from None
    if rows.dtype.names is None or not {"t", "r"} <= set(rows.dtype.names):
        raise ValueError(f"{path}: reference file needs columns 't' (s) and 'r' (rpm); found {rows.dtype.names}")
    t, r = np.atleast_1d(rows["t"]), np.atleast_1d(rows["r"])
    for name, col in (("t", t), ("r", r)):
        bad = np.flatnonzero(~np.isfinite(col))
        if bad.size:
            raise ValueError(f"{path}: column {name!r} row {bad[0] + 2} is NaN or not a number; "
                             f"give a finite value in {'s' if name == 't' else 'rpm'}")
    if np.any(np.diff(t) <= 0):
        raise ValueError(f"{path}: column 't' must increase strictly")
    tk = _steps(int(round(t[-1] / TS_REF_S)) + 1)
    idx = np.clip(np.searchsorted(t, tk, side="right") - 1, 0, len(r) - 1)
    return np.broadcast_to(r[idx], (n, tk.size)).copy()


PROFILES = ("training", "random_steps", "fixed", "file")


def make_profile(kind: str, n: int, rng: np.random.Generator, duration_s: float | None = None,
                 high_speed: bool = False, file: str | None = None) -> np.ndarray:
    if kind == "training":
        return training_profile(n, rng, duration_s or 5.0, r_max_rpm=4000.0 if high_speed else 400.0)
    if kind == "random_steps":
        lo, hi = (250.0, 2500.0) if high_speed else (50.0, 400.0)
        return random_steps(n, rng, duration_s or 20.0, lo, hi)
    if kind == "fixed":
        return fixed_profile(n)
    if kind == "file":
        if not file:
            raise ValueError("profile 'file' needs a reference file (--ref-file FILE.csv with columns t,r)")
        return from_file(file, n)
    raise ValueError(f"unknown profile {kind!r}; choose one of {', '.join(PROFILES)}")
