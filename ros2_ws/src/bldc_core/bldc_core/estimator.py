"""One streaming interface for every estimator, so nodes, `bldc eval`, replay and diagnosis drive
the transformer and the EKF the same way: `reset()`, then `step(sample) -> Estimate` at 100 Hz."""

from __future__ import annotations

import importlib
import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass
class Sample:
    """One drive sample in SI: stationary-frame voltages (V) and currents (A) at time t_s."""

    t_s: float
    va: float
    vb: float
    ia: float
    ib: float

    def is_finite(self) -> bool:
        return all(math.isfinite(x) for x in (self.t_s, self.va, self.vb, self.ia, self.ib))


@dataclass
class Estimate:
    t_s: float
    omega_rad_s: float
    variance: float = float("nan")  # (rad/s)^2; NaN when the estimator has none
    name: str = ""
    valid: bool = True  # False while warming up or after rejected input (omega_rad_s then holds the last good value)


class Estimator(Protocol):
    name: str

    def reset(self) -> None: ...

    def step(self, sample: Sample) -> Estimate: ...


class Decimator:
    """Phase-locked decimation of a sample stream by its time stamps: passes the first sample, then
    the first sample at or after each further `period_s` (every 10th of a clean 1 kHz stream, like
    the lab's 100 Hz recordings). A stream that jumps back in time or far ahead re-locks."""

    def __init__(self, period_s: float = 0.01, tol_s: float = 0.0005):
        self.period_s, self.tol_s = float(period_s), float(tol_s)
        self.reset()

    def reset(self) -> None:
        self._anchor = None  # slot k is at anchor + k * period: no float error piles up over hours
        self._k = 0

    def _lock(self, t_s: float) -> bool:
        self._anchor, self._k = t_s, 1
        return True

    def accept(self, t_s: float) -> bool:
        if self._anchor is None:
            return self._lock(t_s)
        nxt = self._anchor + self._k * self.period_s
        if t_s < nxt - self.period_s or t_s > nxt + 10 * self.period_s:  # jumped: re-lock
            return self._lock(t_s)
        if t_s >= nxt - self.tol_s:
            self._k += 1
            if t_s >= self._anchor + self._k * self.period_s - self.tol_s:  # late sample: skip missed slots
                return self._lock(t_s)
            return True
        return False


#: name -> "module:factory"; the factory takes keyword options and returns an Estimator.
ESTIMATORS = {
    "icl": "icl.stream:make_low_speed",
    "icl_high": "icl.stream:make_high_speed",
    "ekf": "ekf.filter:make_default",
}


def make_estimator(name: str, **options) -> Estimator:
    if name not in ESTIMATORS:
        raise ValueError(f"unknown estimator {name!r}; choose from {', '.join(ESTIMATORS)}")
    mod, fn = ESTIMATORS[name].split(":")
    try:
        module = importlib.import_module(mod)
    except ModuleNotFoundError as exc:
        raise ValueError(f"estimator {name!r} needs package {mod.split('.')[0]!r}, which is not installed") from exc
    return getattr(module, fn)(**options)


def run_estimator(est: Estimator, rec) -> np.ndarray:
    """Run causally over a 100 Hz recording; returns the estimate in rpm at each sample."""
    from .units import RPM_PER_RAD_S

    est.reset()
    t, va, vb, ia, ib = (np.asarray(rec[c], float) for c in ("t", "va", "vb", "ia", "ib"))
    out = np.empty(len(t))
    for k in range(len(t)):
        out[k] = est.step(Sample(t[k], va[k], vb[k], ia[k], ib[k])).omega_rad_s * RPM_PER_RAD_S
    return out
