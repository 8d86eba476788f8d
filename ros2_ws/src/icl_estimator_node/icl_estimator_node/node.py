"""`icl_estimator_node`: the transformer estimator (icl.stream.IclEstimator) on the sample stream."""

from __future__ import annotations

import sys

from bldc_core.estimator_node import EstimatorNode, run

OPTIONS = {
    "checkpoint": ("", "checkpoint path; empty = the shipped low-speed one ('high' = the shipped high-speed one)"),
    "backend": ("auto", "inference backend: auto | numpy | onnx | torch"),
    "phase_lock": (True, "use the checkpoint's phase lock above the alias limit (high-speed checkpoint; "
                         "false = the transformer's output alone)"),
}


def _make(node):
    import torch

    from icl.stream import IclEstimator, default_checkpoint

    torch.set_num_threads(1)
    ck = node.get_parameter("checkpoint").value
    path = default_checkpoint("high") if ck == "high" else (ck or default_checkpoint("low"))
    est = IclEstimator(path, backend=node.get_parameter("backend").value,
                       phase_lock=bool(node.get_parameter("phase_lock").value))
    lock = f", phase lock max_step {est.lock.max_step_rpm:g} rpm" if est.lock else ""
    node.get_logger().info(f"checkpoint {est.checkpoint} ({est.backend}{lock})")
    return est


def main(args=None) -> int:
    return run(lambda: EstimatorNode("icl_estimator_node", _make, OPTIONS), args, "icl_estimator_node")


if __name__ == "__main__":
    sys.exit(main())
