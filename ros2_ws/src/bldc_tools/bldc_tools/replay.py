"""`replay`: republish a bag's topics, paced by their log times, with /clock (docs/recording.md).

`rate` 1.0 = real time, 2.0 = twice as fast, 0 = as fast as possible (a short pause every `fast_batch`
messages lets consumers on the same machine run; a consumer slower than the replay loses what
overflows its 1000-sample queue, so use a rate factor for lossless runs into slow nodes). Pacing is catch-up: after a stall every message
that is due goes out at once, as the sim node does. With `clock` (default) /clock carries the bag's
log time before each message that advances it (run consumers with use_sim_time:=true if they need
ROS time; the estimator nodes only use the samples' header stamps) and a recorded /clock is not
republished. Reads .mcap files and rosbag2 directories (`ros2 bag record -s mcap`).
"""

from __future__ import annotations

import importlib
import sys
import time

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node

from bldc_core import rosparams, rosqos, topics

from . import bag as bagmod

OPTIONS = {
    "bag": ("", "bag to replay: a .mcap file or a rosbag2 directory"),
    "rate": (1.0, "speed factor: 1 = real time, 0 = as fast as possible"),
    "clock": (True, "publish /clock from the bag's log times (a recorded /clock is then not republished)"),
    "topics": ([""], "glob patterns of topics to replay; empty = all"),
    "exclude": ([""], "glob patterns of topics not to replay (e.g. /bldc/estimate/* when live estimators run)"),
    "wait_for_subscribers": (0, "start once /bldc/samples has this many subscribers"),
    "wait_timeout_s": (60.0, "give up waiting for subscribers after this long (exit 1)"),
    "settle_s": (1.0, "after the subscribers are matched, wait this long before the first message (a node that "
                      "is still starting up would lose what overflows its queue)"),
    "start_offset_s": (0.0, "skip this much of the bag's start"),
    "loop": (False, "start over at the end"),
    "fast_batch": (100, "rate 0: pause for fast_pause_s after every this many messages"),
    "fast_pause_s": (0.005, "rate 0: the pause (0 = none); consumers slower than the replay lose what overflows "
                            "their queue (1000 samples): use a rate factor for lossless runs into slow nodes"),
}


def _type_class(type_name: str):
    pkg, _, name = type_name.split("/")
    return getattr(importlib.import_module(f"{pkg}.msg"), name)


def _qos(topic: str):
    kind = {topics.SAMPLES: "samples", topics.SPEED_REF: "speed_ref", topics.CLOCK: "clock"}.get(topic)
    if kind is None and topic.startswith(topics.ESTIMATE_PREFIX):
        kind = "estimate"
    return rosqos.qos(kind) if kind else 10


class Replay(Node):
    def __init__(self, **kwargs):
        super().__init__("replay", **kwargs)
        for name, (default, text) in OPTIONS.items():
            rosparams.declare(self, name, default, text)
        opt = {k: self.get_parameter(k).value for k in OPTIONS}
        for k in ("rate", "wait_timeout_s", "start_offset_s", "settle_s", "fast_pause_s"):
            opt[k] = rosparams.to_number(k, opt[k], 1.0)
        for k in ("wait_for_subscribers", "fast_batch"):
            opt[k] = rosparams.to_number(k, opt[k], 1)
        if not opt["bag"]:
            raise ValueError("parameter 'bag' is required (a .mcap file or rosbag2 directory)")
        if opt["rate"] < 0:
            raise ValueError(f"parameter 'rate' must be >= 0 (0 = as fast as possible), got {opt['rate']}")
        self.opt = opt
        self.files = bagmod.bag_files(opt["bag"])  # errors early with a clear message
        self.topic_types = {t: e["type"] for t, e in bagmod.info(opt["bag"])["topics"].items()}
        self.include = [t for t in opt["topics"] if t]
        self.exclude = [t for t in opt["exclude"] if t] + ([topics.CLOCK] if opt["clock"] else [])
        self.pubs = {}
        for topic, type_name in self.topic_types.items():
            if not bagmod._match(topic, self.include, self.exclude):
                continue
            try:
                self.pubs[topic] = self.create_publisher(_type_class(type_name), topic, _qos(topic))
            except (ImportError, AttributeError, ValueError):
                self.get_logger().warning(f"skipping {topic}: message type {type_name} is not installed")
        self.clock_pub = None
        if opt["clock"]:
            from rosgraph_msgs.msg import Clock

            self.clock_pub = self.create_publisher(Clock, topics.CLOCK, rosqos.qos("clock"))
        self.sent = 0
        self.max_lag_s = 0.0
        speed = "max speed" if opt["rate"] == 0 else f"{opt['rate']:g}x"
        self.get_logger().info(f"replaying {opt['bag']} at {speed}: {', '.join(self.pubs) or 'no topics'}"
                               f"{' + /clock' if self.clock_pub else ''}")

    def wait_for_subscribers(self, executor) -> bool:
        n = self.opt["wait_for_subscribers"]
        if n <= 0:
            return True
        pub = self.pubs.get(topics.SAMPLES)
        if pub is None:
            raise ValueError(f"wait_for_subscribers needs {topics.SAMPLES} in the replayed topics")
        deadline = time.monotonic() + self.opt["wait_timeout_s"]
        while rclpy.ok() and pub.get_subscription_count() < n:
            if time.monotonic() > deadline:
                return False
            executor.spin_once(timeout_sec=0.05)
        end = time.monotonic() + self.opt["settle_s"]  # the subscribers' side of discovery, their start-up
        while rclpy.ok() and time.monotonic() < end:
            executor.spin_once(timeout_sec=0.05)
        return rclpy.ok()

    def play_once(self, executor) -> None:
        from rosgraph_msgs.msg import Clock

        from bldc_core.msgconv import stamp_from_ns

        rate = self.opt["rate"]
        t_bag0 = None
        wall0 = time.monotonic()
        last_clock = -1
        last_spin = wall0
        offset_ns = int(self.opt["start_offset_s"] * 1e9)
        batch = 0
        first_ns = None
        for m in bagmod.iter_messages(self.opt["bag"], topics=self.include or None, exclude=self.exclude):
            if first_ns is None:
                first_ns = m.log_time_ns
            if m.log_time_ns - first_ns < offset_ns:
                continue
            pub = self.pubs.get(m.topic)
            if pub is None:
                continue
            if t_bag0 is None:
                t_bag0, wall0 = m.log_time_ns, time.monotonic()
            if rate > 0:
                due = wall0 + (m.log_time_ns - t_bag0) / 1e9 / rate
                now = time.monotonic()
                if due > now:
                    time.sleep(due - now)
                else:
                    self.max_lag_s = max(self.max_lag_s, now - due)
            if not rclpy.ok():
                return
            if self.clock_pub is not None and m.log_time_ns > last_clock:
                self.clock_pub.publish(Clock(clock=stamp_from_ns(m.log_time_ns)))
                last_clock = m.log_time_ns
            pub.publish(m.data)
            self.sent += 1
            if rate == 0:
                batch += 1
                if batch >= self.opt["fast_batch"]:  # yield the CPU briefly so consumers on this machine keep up
                    batch = 0
                    time.sleep(self.opt["fast_pause_s"])
            if time.monotonic() - last_spin > 0.1:
                executor.spin_once(timeout_sec=0.0)
                last_spin = time.monotonic()

    def finish(self) -> None:
        from rclpy.duration import Duration

        for p in self.pubs.values():  # let reliable subscribers fetch the tail
            p.wait_for_all_acked(Duration(seconds=2.0))


def main(args=None) -> int:
    from rclpy.exceptions import ParameterException

    from bldc_core.estimator_node import make_executor

    rclpy.init(args=args)
    try:
        node = Replay()
    except (ValueError, bagmod.BagError, ParameterException) as exc:
        print(f"replay: error: {exc}", file=sys.stderr)
        rclpy.try_shutdown()
        return 2
    executor = make_executor()
    executor.add_node(node)
    rc = 0
    t0 = t1 = None
    try:
        if not node.wait_for_subscribers(executor):
            print(f"replay: error: fewer than {node.opt['wait_for_subscribers']} subscribers on {topics.SAMPLES} "
                  f"after {node.opt['wait_timeout_s']:g} s", file=sys.stderr)
            rc = 1
        else:
            t0 = time.monotonic()
            while rclpy.ok():
                node.play_once(executor)
                if not node.opt["loop"]:
                    break
            t1 = time.monotonic()
            if rclpy.ok():
                node.finish()
    except bagmod.BagError as exc:
        print(f"replay: error: {exc}", file=sys.stderr)
        rc = 1
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if t0 is not None:
            t1 = t1 if t1 is not None else time.monotonic()
            print(f"replay: sent {node.sent} messages in {t1 - t0:.3f} s; max lag {node.max_lag_s * 1e3:.1f} ms",
                  flush=True)
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
    return rc


if __name__ == "__main__":
    sys.exit(main())
