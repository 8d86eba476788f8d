"""The estimator gap: fine-tune the shipped transformer on simulated motors with the diagnosed effect
added (randomised around its fitted value) and measure its real-data RMSE on held-out recordings.

A control run fine-tunes the same way on the simulator without the diagnosed effect (the shipped
model's own 'lab' domain randomisation only), so the measured change is the diagnosed effect's and not
the fine-tuning's. Checkpoint selection is by the validation recording only (inertia13, the paper's
rule); the held-out recordings are scored once at the end.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from bldc_core.metrics import PAPER_WINDOW

#: effect -> (Effects field, how to randomise around the fitted value)
RANDOMISE = {
    "coulomb_friction": ("coulomb_nm", "scale"),
    "viscous_friction": ("viscous_nms", "scale"),
    "dead_time": ("dead_time_v", "scale"),
    "cogging": ("cogging_nm", "scale"),
    "input_delay": ("input_delay_s", "scale"),
    "angle_offset": ("angle_offset_rad", "scale"),
    "current_offset": ("current_offset_alpha_a", "offset"),
    "current_gain": ("current_gain_alpha", "gain"),
}


def simulate_finetune_set(n: int, seed: int, effect: str | None, params: dict, duration_s: float = 5.0,
                          spread=(0.5, 1.5)):
    """n trajectories at 100 Hz: the training distribution (random motors, 'lab' effects, training and
    random-step profiles) with the diagnosed effect drawn around its fitted value."""
    from bldc_core.params import ParamRanges, sample_params
    from bldc_sim.dataset import EffectRanges, sample_effects
    from bldc_sim.profiles import make_profile
    from bldc_sim.simulate import simulate

    rng = np.random.default_rng(seed)
    out = {k: [] for k in ("ia", "ib", "va", "vb", "omega_true")}
    half = n // 2
    for prof, m, dur in (("training", half, duration_s), ("random_steps", n - half, duration_s * 4)):
        mm = int(math.ceil(m / (1 if prof == "training" else 4)))
        p = sample_params(mm, rng, ParamRanges())
        ref = make_profile(prof, mm, rng, dur, False)
        eff = sample_effects(mm, rng, EffectRanges.lab())
        if effect:
            u = rng.uniform(*spread, mm)
            upd = {}
            for name, val in params.items():
                if name in ("dead_time_band_a", "cogging_phase_rad"):
                    upd[name] = np.full(mm, float(val)) if name == "dead_time_band_a" else rng.uniform(0, 2 * np.pi, mm)
                elif name.startswith("current_gain"):
                    upd[name] = 1.0 + (float(val) - 1.0) * u
                else:
                    upd[name] = float(val) * u
            eff = replace(eff, **upd)
        res = simulate(p, ref, eff, seed=int(rng.integers(1 << 31)))
        t = int(round(duration_s * 100))
        for k in ("ia", "ib", "va", "vb"):
            x = res.log_100hz[k]
            out[k].append(x[:, : (x.shape[1] // t) * t].reshape(-1, t))
        w = res.omega_true_rad_s * 60 / (2 * np.pi)
        out["omega_true"].append(w[:, : (w.shape[1] // t) * t].reshape(-1, t))
    return {k: np.concatenate(v)[:n].astype(np.float64) for k, v in out.items()}


def real_rmse(model, norm, recs, tau_s: float) -> dict:
    from scipy.signal import lfilter

    from icl.infer import rollout

    a = 0.01 / (0.01 + tau_s)
    out = {}
    for r in recs:
        raw = rollout(model, *(np.asarray(r[s])[None, :PAPER_WINDOW] for s in ("ia", "ib", "va", "vb")), norm)[0]
        est = lfilter([a], [1, a - 1], raw) if tau_s > 0 else raw
        out[r.name] = float(np.sqrt(np.mean((est - np.asarray(r["omega"])[:PAPER_WINDOW]) ** 2)))
    return out


def finetune(effect: str | None, params: dict, val_recs, holdout_recs, steps: int = 1500, n_traj: int = 600,
             seed: int = 0, lr: float = 3e-4, checkpoint=None, out_path=None, log=print, threads: int = 1) -> dict:
    import torch

    from icl.infer import pad_history
    from icl.stream import default_checkpoint
    from icl.train import TrainConfig, load_checkpoint, optimise_step, rollout_feedback, sample_batch, save_checkpoint

    torch.set_num_threads(threads)
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    ck_path = Path(checkpoint) if checkpoint else default_checkpoint("low")
    model, norm, meta = load_checkpoint(ck_path)
    tau = float(meta.get("output_tau_s", 0.0))
    t0 = time.time()
    data = simulate_finetune_set(n_traj, seed, effect, params)
    sim_s = time.time() - t0
    c = model.cfg.context
    n, t = data["ia"].shape
    sig = {s: pad_history(data[s], c) for s in ("ia", "ib", "va", "vb")}
    truth = data["omega_true"]
    truth_prev = pad_history(np.concatenate([np.zeros((n, 1)), truth[:, :-1]], axis=1), c)
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=0.01, betas=(0.9, 0.99))
    best = {"score": float(np.mean(list(real_rmse(model, norm, val_recs, tau).values()))), "step": 0}
    best_state = {k: v.clone() for k, v in model.state_dict().items()}
    history = [{"step": 0, "val_rmse_rpm": best["score"]}]
    fb_roll = None
    all_idx = np.arange(n)
    batch, eval_every, roll_every = 256, max(100, steps // 6), max(200, steps // 4)
    for step in range(1, steps + 1):
        if step % roll_every == 1:
            fb_roll = rollout_feedback(model, data, norm, c)
        for g in opt.param_groups:
            g["lr"] = lr * 0.5 * (1 + math.cos(math.pi * step / steps))
        x, y = sample_batch(rng, sig, truth, truth_prev, norm, c, batch, 30.0, 20.0, 0.0, fb_roll, all_idx, batch // 2)
        loss = optimise_step(model, opt, x, y)
        if step % eval_every == 0 or step == steps:
            sc = float(np.mean(list(real_rmse(model, norm, val_recs, tau).values())))
            history.append({"step": step, "val_rmse_rpm": sc, "loss": float(loss.item()),
                            "wall_s": round(time.time() - t0, 1)})
            log(json.dumps(history[-1]))
            if sc < best["score"]:
                best = {"score": sc, "step": step}
                best_state = {k: v.clone() for k, v in model.state_dict().items()}
    model.load_state_dict(best_state)
    model.eval()
    if out_path:
        save_checkpoint(out_path, model, TrainConfig(**{k: v for k, v in meta["train_config"].items()
                                                        if k in TrainConfig.__dataclass_fields__}),
                        norm, best["step"], history, None,
                        {"output_tau_s": tau, "finetuned_from": str(ck_path),
                         "finetune": {"effect": effect, "params": params, "steps": steps, "n_traj": n_traj}})
    return {"effect": effect, "params": params, "selected_step": best["step"], "val_rmse_rpm": best["score"],
            "holdout_rmse_rpm": real_rmse(model, norm, holdout_recs, tau), "history": history,
            "sim_s": round(sim_s, 1), "wall_s": round(time.time() - t0, 1)}


def estimator_gap(effect: str, params: dict, val_recs, holdout_recs, steps: int = 1500, n_traj: int = 600,
                  seed: int = 0, out_dir=None, log=print, control: bool = True) -> dict:
    """Shipped checkpoint vs fine-tuned with the effect vs fine-tuned without it (control)."""
    import torch

    from icl.stream import default_checkpoint
    from icl.train import load_checkpoint

    # one thread: on a shared 2-core machine torch's thread pool spins against the other jobs
    # (a 200-step rollout went from 0.25 s to 50 s with 2 threads)
    torch.set_num_threads(1)
    model, norm, meta = load_checkpoint(default_checkpoint("low"))
    tau = float(meta.get("output_tau_s", 0.0))
    shipped = {"val_rmse_rpm": float(np.mean(list(real_rmse(model, norm, val_recs, tau).values()))),
               "holdout_rmse_rpm": real_rmse(model, norm, holdout_recs, tau)}
    out_dir = Path(out_dir) if out_dir else None
    runs = {"shipped": shipped}
    log(f"fine-tune with {effect} {params}")
    runs["with_effect"] = finetune(effect, params, val_recs, holdout_recs, steps, n_traj, seed,
                                   out_path=out_dir / f"icl_low_{effect}.pt" if out_dir else None, log=log)
    if control:
        log("control fine-tune without the effect")
        runs["control"] = finetune(None, {}, val_recs, holdout_recs, steps, n_traj, seed,
                                   out_path=out_dir / "icl_low_control.pt" if out_dir else None, log=log)

    def mean_h(r):
        return float(np.mean(list(r["holdout_rmse_rpm"].values())))
    summary = {k: round(mean_h(v), 3) for k, v in runs.items()}
    out = {"effect": effect, "params": params, "mean_holdout_rmse_rpm": summary,
           "change_vs_shipped_rpm": round(summary["with_effect"] - summary["shipped"], 3),
           "runs": runs}
    if "control" in summary:
        out["change_vs_control_rpm"] = round(summary["with_effect"] - summary["control"], 3)
    return out
