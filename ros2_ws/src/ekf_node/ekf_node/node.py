"""ekf_node: /bldc/samples (1 kHz JointState) -> every 10th sample -> EKF -> /bldc/estimate/ekf (100 Hz).

An adapter only: parameters, message conversion, the pure `ekf.filter.EKF`, publishing. Samples with
NaN/inf are counted and skipped before decimation (so they never take a 100 Hz slot); estimates the
filter marks invalid (rejected input, divergence reset) are not published, so no NaN ever goes out.
"""

from __future__ import annotations

import math
import sys

import rclpy
from rclpy.executors import ExternalShutdownException
from geometry_msgs.msg import TwistWithCovarianceStamped
from rclpy.node import Node
from sensor_msgs.msg import JointState

from bldc_core import msgconv, rosqos, topics
from bldc_core.rosparams import declare, declare_fields, user_overrides
from ekf.filter import EKF, Decimator, load_config


class EkfNode(Node):
    def __init__(self, **kwargs):
        super().__init__("ekf_node", **kwargs)
        config_file = declare(self, "config_file", "",
                              "EKF config JSON; empty = the tuned default shipped in ekf/default_config.json").value
        samples_topic = declare(self, "samples_topic", topics.SAMPLES,
                                "1 kHz sample stream (sensor_msgs/JointState, names v_alpha v_beta i_alpha i_beta theta_e omega)").value
        out_topic = declare(self, "estimate_topic", topics.estimate_topic("ekf"),
                            "100 Hz estimate (geometry_msgs/TwistWithCovarianceStamped, angular.z rad/s, covariance[35] its variance)").value
        cfg = load_config(config_file or None)
        declare_fields(self, "ekf", cfg)  # one read-only parameter per EKFConfig field, default = the loaded value
        over = {k[4:]: v for k, v in user_overrides(self).items() if k.startswith("ekf.")}
        cfg = cfg.with_overrides(**over) if over else cfg
        self.ekf = EKF(cfg)
        self.decimator = Decimator(cfg.ts_s)
        self.pub = self.create_publisher(TwistWithCovarianceStamped, out_topic, rosqos.qos("estimate"))
        self.sub = self.create_subscription(JointState, samples_topic, self.on_sample, rosqos.qos("samples"))
        self.n_in = self.n_bad = self.n_out = self.n_invalid = 0
        self._resets_seen = 0
        self.create_timer(5.0, self.report)
        self.get_logger().info(f"EKF {samples_topic} -> {out_topic} at {1.0 / cfg.ts_s:.0f} Hz "
                               f"(Rs {cfg.rs_ohm:.3g} Ohm, Ls {cfg.ls_h:.3g} H, psi {cfg.psi_wb:.3g} Wb"
                               f"{', overrides ' + ', '.join(sorted(over)) if over else ''})")

    def on_sample(self, msg: JointState) -> None:
        self.n_in += 1
        try:
            sample = msgconv.msg_to_sample(msg).sample
        except ValueError as exc:
            self.n_bad += 1
            self.get_logger().warn(f"bad sample message: {exc}", throttle_duration_sec=5.0)
            return
        if not sample.is_finite():
            self.n_bad += 1
            self.get_logger().warn("sample with NaN/inf skipped", throttle_duration_sec=5.0)
            return
        if not self.decimator.accept(sample.t_s):
            return
        est = self.ekf.step(sample)
        if self.ekf.resets != self._resets_seen:
            self._resets_seen = self.ekf.resets
            self.get_logger().warn(f"EKF reset ({self.ekf.last_reset_reason}); re-acquiring", throttle_duration_sec=1.0)
        if not (est.valid and math.isfinite(est.omega_rad_s) and math.isfinite(est.variance)):
            self.n_invalid += 1
            return
        self.pub.publish(msgconv.estimate_to_msg(est, name="ekf", stamp=msg.header.stamp))
        self.n_out += 1

    def report(self) -> None:
        self.get_logger().debug(f"samples in {self.n_in}, skipped {self.n_bad}, estimates out {self.n_out}, "
                                f"withheld {self.n_invalid}, resets {self.ekf.resets}")


def main(args=None) -> int:
    rclpy.init(args=args)
    try:
        node = EkfNode()
    except (ValueError, FileNotFoundError) as exc:
        print(f"ekf_node: error: {exc}", file=sys.stderr)
        rclpy.try_shutdown()
        return 2
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
