"""`sim_node`: the simulated drive (bldc_sim.stream.SimStream) as a ROS 2 node.

Publishes 1 kHz samples on /bldc/samples (sensor_msgs/JointState, see docs/interfaces.md), paced by
the wall clock with catch-up publishing, or as fast as possible with /clock; listens to
/bldc/speed_ref (std_msgs/Float64, rad/s), which overrides the built-in profile once it arrives.
Parameters: every bldc_core.params field as `section.field`, every Effects field as `effects.field`,
plus OPTIONS below. Values are read at start-up (read-only).
"""

from __future__ import annotations

import dataclasses
import sys
import time

import rclpy
from rclpy.node import Node

from bldc_core import msgconv, rosparams, rosqos, topics
from bldc_core.estimator_node import run
from bldc_core.params import SimParams, params_from_mapping
from bldc_sim.effects import Effects, effects_from_mapping
from bldc_sim.stream import CatchUpPacer, SimStream

OPTIONS = {
    "profile": ("fixed", "speed reference: fixed | random_steps | training | file | none (only /bldc/speed_ref)"),
    "ref_file": ("", "CSV with columns t (s), r (rpm) for profile 'file'"),
    "high_speed": (False, "high-speed ranges of the profiles (training 0-4000 rpm, steps 250-2500 rpm)"),
    "seed": (0, "seed of the profile draws, the initial rotor angle and the sensor noise"),
    "duration_s": (0.0, "length of one profile lap in s; 0 = the profile's own (for 'none': run forever)"),
    "on_end": ("loop", "at the end of the profile: loop (new draw each lap) | stop (node exits) | hold"),
    "realtime": (True, "pace by the wall clock with catch-up publishing; false = as fast as possible + /clock"),
    "real_time_factor": (1.0, "speed-up of the wall-clock pacing; != 1 stamps simulated time and publishes /clock"),
    "max_lag_s": (1.0, "catch-up limit in s: a longer stall drops the older backlog (logged); 0 = never drop"),
    "wait_for_subscribers": (0, "start streaming once this many subscribers are matched (volatile QoS "
                                "drops what is sent before discovery)"),
    "qos": ("reliable", "sample QoS: reliable (depth 1000, the contract) | sensor_data | best_effort_deep"),
    "frame_id": ("sim", "header.frame_id of the samples (the data source)"),
}
SECTIONS = tuple(f.name for f in dataclasses.fields(SimParams))


class SimNode(Node):
    def __init__(self, **kwargs):
        super().__init__("sim_node", **kwargs)
        defaults = SimParams().as_flat_dict()
        rosparams.declare_fields(self, "", SimParams())
        rosparams.declare_fields(self, "effects", Effects())
        for name, (default, text) in OPTIONS.items():
            rosparams.declare(self, name, default, text)
        over = rosparams.user_overrides(self)
        sim_map = {k: (rosparams.to_number(k, v, defaults[k]) if k in defaults else v)
                   for k, v in over.items() if k.split(".")[0] in SECTIONS}
        fx_default = dataclasses.asdict(Effects())
        fx_map = {k[8:]: (rosparams.to_number(k, v, 0.0) if k[8:] in fx_default else v)
                  for k, v in over.items() if k.startswith("effects.")}
        params = params_from_mapping(sim_map)
        effects = effects_from_mapping(fx_map)
        unknown = [k for k in over if not self.has_parameter(k)]
        if unknown:
            raise ValueError(f"unknown parameter {unknown[0]!r}; sim_node options: {', '.join(OPTIONS)}, "
                             f"plus {'/'.join(SECTIONS)}.<field> and effects.<field>")
        opt = {k: self.get_parameter(k).value for k in OPTIONS}
        for k in ("duration_s", "real_time_factor", "max_lag_s", "seed", "wait_for_subscribers"):
            opt[k] = rosparams.to_number(k, opt[k], OPTIONS[k][0])
        self.stream = SimStream(params, effects, opt["seed"], opt["profile"], opt["duration_s"],
                                opt["on_end"], opt["high_speed"], opt["ref_file"] or None)
        self.ts_ns = round(self.stream.ts_s * 1e9)
        self.wall = bool(opt["realtime"]) and opt["real_time_factor"] == 1.0
        factor = opt["real_time_factor"] if opt["realtime"] else 0.0
        self.pacer = CatchUpPacer(self.stream.ts_s, factor, opt["max_lag_s"])
        self.wait_for = opt["wait_for_subscribers"]
        self.frame_id = opt["frame_id"]
        from rosgraph_msgs.msg import Clock
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64

        self.pub = self.create_publisher(JointState, topics.SAMPLES, rosqos.samples_qos(opt["qos"]))
        self.clock_pub = None if self.wall else self.create_publisher(Clock, topics.CLOCK, rosqos.qos("clock"))
        self.create_subscription(Float64, topics.SPEED_REF, self._on_ref, rosqos.qos("speed_ref"))
        self.msg = None
        self.t0_ns = None
        self.done = False
        self.t_cpu = [time.monotonic(), time.process_time(), 0.0, 0.0]
        self.timer = self.create_timer(self.stream.ts_s / (factor or 1.0), self._tick)
        self.get_logger().info(
            f"{'real time' if opt['realtime'] else 'as fast as possible'}, profile {opt['profile']}, "
            f"on_end {opt['on_end']}, qos {opt['qos']}, effects {effects.active() or 'none'}")

    def _on_ref(self, msg):
        try:
            ref = msgconv.msg_to_speed_ref(msg)
        except ValueError as exc:
            self.get_logger().warning(f"ignored speed_ref: {exc}")
            return
        if self.stream.external_ref is None:
            self.get_logger().info(f"speed_ref received ({ref:.3f} rad/s): it replaces the profile from now on")
        self.stream.external_ref = ref

    def _tick(self):
        if self.done:
            return
        if self.t0_ns is None:
            if self.pub.get_subscription_count() < self.wait_for:
                return
            self.t0_ns = self.get_clock().now().nanoseconds if self.wall else 0
            self.pacer.start()
            self.t_cpu = [time.monotonic(), time.process_time(), 0.0, 0.0]
        for _ in range(self.pacer.due() if self.pacer.period else 20):  # unpaced: 20 per tick
            row = self.stream.next()
            if row is None:
                self.done = True
                self.t_cpu[2:] = time.monotonic(), time.process_time()
                return
            k = self.stream.k - 1 + (self.pacer.skipped if self.wall else 0)  # wall stamps skip a dropped stretch
            t_ns = self.t0_ns + k * self.ts_ns
            if self.clock_pub is not None:
                self.clock_pub.publish(clock_msg(t_ns))
            self.msg = msgconv.values_to_msg(t_ns, row[1:], self.frame_id, self.msg)
            self.pub.publish(self.msg)
            self.pacer.mark_sent()

    def summary(self) -> str:
        p, (t0, c0, t1, c1) = self.pacer, self.t_cpu
        if not t1:
            t1, c1 = time.monotonic(), time.process_time()
        return (f"sent {p.sent} samples; max lag {p.max_lag_seen_s * 1e3:.1f} ms; dropped after stalls "
                f"{p.skipped}; streamed {t1 - t0:.3f} s, cpu {c1 - c0:.3f} s")


def clock_msg(t_ns: int):
    from rosgraph_msgs.msg import Clock
    return Clock(clock=msgconv.stamp_from_ns(t_ns))


def _finish(node) -> int:
    if node.done and rclpy.ok():  # let reliable subscribers fetch the tail before exiting
        from rclpy.duration import Duration
        node.pub.wait_for_all_acked(Duration(seconds=2.0))
    node.get_logger().info(node.summary())
    return 0


def main(args=None) -> int:
    return run(SimNode, args, "sim_node", until=lambda n: n.done, finish=_finish)


if __name__ == "__main__":
    sys.exit(main())
