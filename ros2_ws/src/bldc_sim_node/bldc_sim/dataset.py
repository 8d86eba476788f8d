"""Training datasets: many randomised closed-loop runs, written as compact npz shards.

A shard holds the 100 Hz logs (float32, (n, T)) and the sampled parameters of its motors.
`manifest.json` is written last: a directory without it is incomplete and is never read as a dataset.
"""

from __future__ import annotations

import json
import os
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from bldc_core.params import ParamRanges, sample_params

from .effects import Effects
from .profiles import make_profile
from .simulate import simulate

SIGNALS = ("ia", "ib", "va", "vb", "theta_e", "omega", "r")


@dataclass
class EffectRanges:
    """Domain randomisation of the unmodelled effects (uniform ranges; all zero = the paper's clean sim)."""

    dead_time_v: tuple = (0.0, 0.0)
    coulomb_nm: tuple = (0.0, 0.0)
    cogging_nm: tuple = (0.0, 0.0)
    current_offset_a: tuple = (0.0, 0.0)  # symmetric +-
    current_gain_err: tuple = (0.0, 0.0)  # symmetric +-
    input_delay_s: tuple = (0.0, 0.0)
    current_noise_a: tuple = (0.0, 0.0)
    voltage_noise_v: tuple = (0.0, 0.0)
    voltage_quant_v: tuple = (0.0, 0.0)
    trip_rate_hz: tuple = (0.0, 0.0)

    @classmethod
    def lab(cls) -> "EffectRanges":
        """Moderate magnitudes seen on small FOC drives (dead-time, friction, sensor errors, noise)."""
        return cls(dead_time_v=(0.0, 0.4), coulomb_nm=(0.0, 0.02), cogging_nm=(0.0, 0.004),
                   current_offset_a=(0.0, 0.02), current_gain_err=(0.0, 0.03), input_delay_s=(0.0, 2e-4),
                   current_noise_a=(0.0, 0.02), voltage_noise_v=(0.0, 0.05), voltage_quant_v=(0.0, 0.15),
                   trip_rate_hz=(0.0, 0.3))


def sample_effects(n: int, rng: np.random.Generator, r: EffectRanges) -> Effects:
    def u(lo_hi):
        return rng.uniform(lo_hi[0], lo_hi[1], n)

    def sym(lo_hi):
        return u(lo_hi) * rng.choice([-1.0, 1.0], n)

    return Effects(dead_time_v=u(r.dead_time_v), coulomb_nm=u(r.coulomb_nm), cogging_nm=u(r.cogging_nm),
                   cogging_phase_rad=rng.uniform(0, 2 * np.pi, n),
                   current_offset_alpha_a=sym(r.current_offset_a), current_offset_beta_a=sym(r.current_offset_a),
                   current_gain_alpha=1 + sym(r.current_gain_err), current_gain_beta=1 + sym(r.current_gain_err),
                   input_delay_s=u(r.input_delay_s), current_noise_a=u(r.current_noise_a),
                   voltage_noise_v=u(r.voltage_noise_v), voltage_quant_v=u(r.voltage_quant_v),
                   trip_rate_hz=u(r.trip_rate_hz))


@dataclass
class DatasetSpec:
    n: int = 1000
    duration_s: float = 5.0
    seed: int = 0
    high_speed: bool = False
    profile: str = "training"
    shard_size: int = 250
    effects: str = "none"  # none | lab


def _run_shard(args):
    spec, index, start, count = args
    rng = np.random.default_rng([spec.seed, index])
    params = sample_params(count, rng, ParamRanges())
    ref = make_profile(spec.profile, count, rng, spec.duration_s, spec.high_speed)
    eff = sample_effects(count, rng, EffectRanges.lab() if spec.effects == "lab" else EffectRanges())
    res = simulate(params, ref, eff, seed=int(rng.integers(1 << 31)))
    arrays = {c: res.log_100hz[c].astype(np.float32) for c in SIGNALS}
    arrays["omega_true"] = (res.omega_true_rad_s * 60 / (2 * np.pi)).astype(np.float32)
    for name, sec in (("motor", params.motor), ("load", params.load), ("speed_pi", params.speed_pi)):
        for f in fields(sec):
            if f.name != "pole_pairs":
                arrays[f"param.{name}.{f.name}"] = np.asarray(getattr(sec, f.name))
    return index, arrays


def generate(spec: DatasetSpec, workers: int | None = None, progress=None):
    """Yield (index, arrays) per shard, simulated in parallel processes."""
    shards = [(spec, i, s, min(spec.shard_size, spec.n - s)) for i, s in enumerate(range(0, spec.n, spec.shard_size))]
    workers = workers or min(2, os.cpu_count() or 1)
    if workers <= 1 or len(shards) == 1:
        for a in shards:
            yield _run_shard(a)
        return
    with ProcessPoolExecutor(workers) as ex:
        yield from ex.map(_run_shard, shards)


def write_dataset(spec: DatasetSpec, out_dir: str | Path, workers: int | None = None) -> dict:
    from tqdm import tqdm

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    manifest = out / "manifest.json"
    if manifest.exists():
        manifest.unlink()  # the directory is being rewritten: it is not complete until the new manifest lands
    t0 = time.time()
    files = []
    n_shards = (spec.n + spec.shard_size - 1) // spec.shard_size
    for index, arrays in tqdm(generate(spec, workers), total=n_shards, desc="simulating", unit="shard"):
        name = f"shard_{index:04d}.npz"
        tmp = out / f".{name}.part"
        with open(tmp, "wb") as f:
            np.savez_compressed(f, **arrays)
        os.replace(tmp, out / name)
        files.append(name)
    info = {"spec": spec.__dict__, "shards": files, "signals": list(SIGNALS), "rate_hz": 100,
            "wall_s": round(time.time() - t0, 2)}
    tmp = out / ".manifest.json.part"
    tmp.write_text(json.dumps(info, indent=2))
    os.replace(tmp, manifest)
    return info


def load_dataset(path: str | Path) -> dict[str, np.ndarray]:
    path = Path(path)
    manifest = path / "manifest.json"
    if not manifest.exists():
        raise FileNotFoundError(f"{path}: no manifest.json - not a complete dataset (was generation interrupted?)")
    info = json.loads(manifest.read_text())
    parts = [np.load(path / f) for f in info["shards"]]
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0].files}
