"""Phase lock for the high-speed estimator: the transformer picks the alias branch, the voltage phasor's
advance over the last 10 ms fixes the speed inside it.

Above the alias limit pi/(p*Ts) (~430 rpm at 100 Hz, p = 7) the sampled phasors turn by more than pi per
step, so the phase gives the speed only modulo one branch, 2*pi/(p*Ts) (~857 rpm). The model alone
tracks the branch but its fine estimate is coarse (median |error| ~65 rpm on held-out simulated motors)
and it now and then jumps a branch (it was trained to leave wrong branches, and in the demodulated frame
a wrong branch looks right). The lock keeps the model's say over *which* branch but bounds how far it
may move the estimate per step (`max_step_rpm`), and takes the value inside the branch from the measured
voltage advance. It tracks speed changes up to (branch/2 + max_step_rpm) per step (~45 000 rpm/s).
While the drive is off (trip: no voltage, no current) nothing is measured and the last estimate is held,
so the branch survives until the drive restarts. Below the alias limit the model's own output is used.
"""

from __future__ import annotations

import cmath
import math
from dataclasses import asdict, dataclass

import numpy as np

from bldc_core.params import MotorParams
from bldc_core.units import RPM_PER_RAD_S, TS_ESTIMATOR_S, alias_limit_rpm


@dataclass
class PhaseLock:
    max_step_rpm: float = 25.0  # chosen on the validation seed by `bldc icl tune-lock`
    v_min_v: float = 1.0        # below: the voltage phase is too noisy to measure an advance
    off_v: float = 0.5          # |v| and |i| below these: the drive is off (trip), hold the estimate
    off_a: float = 0.1
    pole_pairs: int = MotorParams.pole_pairs
    ts_s: float = TS_ESTIMATOR_S

    def __post_init__(self):
        for name in ("max_step_rpm", "v_min_v", "off_v", "off_a", "ts_s"):
            if not (getattr(self, name) >= 0 and math.isfinite(getattr(self, name))):
                raise ValueError(f"phase_lock.{name} must be a finite number >= 0, got {getattr(self, name)!r}")
        if self.pole_pairs < 1:
            raise ValueError(f"phase_lock.pole_pairs must be >= 1, got {self.pole_pairs}")

    @classmethod
    def for_model(cls, norm, **fields) -> "PhaseLock":
        """The lock matching a model's normalisation (pole pairs and sample time of its demodulation)."""
        return cls(pole_pairs=norm.demodulate_pole_pairs or MotorParams.pole_pairs, ts_s=norm.ts_s, **fields)

    @property
    def rpm_per_rad(self) -> float:  # mechanical rpm per radian of electrical advance in one sample
        return RPM_PER_RAD_S / (self.pole_pairs * self.ts_s)

    @property
    def alias_limit_rpm(self) -> float:
        return alias_limit_rpm(self.pole_pairs, self.ts_s)

    def to_dict(self) -> dict:
        return asdict(self)

    def apply(self, model_rpm, prev_rpm, v_now, v_prev, i_now):
        """Vectorised (training-time rollouts): arrays of estimates (rpm) and complex alpha-beta phasors."""
        k = self.rpm_per_rad
        anchor = prev_rpm + np.clip(model_rpm - prev_rpm, -self.max_step_rpm, self.max_step_rpm)
        dphi = np.angle(v_now * np.conj(v_prev))
        locked = (dphi + 2 * np.pi * np.round((anchor / k - dphi) / (2 * np.pi))) * k
        measured = (np.abs(v_now) > self.v_min_v) & (np.abs(v_prev) > self.v_min_v)
        out = np.where(np.abs(prev_rpm) > self.alias_limit_rpm, np.where(measured, locked, anchor), model_rpm)
        off = (np.abs(v_now) < self.off_v) & (np.abs(i_now) < self.off_a)
        return np.where(off, prev_rpm, out)

    def step(self, model_rpm: float, prev_rpm: float, v_now: complex, v_prev: complex, i_now: complex) -> float:
        """The same for one sample with plain floats (the streaming estimator's hot path)."""
        if abs(v_now) < self.off_v and abs(i_now) < self.off_a:
            return prev_rpm
        if abs(prev_rpm) <= self.alias_limit_rpm:
            return model_rpm
        anchor = prev_rpm + min(max(model_rpm - prev_rpm, -self.max_step_rpm), self.max_step_rpm)
        if abs(v_now) <= self.v_min_v or abs(v_prev) <= self.v_min_v:
            return anchor
        k = self.rpm_per_rad
        dphi = cmath.phase(v_now * v_prev.conjugate())
        return (dphi + 2 * math.pi * round((anchor / k - dphi) / (2 * math.pi))) * k


def lock_of(meta: dict, norm) -> PhaseLock | None:
    """The phase lock a checkpoint carries (`phase_lock` entry, written by `bldc icl tune-lock`), or None."""
    cfg = meta.get("phase_lock")
    return PhaseLock.for_model(norm, **cfg) if cfg else None
