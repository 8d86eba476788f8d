"""Board sample counter -> host time (no rclpy): offset and drift from one-way arrival times.

The board stamps every datalog packet with its HF-task counter (MCSDK GLOBAL_TIMESTAMP, 10 kHz here);
the host only sees when the packet *arrived*. arrival = sample instant + delay, delay >= d_min (the
fixed part: buffering until the packet is full, UART time, driver latency) plus a random,
non-negative part (scheduling, the machine's stalls). So the least-delayed packets trace a line

    arrival_min(tick) = t0 + tick * P * (1 + drift)

`ClockSync` keeps, per block of `block_s`, the packet with the smallest (arrival - tick * P) and puts
a line *below* those minima over the last `window_s`: among the edges of their lower convex hull
(slopes clamped to +-max_drift_ppm) the one with the smallest total gap to all minima. A block whose
packets were all late (a stalled host, a starved emulator) lies above the line and cannot pull it.
Ticks are mapped with that line. Stamps therefore estimate
*sample instant + d_min*; d_min itself is unobservable one way (it is ~ the packet fill time plus
transfer, documented in docs/uart_protocol.md).

`Stamper` turns the mapping into stamps that are strictly increasing: a change of the estimate is
slewed in at most `slew` (fraction of the sample period) per sample instead of stepping, so a
correction never makes time run backwards.

Error bound (steady state, documented): |stamp - (sample instant + d_min)| <= |lag| + envelope_spread,
where lag = stamp - current estimate (0 once a correction is slewed in) and envelope_spread = largest
residual of the block minima around the fit (`bound_ns()`); the bench measures the real error.
"""

from __future__ import annotations

from collections import deque

import numpy as np


class ClockSync:
    def __init__(self, tick_hz: float, block_s: float = 1.0, window_s: float = 60.0, min_span_s: float = 5.0,
                 max_drift_ppm: float = 1000.0):
        if not tick_hz > 0:
            raise ValueError(f"tick rate must be > 0 Hz, got {tick_hz}")
        self.p0 = 1e9 / tick_hz  # ns per tick
        self.block_ticks = int(round(block_s * tick_hz))
        self.window_blocks = max(3, int(round(window_s / block_s)))
        self.min_span_ticks = min_span_s * tick_hz
        self.max_drift = max_drift_ppm * 1e-6 * self.p0  # a crystal is within +-50 ppm, an RC oscillator ~1 %
        self.reset()

    def reset(self):
        self.base_tick = None
        self.base_ns = 0
        self.blocks: deque = deque(maxlen=self.window_blocks)
        self._cur = None  # [block start tick, min offset, tick at min]
        self.a = 0.0      # offset (ns, relative to base)
        self.b = 0.0      # drift: extra ns per tick
        self.spread_ns = 0.0
        self.updates = 0

    @property
    def ready(self) -> bool:
        return self.base_tick is not None

    @property
    def drift_ppm(self) -> float:
        return self.b / self.p0 * 1e6

    def update(self, tick: int, arrival_ns: int):
        """One packet: the tick of its newest sample and when it arrived (host ns)."""
        if self.base_tick is None:
            self.base_tick, self.base_ns = int(tick), int(arrival_ns)
        x = tick - self.base_tick
        off = float(arrival_ns - self.base_ns) - x * self.p0
        cur = self._cur
        if cur is None:
            self._cur = cur = [x, off, x]
            if not self.blocks:
                self.a = off
        elif off < cur[1]:
            cur[1], cur[2] = off, x
        if not self.blocks:  # first block: best offset so far, no drift yet
            self.a = min(self.a, off)
        if x - cur[0] >= self.block_ticks:
            self.blocks.append((cur[2], cur[1]))
            self._cur = None
            self._fit()
        self.updates += 1

    def _fit(self):
        xs = np.array([p[0] for p in self.blocks], dtype=np.float64)
        ys = np.array([p[1] for p in self.blocks], dtype=np.float64)
        if xs.size < 3 or xs[-1] - xs[0] < self.min_span_ticks:  # too short for a drift: offset only
            slopes = np.array([self.b])
        else:  # candidate slopes: the edges of the lower convex hull of the block minima (+ no drift)
            hull = _lower_hull(xs, ys)
            slopes = np.clip(np.diff(ys[hull]) / np.diff(xs[hull]), -self.max_drift, self.max_drift)
            slopes = np.concatenate([slopes, [0.0]])
        # a line below every block minimum, as close to all of them as possible (minimum total gap):
        # blocks delayed as a whole sit above it and cannot pull it up
        a = np.min(ys[None, :] - slopes[:, None] * xs[None, :], axis=1)
        gap = ys.sum() - xs.size * a - slopes * xs.sum()
        k = int(np.argmin(gap))
        self.a, self.b = float(a[k]), float(slopes[k])
        res = ys - (self.a + self.b * xs)
        self.spread_ns = float(res[res <= 1e6].max())  # jitter of the on-time minima (late blocks excluded)

    def map_ns(self, ticks) -> np.ndarray:
        """Host time (float ns) of board ticks."""
        x = np.asarray(ticks, dtype=np.float64) - self.base_tick
        return self.base_ns + self.a + x * (self.p0 + self.b)

    def bound_ns(self) -> float:
        return self.spread_ns


class Stamper:
    """Strictly increasing integer-ns stamps from a ClockSync mapping, corrections slewed in."""

    def __init__(self, sync: ClockSync, slew: float = 0.05):
        if not 0 < slew < 0.5:
            raise ValueError(f"slew must be in (0, 0.5), got {slew}")
        self.sync, self.slew = sync, slew
        self.last_tick = None
        self.last_ns = None
        self.lag_ns = 0.0  # last stamp minus the current estimate
        self.steps = 0

    def rebase(self):
        """After a board reset: ticks restart, stamps must still go forward."""
        self.last_tick = None

    def stamps(self, ticks: np.ndarray) -> np.ndarray:
        s = self.sync
        target = s.map_ns(ticks)
        if self.last_tick is None:
            out = np.rint(target).astype(np.int64)
            if self.last_ns is not None and out[0] <= self.last_ns:
                out += self.last_ns + int(s.p0) - int(out[0])
                self.steps += 1
        else:
            period = s.p0 + s.b
            dt = (ticks - self.last_tick).astype(np.float64)
            pred = self.last_ns + dt * period
            err = target[-1] - pred[-1]
            allowed = self.slew * dt[-1] * s.p0
            corr = min(max(err, -allowed), allowed)
            out = np.rint(pred + corr * dt / dt[-1]).astype(np.int64)
        self.last_tick, self.last_ns = int(ticks[-1]), int(out[-1])
        self.lag_ns = float(out[-1] - target[-1])
        return out


def _lower_hull(xs, ys) -> list[int]:
    """Indices of the lower convex hull of points sorted by x (monotone chain)."""
    h: list[int] = []
    for i in range(xs.size):
        while len(h) >= 2 and ((xs[h[-1]] - xs[h[-2]]) * (ys[i] - ys[h[-2]])
                               - (ys[h[-1]] - ys[h[-2]]) * (xs[i] - xs[h[-2]])) <= 0:
            h.pop()
        h.append(i)
    return h
