"""Normalisation of the estimator's inputs: the one place training, streaming and ONNX share.

Each token j of a window holds (i_alpha, i_beta, v_alpha, v_beta) at step j and the estimate of step
j-1 (the paper's fed-back 5th input). The window's stationary-frame vectors are rotated so that the
last voltage phasor lies on the alpha axis: speed does not depend on where the rotor happens to be,
so removing the absolute angle spares the small model from learning that invariance. Magnitudes are
scaled by fixed constants (no per-file statistics, so nothing leaks from the data it is run on).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np


@dataclass
class Normalisation:
    v_scale_v: float = 5.0
    i_scale_a: float = 0.5
    omega_scale_rpm: float = 400.0
    rotate: bool = True
    # > 0: also turn each token back by the electrical angle the fed-back estimates predict since it
    # (pole pairs of the motor). Above the alias limit (~430 rpm at 100 Hz, p = 7) the sampled phasors
    # turn by more than pi per step; in the predicted frame only the *error* of the estimate remains
    # as rotation, which stays unambiguous while that error is below the alias limit.
    demodulate_pole_pairs: int = 0
    ts_s: float = 0.01

    def to_dict(self) -> dict:
        return asdict(self)


def window_features(ia, ib, va, vb, fb_rpm, norm: Normalisation) -> np.ndarray:
    """Arrays (..., context) -> features (..., context, 5), float32."""
    i = (np.asarray(ia) + 1j * np.asarray(ib)) / norm.i_scale_a
    v = (np.asarray(va) + 1j * np.asarray(vb)) / norm.v_scale_v
    fb_arr = np.asarray(fb_rpm, dtype=np.float64)
    if norm.demodulate_pole_pairs:
        # token j+1 carries the estimate of step j: the advance from token j to j+1 is p * w_j * Ts
        adv = norm.demodulate_pole_pairs * fb_arr[..., 1:] * (2 * np.pi / 60) * norm.ts_s
        phi = np.concatenate([np.cumsum(adv[..., ::-1], axis=-1)[..., ::-1], np.zeros(adv.shape[:-1] + (1,))], axis=-1)
        turn = np.exp(1j * phi)  # predicted angle still to go from token j to the last token
        i = i * turn
        v = v * turn
    if norm.rotate:
        last = v[..., -1:]
        mag = np.abs(last)
        rot = np.where(mag > 1e-9, np.conj(last) / np.maximum(mag, 1e-12), 1.0)
        i = i * rot
        v = v * rot
    fb = fb_arr / norm.omega_scale_rpm
    return np.stack([i.real, i.imag, v.real, v.imag, fb], axis=-1).astype(np.float32)


def target(omega_rpm, norm: Normalisation):
    return np.asarray(omega_rpm, np.float32) / norm.omega_scale_rpm


def output_rpm(y, norm: Normalisation):
    return y * norm.omega_scale_rpm
