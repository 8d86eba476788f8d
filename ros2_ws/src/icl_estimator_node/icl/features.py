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

    def to_dict(self) -> dict:
        return asdict(self)


def window_features(ia, ib, va, vb, fb_rpm, norm: Normalisation) -> np.ndarray:
    """Arrays (..., context) -> features (..., context, 5), float32."""
    i = (np.asarray(ia) + 1j * np.asarray(ib)) / norm.i_scale_a
    v = (np.asarray(va) + 1j * np.asarray(vb)) / norm.v_scale_v
    if norm.rotate:
        last = v[..., -1:]
        mag = np.abs(last)
        rot = np.where(mag > 1e-9, np.conj(last) / np.maximum(mag, 1e-12), 1.0)
        i = i * rot
        v = v * rot
    fb = np.asarray(fb_rpm) / norm.omega_scale_rpm
    return np.stack([i.real, i.imag, v.real, v.imag, fb], axis=-1).astype(np.float32)


def target(omega_rpm, norm: Normalisation):
    return np.asarray(omega_rpm, np.float32) / norm.omega_scale_rpm


def output_rpm(y, norm: Normalisation):
    return y * norm.omega_scale_rpm
