"""Motor, load and controller parameters: the paper's nominal values and sampling ranges, in one place.

Every field may hold a float or a numpy array (one value per simulated motor), so a batch of
randomised motors is the same dataclass as the nominal motor. CLI flags, ROS parameters and YAML
map onto these fields by name (`section.field`); nothing re-declares the defaults.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field, fields, replace

import numpy as np


@dataclass
class MotorParams:
    """Maxon EC-i 40 (Colombo et al. 2025, Table 1)."""

    rs_ohm: float = 0.355
    ls_h: float = 1.4e-3
    psi_wb: float = 1.76e-2  # permanent-magnet flux linkage (lambda)
    jm_kgm2: float = 4.4e-6
    bm_nms: float = 8.3e-9
    pole_pairs: int = 7

    @property
    def kt_nm_per_a(self):
        """Torque constant of the amplitude-invariant dq model: Te = 1.5 p psi iq."""
        return 1.5 * self.pole_pairs * self.psi_wb


@dataclass
class LoadParams:
    jd_kgm2: float = 8.73e-4  # load disk inertia


@dataclass
class SpeedPIParams:
    """Speed loop of the drive: error in rad/s (mechanical) -> q-current reference in A."""

    kp_a_per_rad_s: float = 0.1
    ki_a_per_rad: float = 0.1
    i_max_a: float = 4.8
    ts_s: float = 1e-3


@dataclass
class CurrentPIParams:
    """dq current loops at the PWM rate, tuned on the nominal motor (the drive never knows the real one)."""

    bandwidth_rad_s: float = 2 * np.pi * 400.0
    rs_design_ohm: float = 0.355
    ls_design_h: float = 1.4e-3
    ts_s: float = 1e-4

    @property
    def kp_v_per_a(self):
        return self.ls_design_h * self.bandwidth_rad_s

    @property
    def ki_v_per_as(self):
        return self.rs_design_ohm * self.bandwidth_rad_s


@dataclass
class DriveParams:
    vdc_v: float = 48.0

    @property
    def v_max_v(self):
        """Largest dq voltage amplitude of space-vector modulation."""
        return self.vdc_v / np.sqrt(3.0)


@dataclass
class SimParams:
    motor: MotorParams = field(default_factory=MotorParams)
    load: LoadParams = field(default_factory=LoadParams)
    speed_pi: SpeedPIParams = field(default_factory=SpeedPIParams)
    current_pi: CurrentPIParams = field(default_factory=CurrentPIParams)
    drive: DriveParams = field(default_factory=DriveParams)

    @property
    def j_total_kgm2(self):
        return self.motor.jm_kgm2 + self.load.jd_kgm2

    def batch_size(self) -> int:
        sizes = {np.size(getattr(sec, f.name)) for sec in _sections(self) for f in fields(sec)}
        sizes.discard(1)
        if len(sizes) > 1:
            raise ValueError(f"parameter arrays have mismatched lengths {sorted(sizes)}")
        return sizes.pop() if sizes else 1

    def broadcast(self, n: int) -> "SimParams":
        """Every field as a float64 array of length n (the simulator's batch axis)."""
        out = {}
        for name, sec in _named_sections(self):
            vals = {f.name: np.broadcast_to(np.asarray(getattr(sec, f.name), dtype=float), (n,)).copy()
                    for f in fields(sec) if f.name != "pole_pairs"}
            out[name] = replace(sec, **vals)
        return SimParams(**out)

    def validate(self) -> "SimParams":
        """Reject physically impossible values with the field name and the fix."""
        for name, sec in _named_sections(self):
            for f in fields(sec):
                v = np.asarray(getattr(sec, f.name), dtype=float)
                if not np.all(np.isfinite(v)):
                    raise ValueError(f"{name}.{f.name} must be finite, got {v}")
                nonneg = f.name in ("bm_nms",)
                if np.any(v < 0) or (not nonneg and np.any(v <= 0)):
                    raise ValueError(
                        f"{name}.{f.name} must be {'>= 0' if nonneg else '> 0'} (SI units), got {v}; "
                        f"nominal is {getattr(type(sec)(), f.name)}")
        return self

    def index(self, k: int) -> "SimParams":
        """The k-th motor of a batch as scalars."""
        out = {}
        for name, sec in _named_sections(self):
            out[name] = replace(sec, **{f.name: (np.asarray(getattr(sec, f.name)).ravel()[k % max(1, np.size(getattr(sec, f.name)))].item()
                                               if f.name != "pole_pairs" else getattr(sec, f.name)) for f in fields(sec)})
        return SimParams(**out)

    def as_flat_dict(self) -> dict:
        return {f"{name}.{f.name}": getattr(sec, f.name) for name, sec in _named_sections(self) for f in fields(sec)}


def _named_sections(p: SimParams):
    return [(f.name, getattr(p, f.name)) for f in fields(p)]


def _sections(p: SimParams):
    return [s for _, s in _named_sections(p)]


def known_parameter_names() -> list[str]:
    return sorted(SimParams().as_flat_dict())


def params_from_mapping(mapping: dict, base: SimParams | None = None) -> SimParams:
    """Build SimParams from {'motor.rs_ohm': 0.3, ...}; unknown names are an error naming the field."""
    base = base or SimParams()
    known = known_parameter_names()
    sections = {name: dataclasses.asdict(sec) for name, sec in _named_sections(base)}
    for key, value in mapping.items():
        if key not in known:
            close = [k for k in known if key.split(".")[-1] in k]
            hint = f" Did you mean {close[0]!r}?" if close else ""
            raise ValueError(f"unknown parameter {key!r}.{hint} Known parameters: {', '.join(known)}")
        sec, fname = key.split(".", 1)
        sections[sec][fname] = value
    out = SimParams(**{name: type(getattr(base, name))(**vals) for name, vals in sections.items()})
    return out.validate()


@dataclass
class ParamRanges:
    """Multiplicative sampling ranges around the nominal values (the paper's randomisation)."""

    rs: tuple = (0.5, 1.5)
    ls: tuple = (0.5, 1.5)
    psi: tuple = (0.5, 1.5)
    jm: tuple = (0.5, 1.5)
    bm: tuple = (0.5, 1.5)
    jd: tuple = (0.1, 10.0)
    kp: tuple = (0.5, 1.5)
    ki: tuple = (0.5, 1.5)


def sample_params(n: int, seed: int | np.random.Generator = 0, ranges: ParamRanges | None = None,
                  nominal: SimParams | None = None) -> SimParams:
    """n randomised motors, each factor uniform in its range (seeded, reproducible)."""
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    r = ranges or ParamRanges()
    nom = nominal or SimParams()

    def u(lo_hi):
        return rng.uniform(lo_hi[0], lo_hi[1], size=n)

    motor = replace(nom.motor, rs_ohm=nom.motor.rs_ohm * u(r.rs), ls_h=nom.motor.ls_h * u(r.ls),
                    psi_wb=nom.motor.psi_wb * u(r.psi), jm_kgm2=nom.motor.jm_kgm2 * u(r.jm),
                    bm_nms=nom.motor.bm_nms * u(r.bm))
    load = replace(nom.load, jd_kgm2=nom.load.jd_kgm2 * u(r.jd))
    spi = replace(nom.speed_pi, kp_a_per_rad_s=nom.speed_pi.kp_a_per_rad_s * u(r.kp),
                  ki_a_per_rad=nom.speed_pi.ki_a_per_rad * u(r.ki))
    return SimParams(motor=motor, load=load, speed_pi=spi, current_pi=nom.current_pi,
                     drive=nom.drive).broadcast(n)
