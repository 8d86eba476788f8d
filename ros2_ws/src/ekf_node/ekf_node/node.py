"""ekf_node: /bldc/samples (1 kHz JointState) -> 100 Hz -> EKF -> /bldc/estimate/ekf, through the
shared estimator-node adapter (bldc_core.estimator_node). Every EKFConfig field is a read-only
parameter `ekf.<field>` whose default is the loaded config's value."""

from __future__ import annotations

import sys

from bldc_core.estimator_node import EstimatorNode, run
from bldc_core.rosparams import declare_fields, user_overrides

OPTIONS = {"config_file": ("", "EKF config JSON; empty = the tuned default shipped in ekf/default_config.json")}


def _make(node):
    from ekf.filter import EKF, load_config

    cfg = load_config(node.get_parameter("config_file").value or None)
    declare_fields(node, "ekf", cfg)
    over = {k[4:]: v for k, v in user_overrides(node).items() if k.startswith("ekf.")}
    cfg = cfg.with_overrides(**over) if over else cfg
    node.get_logger().info(f"EKF Rs {cfg.rs_ohm:.3g} Ohm, Ls {cfg.ls_h:.3g} H, psi {cfg.psi_wb:.3g} Wb"
                           f"{', overrides ' + ', '.join(sorted(over)) if over else ''}")
    return EKF(cfg)


def main(args=None) -> int:
    return run(lambda: EstimatorNode("ekf_node", _make, OPTIONS), args, "ekf_node")


if __name__ == "__main__":
    sys.exit(main())
