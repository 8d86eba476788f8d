"""`bldc results`: regenerate docs/results.md (table + figures) from the real recordings in one command."""

from __future__ import annotations

import json
import platform
import subprocess
import time
from pathlib import Path

import numpy as np

from .evaluate import evaluate_files, format_table



#: sim-to-sim results (`bldc icl sim-eval ... --json`) that the page summarises when they are present
SIM_EVALS = (("icl_sim_eval_low.json", "icl (low speed)"), ("icl_sim_eval_high.json", "icl_high (phase lock)"),
             ("icl_sim_eval_high_model_only.json", "icl_high, transformer alone (--no-lock)"))


def sim_eval_lines(out: Path) -> list[str]:
    rows = []
    for name, label in SIM_EVALS:
        if (out / name).exists():
            d = json.loads((out / name).read_text())
            rows.append(f"| {label} | {d['profile']}, {d['n_motors']} motors, seed {d['seed']} | {d['rmse_rpm']:.1f} | "
                        f"{d['median_motor_rmse_rpm']:.1f} | {d['p90_motor_rmse_rpm']:.1f} | [{name}]({name}) |")
    if not rows:
        return []
    return ["## Simulated motors outside the training seeds", "",
            "`bldc icl sim-eval [--high-speed] --n 200 --json docs/...` (held-out motor draws, lab effects); by speed "
            "band in the JSON files and in [icl.md](icl.md).", "",
            "| estimator | profile | RMSE (rpm) | median motor | p90 motor | file |", "|---|---|---|---|---|---|", *rows, ""]


def write_results(files, estimators, out_dir="docs") -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    fig_dir = out / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    est_dir = out / "figures" / "_estimates"
    res = evaluate_files(files, estimators, estimates_out=est_dir)
    from .recording import read_csv

    series = {Path(f).name: read_csv(est_dir / f"{Path(f).stem}_estimates.csv", required=("t", "omega"), keep_extra=True)
              for f in files}
    names = [n for n in estimators] + [c for c in ("omega_meta", "omega_ekf", "omega_obs")
                                       if all(c in s for s in series.values())]
    n = len(series)
    fig, axes = plt.subplots(n, 1, figsize=(11, 2.6 * n), sharex=True)
    for ax, (fname, s) in zip(np.atleast_1d(axes), series.items()):
        t = s["t"][:2000]
        ax.plot(t, s["omega"][:2000], "k", lw=1.2, label="encoder")
        for name in names:
            ax.plot(t, s[name][:2000], lw=0.8, label=name, alpha=0.8)
        ax.set_ylabel("rpm")
        ax.set_title(fname, fontsize=9)
        ax.set_ylim(-100, 500)
    np.atleast_1d(axes)[0].legend(ncol=len(names) + 1, fontsize=8, loc="upper right")
    np.atleast_1d(axes)[-1].set_xlabel("t (s)")
    fig.tight_layout()
    fig.savefig(fig_dir / "estimates_vs_encoder.png", dpi=90)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(11, 3.5))
    data, labels = [], []
    for fname, s in series.items():
        for name in names:
            data.append(np.abs(s[name][:2000] - s["omega"][:2000]))
            labels.append(f"{fname.split('_')[0]}\n{name}")
    ax.boxplot(data, showfliers=False)
    ax.set_xticks(range(1, len(labels) + 1), labels, fontsize=6)
    ax.set_ylabel("|error| (rpm)")
    ax.set_title("absolute error by load disk and estimator (whiskers 1.5 IQR, outliers hidden)")
    fig.tight_layout()
    fig.savefig(fig_dir / "error_boxplot.png", dpi=90)
    plt.close(fig)
    for p in est_dir.glob("*.csv"):
        p.unlink()
    est_dir.rmdir()

    rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    lines = ["# Results on the real motor", "",
             f"Regenerate: `.venv/bin/bldc results` (git {rev or 'unknown'}, {time.strftime('%Y-%m-%d')}, "
             f"{platform.machine()}). RMSE, MAE and max error in rpm against the encoder `omega` over the first "
             "2000 samples (the paper's window), causal estimates at 100 Hz. `omega_meta`, `omega_ekf`, "
             "`omega_obs` are the recorded columns: the authors' transformer, the authors' EKF and the "
             "board's sensorless observer. `inertia13` is the validation disk (checkpoint selection, output "
             "filter and EKF tuning); the other three are test disks.", "",
             "```", format_table(res), "```", ""]
    for key, title in (("mae_rpm", "MAE (rpm)"), ("max_rpm", "max |error| (rpm)")):
        lines += [f"| {title} | " + " | ".join(names) + " |", "|---" * (len(names) + 1) + "|"]
        for fname, f in res["files"].items():
            lines.append(f"| {fname} | " + " | ".join(f"{f[key].get(k, float('nan')):.1f}" for k in names) + " |")
        lines.append("")
    lines += sim_eval_lines(out)
    lines += ["![estimates](figures/estimates_vs_encoder.png)", "", "![errors](figures/error_boxplot.png)", ""]
    (out / "results.md").write_text("\n".join(lines))
    (out / "results.json").write_text(json.dumps(res, indent=2) + "\n")
    return res


def register(sub, bench):
    r = sub.add_parser("results", help="regenerate docs/results.md and its figures from the real recordings")
    r.add_argument("files", nargs="*", help="default: ../shared/real/*.csv")
    r.add_argument("--estimators", default="icl,ekf")
    r.add_argument("--out", default="docs")
    r.set_defaults(func=cmd_results)


def cmd_results(args):
    files = args.files or sorted(str(p) for p in Path("../shared/real").glob("*.csv"))
    if not files:
        raise FileNotFoundError("no recordings given and none in ../shared/real/")
    names = [n for n in args.estimators.split(",") if n]
    res = write_results(files, names, args.out)
    print(format_table(res))
    print(f"wrote {args.out}/results.md")
    return 0
