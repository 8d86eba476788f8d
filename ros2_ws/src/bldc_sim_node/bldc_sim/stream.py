"""Streaming the simulator one 1 ms sample at a time, and pacing a stream by the wall clock (no rclpy).

`SimStream` is the simulated drive behind the sim node: a ClosedLoop with n = 1, a reference
(a built-in profile or an external speed reference) and the offline logs' resolution and noise
(simulate._finish_logs) applied per sample, so the stream equals `simulate(..., log_1khz=True)` for
the same profile and seed when no noise is switched on.
`CatchUpPacer` says how many samples are due by the wall clock: a publisher that sends all of them
after a stall delivers every sample (rcl timers skip missed periods; see docs/interfaces.md).
"""

from __future__ import annotations

import math
import time

import numpy as np

from bldc_core.params import SimParams
from bldc_core.units import RAD_S_PER_RPM

from .effects import Effects
from .profiles import make_profile
from .simulate import ClosedLoop, _finish_logs

#: Values of the `profile` option: the built-in references, or "none" (only the speed_ref topic).
STREAM_PROFILES = ("fixed", "random_steps", "training", "file", "none")
ON_END = ("loop", "stop", "hold")
_COLS = ("va", "vb", "ia", "ib", "theta_e", "omega")  # observe() columns in SAMPLE_FIELDS order


class SimStream:
    """One simulated motor + drive; `next()` returns (t_s, va, vb, ia, ib, theta_e, omega_rad_s) or
    None once the profile has ended with on_end='stop'. t_s is simulated time from 0."""

    def __init__(self, params: SimParams | None = None, effects: Effects | None = None, seed: int = 0,
                 profile: str = "fixed", duration_s: float = 0.0, on_end: str = "loop",
                 high_speed: bool = False, ref_file: str | None = None):
        if profile not in STREAM_PROFILES:
            raise ValueError(f"unknown profile {profile!r}; choose one of {', '.join(STREAM_PROFILES)}")
        if on_end not in ON_END:
            raise ValueError(f"on_end must be one of {', '.join(ON_END)}, got {on_end!r}")
        if not (math.isfinite(duration_s) and duration_s >= 0):
            raise ValueError(f"duration_s must be >= 0 s (0 = the profile's own length), got {duration_s}")
        self.params = params or SimParams()
        self.plant = ClosedLoop(self.params, effects, n=1, seed=seed)
        self.fx = self.plant.effects
        self.rng = np.random.default_rng(seed)
        self.profile, self.duration_s, self.on_end = profile, duration_s, on_end
        self._profile_args = (high_speed, ref_file)
        self.external_ref: float | None = None  # rad/s; once set, it overrides the profile
        self._ref = self._next_lap() if profile != "none" else None
        self._j = 0
        self.k = 0
        self.ts_s = self.plant.ts_speed

    def _next_lap(self) -> np.ndarray:
        """The profile in rad/s; random profiles draw new levels on every lap."""
        hs, f = self._profile_args
        ref = make_profile(self.profile, 1, self.rng, self.duration_s or None, hs, f)[0] * RAD_S_PER_RPM
        if self.duration_s and self.profile in ("fixed", "file"):  # cut or pad (holding the last level)
            k = int(round(self.duration_s / 1e-3))
            ref = np.concatenate([ref[:k], np.full(max(0, k - ref.size), ref[-1])])
        return ref

    @property
    def end_k(self) -> int | None:
        """Sample count after which on_end applies (None: runs until stopped)."""
        if self.profile == "none":
            return int(round(self.duration_s / self.ts_s)) if self.duration_s else None
        return None if self.on_end == "loop" else self._ref.size

    def reference(self) -> float:
        if self.external_ref is not None:
            return self.external_ref
        if self._ref is None:
            return 0.0
        if self._j >= self._ref.size:
            if self.on_end == "loop":
                self._ref, self._j = self._next_lap(), 0
            else:
                return float(self._ref[-1])
        return float(self._ref[self._j])

    def next(self):
        end = self.end_k
        if end is not None and self.k >= end and self.on_end == "stop":
            return None
        ref = self.reference()
        p = self.plant
        o = p.observe(ref)
        log = {c: np.asarray(o[c], float).reshape(1, 1) for c in _COLS}
        _finish_logs(log, self.fx, p.rng)  # the offline logs' resolution and noise, per sample
        va, vb, ia, ib, th, w_rpm = (float(log[c][0, 0]) for c in _COLS)
        out = (self.k * self.ts_s, va, vb, ia, ib, th, w_rpm * RAD_S_PER_RPM)
        p.step(ref)
        self.k += 1
        self._j += 1
        return out


class CatchUpPacer:
    """Counts samples due by a monotonic clock: sample k is due at start + k * period / factor.

    `due()` returns how many to send now; after a stall it returns the whole backlog, unless the lag
    exceeds max_lag_s: then the backlog beyond it is dropped (counted in `skipped`) and the schedule
    restarts from now, so a suspended machine does not replay minutes of data.
    factor <= 0 means "as fast as possible": due() is always 1.
    """

    def __init__(self, period_s: float, factor: float = 1.0, max_lag_s: float = 1.0, clock=time.monotonic):
        if not period_s > 0:
            raise ValueError(f"period must be > 0 s, got {period_s}")
        self.period = period_s / factor if factor > 0 else 0.0
        self.max_lag_s, self.clock = max_lag_s, clock
        self.t0 = None
        self.sent = 0
        self.skipped = 0
        self.max_lag_seen_s = 0.0

    def start(self, now: float | None = None):
        self.t0 = self.clock() if now is None else now

    def due(self) -> int:
        if self.period == 0.0:
            return 1
        if self.t0 is None:
            self.start()
        now = self.clock()
        n = int((now - self.t0) / self.period) + 1 - self.sent
        if n <= 0:
            return 0
        lag = (n - 1) * self.period
        self.max_lag_seen_s = max(self.max_lag_seen_s, lag)
        if self.max_lag_s > 0 and lag > self.max_lag_s:
            keep = max(1, int(self.max_lag_s / self.period))
            self.skipped += n - keep
            self.t0 += (n - keep) * self.period  # the dropped stretch never happened
            n = keep
        return n

    def mark_sent(self, n: int = 1):
        self.sent += n

    def wait_s(self) -> float:
        """Seconds until the next sample is due (0 if one is due now)."""
        if self.period == 0.0 or self.t0 is None:
            return 0.0
        return max(0.0, self.t0 + self.sent * self.period - self.clock())
