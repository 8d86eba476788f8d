"""`bldc demo` (`make demo`): the README's main command, end to end on the simulated motor.

sim node (fixed profile 100/200/300/150 rpm, 5 s each, on_end stop) + transformer node + EKF node (skipped
with a note when ekf_node is not installed) + recorder, started like `bldc up --sim --record` with
config/sim.yaml; when the profile ends everything stops in order, then the bag is scored offline
(`bldc eval` of the bag: the estimators re-run offline on the recorded samples next to the live
estimates the nodes published) and the table printed; JSON and an HTML report go to out/demo/.
"""

from __future__ import annotations

import json
import time
from pathlib import Path


def cmd_demo(args) -> int:
    from bldc_bringup import config_path
    from bldc_core.estimator import ESTIMATORS
    from bldc_core.evaluate import evaluate_files, format_segments, format_table

    from .launcher import ESTIMATORS as NODES, installed, run_stack

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    bag = out / "demo.mcap"
    t0 = time.monotonic()
    drive = {"profile": "fixed", "on_end": "stop", "seed": args.seed}
    if args.duration:
        drive["duration_s"] = float(args.duration)
    res = run_stack("sim", config_path("sim"), str(bag), out / "logs", drive_overrides=drive, exit_with_drive=True,
                    max_duration_s=(args.duration or 20.0) + 120.0, recorder_meta={"kind": "demo", "profile": "fixed"})
    if res["reason"] != "drive finished":
        print(f"bldc demo: the run did not finish ({res['reason']}); logs in {res['logs']}")
        return 1
    names = [n for n in ("icl", "ekf") if n in ESTIMATORS and installed(
        next(s for s in NODES if s.name == {"icl": "icl_estimator_node", "ekf": "ekf_node"}[n]))]
    series = {}
    result = evaluate_files([bag], names, series_out=series)
    print()
    print("Offline scores of the recorded run (estimators re-run on the bag's samples; omega_* = what the "
          "live nodes published):")
    print(format_table(result))
    print(format_segments(result))
    (out / "eval.json").write_text(json.dumps(result, indent=2) + "\n")
    from .report import write_report

    report = write_report(result, series, out / "report.html")
    print(f"\nbag {bag} | JSON {out / 'eval.json'} | report {report} | {time.monotonic() - t0:.0f} s")
    return 0
