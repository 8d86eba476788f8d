"""Training on simulated motors only, with the fed-back estimate seen as it is at inference.

Stage 1 feeds the true previous speed plus random noise and bias as the 5th input (teacher forcing
made pessimistic); from `rollout_from` on, the model's own closed-loop estimates over the training
trajectories are recomputed every `rollout_every` steps and fed back instead for half of each batch
(DAgger-style), so the model learns to live with its own errors.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np
import torch

from .features import Normalisation, target, window_features
from .infer import pad_history, rollout
from .model import ModelConfig, SpeedTransformer

CODE_VERSION = "icl-1"
SIGNALS = ("ia", "ib", "va", "vb")


@dataclass
class TrainConfig:
    n_train: int = 4000
    n_val: int = 200
    duration_s: float = 5.0
    high_speed: bool = False
    profiles: tuple = ("training", "random_steps")
    effects: str = "lab"  # domain randomisation of unmodelled effects: none | lab
    data_seed: int = 0
    steps: int = 20000
    batch: int = 256
    lr: float = 2e-3
    lr_min: float = 5e-5
    warmup: int = 500
    weight_decay: float = 0.01
    fb_noise_rpm: float = 30.0
    fb_bias_rpm: float = 20.0
    fb_alias_prob: float = 0.0  # share of teacher-forced windows whose feedback sits one alias branch off
    rollout_from: int = 6000
    rollout_every: int = 2000
    rollout_trajectories: int = 1000
    eval_every: int = 1000
    threads: int = 2
    seed: int = 0
    real_val: tuple = ()  # real recordings for checkpoint selection (inertia13 only)
    model: dict = field(default_factory=lambda: ModelConfig().to_dict())
    norm: dict = field(default_factory=lambda: Normalisation().to_dict())

    @classmethod
    def from_file(cls, path) -> "TrainConfig":
        raw = json.loads(Path(path).read_text())
        known = {f.name for f in fields(cls)}
        bad = sorted(set(raw) - known)
        if bad:
            raise ValueError(f"{path}: unknown training option(s) {', '.join(bad)}; known: {', '.join(sorted(known))}")
        for k in ("profiles", "real_val"):
            if k in raw:
                raw[k] = tuple(raw[k])
        return cls(**raw)


def simulate_set(cfg: TrainConfig, n: int, seed: int) -> dict:
    """Simulated trajectories at 100 Hz, profiles mixed evenly."""
    from bldc_sim.dataset import DatasetSpec, generate

    parts = []
    per = int(math.ceil(n / len(cfg.profiles)))
    t = int(round(cfg.duration_s * 100))
    for j, prof in enumerate(cfg.profiles):
        pieces = 1 if prof == "training" else 4  # step profiles run 4x longer, then are cut
        spec = DatasetSpec(n=int(math.ceil(per / pieces)), duration_s=cfg.duration_s * pieces,
                           seed=seed * 100 + j, high_speed=cfg.high_speed, profile=prof, shard_size=250,
                           effects=cfg.effects)
        for _, arr in generate(spec):
            k = arr["ia"].shape[1] // t
            parts.append({s: arr[s][:, :k * t].reshape(-1, t) for s in SIGNALS + ("omega_true", "omega")})
    out = {s: np.concatenate([p[s] for p in parts]) for s in parts[0]}
    return out


def git_revision() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              cwd=Path(__file__).parent, timeout=5).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def save_checkpoint(path, model, cfg, norm, step, history, opt=None, extra=None):
    ck = {"format": "bldc-icl-checkpoint-1", "code_version": CODE_VERSION, "git": git_revision(),
          "model_config": model.cfg.to_dict(), "normalisation": norm.to_dict(),
          "state_dict": {k: v.detach().clone() for k, v in model.state_dict().items()},
          "train_config": asdict(cfg), "data_seed": cfg.data_seed, "step": step, "history": history,
          "optimizer": opt.state_dict() if opt is not None else None}
    ck.update(extra or {})
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".part")
    torch.save(ck, tmp)
    os.replace(tmp, path)


def update_checkpoint(path, **entries) -> None:
    """Add or replace top-level entries of a checkpoint in place (atomic: written aside, then renamed)."""
    ck = torch.load(path, map_location="cpu", weights_only=False)
    ck.update(entries)
    tmp = Path(str(path) + ".part")
    torch.save(ck, tmp)
    os.replace(tmp, path)


def load_checkpoint(path):
    ck = torch.load(path, map_location="cpu", weights_only=False)
    if ck.get("format") != "bldc-icl-checkpoint-1":
        raise ValueError(f"{path}: not a bldc-icl checkpoint")
    model = SpeedTransformer(ModelConfig(**ck["model_config"]))
    model.load_state_dict(ck["state_dict"])
    model.eval()
    return model, Normalisation(**ck["normalisation"]), ck


def sample_batch(rng, sig, truth, truth_prev, norm, c, b, fb_noise_rpm, fb_bias_rpm, fb_alias_prob=0.0,
                 fb_roll=None, roll_idx=None, nb_roll=0):
    """A batch of windows (x, y): the fed-back input is the true previous speed with per-window noise,
    bias (and, for the high-speed model, alias-branch offsets); the first `nb_roll` windows instead
    carry the model's own closed-loop estimates `fb_roll` of trajectories `roll_idx`."""
    n, t = truth.shape
    ii = rng.integers(0, n, b)
    kk = rng.integers(0, t, b)
    if nb_roll:
        ri = rng.integers(0, len(roll_idx), nb_roll)
        ii[:nb_roll] = roll_idx[ri]
    win = kk[:, None] + np.arange(c)[None, :]
    parts = [sig[s][ii[:, None], win] for s in SIGNALS]
    fb = truth_prev[ii[:, None], win].copy()
    fb += rng.normal(0, 1, (b, 1)) * fb_bias_rpm + rng.normal(0, 1, (b, c)) * rng.uniform(0, fb_noise_rpm, (b, 1))
    if fb_alias_prob > 0:  # above the alias limit a wrong branch looks right to the phase: learn to leave it
        branch = 60.0 / (mcfg_pole_pairs(norm) * norm.ts_s)
        fb += ((rng.random(b) < fb_alias_prob) * rng.choice([-1.0, 1.0], b) * branch)[:, None]
    if nb_roll:
        fb[:nb_roll] = fb_roll[ri[:, None], win[:nb_roll]]
    fb[win < c - 1] = 0.0  # history before the start is the zero padding, as at inference
    return torch.from_numpy(window_features(*parts, fb, norm)), torch.from_numpy(target(truth[ii, kk], norm))


def optimise_step(model, opt, x, y) -> "torch.Tensor":
    model.train()
    loss = torch.nn.functional.mse_loss(model(x)[:, 0], y)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
    opt.step()
    return loss


def rollout_feedback(model, data: dict, norm, c: int, idx=None):
    """The model's own closed-loop estimates over trajectories, shifted to be step j's fed-back input."""
    sel = (lambda a: a) if idx is None else (lambda a: a[idx])
    est = rollout(model, *(sel(data[s]) for s in SIGNALS), norm)
    return pad_history(np.concatenate([np.zeros((est.shape[0], 1)), est[:, :-1]], axis=1), c)


def mcfg_pole_pairs(norm: Normalisation) -> int:
    return norm.demodulate_pole_pairs or 7


def _lr(cfg, step):
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    q = (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup)
    return cfg.lr_min + 0.5 * (cfg.lr - cfg.lr_min) * (1 + math.cos(math.pi * min(1.0, q)))


def evaluate(model, norm, val: dict, real: list) -> dict:
    est = rollout(model, *(val[s] for s in SIGNALS), norm)
    e = est - val["omega_true"]
    out = {"sim_rmse_rpm": float(np.sqrt(np.mean(e ** 2)))}
    for rec in real:
        r = rollout(model, *(rec[s][None, :2000] for s in SIGNALS), norm)[0]
        out[f"real_rmse_rpm.{rec.name}"] = float(np.sqrt(np.mean((r - rec["omega"][:2000]) ** 2)))
    return out


def train(cfg: TrainConfig, out_path, resume=None, log=print):
    out_path = Path(out_path)
    from tqdm import tqdm

    from bldc_core.recording import load_recording

    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    mcfg, norm = ModelConfig(**cfg.model), Normalisation(**cfg.norm)
    model = SpeedTransformer(mcfg)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay, betas=(0.9, 0.99))
    step, history, best = 0, [], {"score": float("inf")}
    if resume:
        m2, _, ck = load_checkpoint(resume)
        model.load_state_dict(m2.state_dict())
        if ck.get("optimizer"):
            opt.load_state_dict(ck["optimizer"])
        step, history = ck["step"], ck["history"]
        log(f"resumed from {resume} at step {step}")

    t0 = time.time()
    train_set = simulate_set(cfg, cfg.n_train, cfg.data_seed)
    val_set = simulate_set(cfg, cfg.n_val, cfg.data_seed + 1_000_003)
    real = [load_recording(p) for p in cfg.real_val]
    n, t = train_set["ia"].shape
    c = mcfg.context
    log(f"simulated {n} train / {val_set['ia'].shape[0]} val trajectories of {t} steps in {time.time() - t0:.1f} s; "
        f"model {model.n_params()} parameters")
    sig = {s: pad_history(train_set[s].astype(np.float64), c) for s in SIGNALS}
    truth = train_set["omega_true"].astype(np.float64)
    truth_prev = pad_history(np.concatenate([np.zeros((n, 1)), truth[:, :-1]], axis=1), c)  # estimate of j-1 ~ speed at j-1
    fb_roll = None
    roll_idx = None
    wall0 = time.time() - (history[-1]["wall_s"] if history else 0.0)

    bar = tqdm(total=cfg.steps, initial=step, desc="training", unit="step", mininterval=2.0)
    while step < cfg.steps:
        if step >= cfg.rollout_from and (fb_roll is None or (step - cfg.rollout_from) % cfg.rollout_every == 0):
            roll_idx = rng.choice(n, min(n, cfg.rollout_trajectories), replace=False)
            fb_roll = rollout_feedback(model, train_set, norm, c, roll_idx)
        for g in opt.param_groups:
            g["lr"] = _lr(cfg, step)
        nb_roll = cfg.batch // 2 if fb_roll is not None else 0
        x, y = sample_batch(rng, sig, truth, truth_prev, norm, c, cfg.batch, cfg.fb_noise_rpm, cfg.fb_bias_rpm,
                            cfg.fb_alias_prob, fb_roll, roll_idx, nb_roll)
        loss = optimise_step(model, opt, x, y)
        step += 1
        bar.update(1)
        if step % 50 == 0:
            bar.set_postfix(loss=f"{loss.item():.4f}", lr=f"{_lr(cfg, step):.1e}")
        if step % cfg.eval_every == 0 or step == cfg.steps:
            ev = evaluate(model, norm, val_set, real)
            ev.update(step=step, wall_s=round(time.time() - wall0, 1), loss=float(loss.item()))
            history.append(ev)
            log(json.dumps(ev), flush=True)
            score = np.mean([v for k, v in ev.items() if k.startswith("real_rmse")]) if real else ev["sim_rmse_rpm"]
            save_checkpoint(out_path.with_suffix(".last.pt"),
                            model, cfg, norm, step, history, opt)
            if score < best["score"]:
                best = {"score": float(score), "step": step}
                save_checkpoint(out_path, model, cfg, norm, step, history, None, {"selected_by": best})
            model.train()
    bar.close()
    return best, history
