"""The one ROS adapter every estimator node uses (the only bldc_core module that imports rclpy, and
only nodes import it): subscribe to the 1 kHz samples, decimate to 100 Hz by the time stamps the way
the lab's recordings were sampled (estimator.Decimator), step a pure `Estimator`, publish.

Samples with NaN/inf are counted and skipped before decimation (they never take a 100 Hz slot). An
estimate that is not valid (warm-up, rejected input, divergence reset) is published with NaN speed
and covariance -1 (see msgconv.estimate_to_msg) only if `publish_invalid` is set; by default not.
"""

from __future__ import annotations

import sys
from typing import Callable

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node

from . import msgconv, rosparams, rosqos, topics
from .estimator import Decimator

COMMON_OPTIONS = {
    "samples_topic": (topics.SAMPLES, "input: 1 kHz drive samples (sensor_msgs/JointState)"),
    "estimate_topic": ("", "output topic; empty = /bldc/estimate/<estimator name>"),
    "rate_hz": (100.0, "estimation rate: the first sample at or after each 1/rate_hz of stamp time is used "
                       "(100 Hz, every 10th sample of the 1 kHz stream)"),
    "publish_invalid": (False, "also publish warm-up / rejected-input estimates (NaN speed, covariance -1)"),
    "qos": ("reliable", "sample QoS, must match the publisher: reliable | sensor_data | best_effort_deep"),
}


class EstimatorNode(Node):
    def __init__(self, node_name: str, make: Callable[[Node], object], options: dict, **kwargs):
        super().__init__(node_name, **kwargs)
        for name, (default, text) in {**COMMON_OPTIONS, **options}.items():
            rosparams.declare(self, name, default, text)
        self.opt = {k: self.get_parameter(k).value for k in {**COMMON_OPTIONS, **options}}
        self.estimator = make(self)
        rate = rosparams.to_number("rate_hz", self.opt["rate_hz"], 100.0)
        if not rate > 0:
            raise ValueError(f"parameter 'rate_hz' must be > 0 Hz, got {rate}")
        self.decimator = Decimator(1.0 / rate)
        from geometry_msgs.msg import TwistWithCovarianceStamped
        from sensor_msgs.msg import JointState

        out = self.opt["estimate_topic"] or topics.estimate_topic(self.estimator.name)
        self.pub = self.create_publisher(TwistWithCovarianceStamped, out, rosqos.qos("estimate"))
        self.create_subscription(JointState, self.opt["samples_topic"], self._on_sample, rosqos.samples_qos(self.opt["qos"]))
        self.count = 0
        self.published = 0
        self.bad_messages = 0
        self.get_logger().info(f"{self.estimator.name}: {self.opt['samples_topic']} -> {out} at {rate:g} Hz")

    def _on_sample(self, msg):
        self.count += 1
        try:
            sample = msgconv.msg_to_sample(msg).sample
            if not sample.is_finite():
                raise ValueError("NaN/inf in the sample")
        except ValueError as exc:
            self.bad_messages += 1
            self.get_logger().warning(f"sample skipped: {exc}", throttle_duration_sec=5.0)
            return
        if not self.decimator.accept(sample.t_s):
            return
        est = self.estimator.step(sample)
        if est.valid or self.opt["publish_invalid"]:
            self.pub.publish(msgconv.estimate_to_msg(est, stamp=msg.header.stamp))
            self.published += 1


def make_executor(context=None):
    """EventsExecutor (half the CPU of SingleThreadedExecutor at 1 kHz) where rclpy has it."""
    try:
        from rclpy.experimental import EventsExecutor
        return EventsExecutor(context=context)
    except ImportError:  # rclpy before Jazzy
        from rclpy.executors import SingleThreadedExecutor
        return SingleThreadedExecutor(context=context)


def run(node_factory, args=None, prog="node", until=None, finish=None, errors=()) -> int:
    """rclpy.init, build, spin until Ctrl-C / shutdown / `until(node)`, then `finish(node)` (exit code,
    default 0) and clean up; a bad parameter (or one of `errors`) exits 2 with its message."""
    from rclpy.exceptions import ParameterException

    rclpy.init(args=args)
    try:
        node = node_factory()
    except (ValueError, FileNotFoundError, ParameterException, *errors) as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        rclpy.try_shutdown()
        return 2
    executor = make_executor()
    executor.add_node(node)
    code = 0
    try:
        # spin_once in a loop: EventsExecutor.spin() (rclpy 7.1.6) burns a core while idle and does
        # not return on shutdown (measured: 0.1 % vs ~80 % CPU with no input)
        while rclpy.ok() and not (until and until(node)):
            executor.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if finish is not None:
            code = finish(node) or 0
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
    return code
