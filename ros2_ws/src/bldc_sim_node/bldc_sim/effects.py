"""Unmodelled effects, each off by default, each with physical units, each a small term.

Sim-to-real diagnosis switches these one at a time, so every effect must do only what its name
says. A field may be a float or an array (one value per motor of the batch).
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import numpy as np


@dataclass
class Effects:
    # inverter dead-time: per-phase voltage error -dead_time_v * sign(i_phase), smoothed over a current band
    dead_time_v: float = 0.0
    dead_time_band_a: float = 0.02
    # friction on the shaft
    coulomb_nm: float = 0.0
    coulomb_band_rad_s: float = 0.5
    viscous_nms: float = 0.0
    # position-periodic cogging torque, cogging_periods per mechanical revolution
    cogging_nm: float = 0.0
    cogging_periods: float = 42.0
    cogging_phase_rad: float = 0.0
    # current sensor errors (what the drive measures, controls on and logs)
    current_offset_alpha_a: float = 0.0
    current_offset_beta_a: float = 0.0
    current_gain_alpha: float = 1.0
    current_gain_beta: float = 1.0
    # delay between voltage command and its application (computation + PWM), in seconds
    input_delay_s: float = 0.0
    # encoder mounting error: the drive's angle = true angle + offset
    angle_offset_rad: float = 0.0
    # true plant vs the nominal data the rest of the chain assumes
    rs_scale: float = 1.0
    ls_scale: float = 1.0
    psi_scale: float = 1.0
    j_scale: float = 1.0
    # sensor noise on the logged signals (std), and encoder speed resolution
    current_noise_a: float = 0.0
    voltage_noise_v: float = 0.0
    encoder_quant_rpm: float = 3.0
    # resolution of the logged dq voltage command (the drive's fixed-point Vqd; the lab board's is ~0.117 V)
    voltage_quant_v: float = 0.0
    # drive trips: PWM off (phases open, current zero, controllers reset) at a Poisson rate, the motor
    # coasts for about trip_duration_s, the drive's speed reading freezes, then control resumes
    trip_rate_hz: float = 0.0
    trip_duration_s: float = 0.15

    def broadcast(self, n: int) -> "Effects":
        return replace(self, **{f.name: np.broadcast_to(np.asarray(getattr(self, f.name), float), (n,)).copy()
                                for f in fields(self)})

    def active(self) -> list[str]:
        """Names of the effect groups that differ from 'off'."""
        d = Effects()
        out = []
        for name, members in EFFECT_GROUPS.items():
            if any(np.any(np.asarray(getattr(self, m)) != getattr(d, m)) for m in members):
                out.append(name)
        return out


#: The effect library: name -> the fields that switch it on (the diagnosis candidates).
EFFECT_GROUPS = {
    "parameter_mismatch": ("rs_scale", "ls_scale", "psi_scale", "j_scale"),
    "dead_time": ("dead_time_v",),
    "coulomb_friction": ("coulomb_nm",),
    "viscous_friction": ("viscous_nms",),
    "cogging": ("cogging_nm",),
    "current_offset": ("current_offset_alpha_a", "current_offset_beta_a"),
    "current_gain": ("current_gain_alpha", "current_gain_beta"),
    "input_delay": ("input_delay_s",),
    "angle_offset": ("angle_offset_rad",),
    "sensor_noise": ("current_noise_a", "voltage_noise_v"),
    "voltage_quantisation": ("voltage_quant_v",),
    "drive_trip": ("trip_rate_hz",),
}
EFFECT_NAMES = tuple(EFFECT_GROUPS)


def effects_from_mapping(mapping: dict, base: Effects | None = None) -> Effects:
    base = base or Effects()
    known = [f.name for f in fields(Effects)]
    for k, v in mapping.items():
        if k not in known:
            raise ValueError(f"unknown effect parameter {k!r}; known: {', '.join(known)}")
        if not np.all(np.isfinite(np.asarray(v, float))):
            raise ValueError(f"effect parameter {k!r} must be finite, got {v!r}")
    e = replace(base, **mapping)
    for name in ("dead_time_band_a", "coulomb_band_rad_s", "rs_scale", "ls_scale", "psi_scale", "j_scale"):
        if np.any(np.asarray(getattr(e, name)) <= 0):
            raise ValueError(f"effect parameter {name!r} must be > 0, got {getattr(e, name)!r}")
    for name in ("input_delay_s", "current_noise_a", "voltage_noise_v", "encoder_quant_rpm", "dead_time_v",
                 "voltage_quant_v", "trip_rate_hz", "trip_duration_s"):
        if np.any(np.asarray(getattr(e, name)) < 0):
            raise ValueError(f"effect parameter {name!r} must be >= 0, got {getattr(e, name)!r}")
    return e
