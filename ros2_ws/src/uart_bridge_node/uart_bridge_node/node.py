"""`uart_bridge_node`: the EVSPIN32G4 drive on a serial port (uart_link.Session) as a ROS 2 node.

Publishes every 1 kHz drive sample on /bldc/samples (sensor_msgs/JointState, docs/interfaces.md),
stamped from the board's sample counter (uart_link.clock_sync), and link health on /diagnostics at
1 Hz; follows /bldc/speed_ref (std_msgs/Float64, rad/s; clamped and slew-limited in the session);
services ~/start, ~/stop, ~/fault_ack (std_srvs/Trigger). Parameters: every uart_link.LinkConfig
field (read-only) plus OPTIONS. The protocol, the safety rules and all assumptions: docs/uart_protocol.md.
"""

from __future__ import annotations

import dataclasses
import json
import sys

from rclpy.node import Node

from bldc_core import msgconv, rosparams, rosqos, topics
from uart_link.link import LinkConfig, Session

OPTIONS = {
    "frame_id": ("evspin32g4", "header.frame_id of the samples (the data source)"),
    "qos": ("reliable", "sample QoS: reliable (depth 1000, the contract) | sensor_data | best_effort_deep"),
    "diagnostics_period_s": (1.0, "period of the /diagnostics status"),
    "stats_file": ("", "write the link counters and events as JSON here on shutdown (benches, CI)"),
    "wait_for_subscribers": (0, "open the port once this many sample subscribers are matched (volatile QoS "
                                "drops what is sent before discovery)"),
}


class UartBridgeNode(Node):
    def __init__(self, **kwargs):
        super().__init__("uart_bridge_node", **kwargs)
        fields = rosparams.declare_fields(self, "", LinkConfig())
        for name, (default, text) in OPTIONS.items():
            rosparams.declare(self, name, default, text)
        unknown = [k for k in rosparams.user_overrides(self) if not self.has_parameter(k)]
        if unknown:
            raise ValueError(f"unknown parameter {unknown[0]!r}; uart_bridge_node options: "
                             f"{', '.join(fields + list(OPTIONS))}")
        base = LinkConfig()
        vals = {}
        for f in dataclasses.fields(LinkConfig):
            v, like = self.get_parameter(f.name).value, getattr(base, f.name)
            vals[f.name] = v if isinstance(like, (bool, str)) else rosparams.to_number(f.name, v, like)
        self.opt = {k: self.get_parameter(k).value for k in OPTIONS}
        cfg = LinkConfig(**vals).validate()
        from diagnostic_msgs.msg import DiagnosticArray
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64
        from std_srvs.srv import Trigger

        self.pub = self.create_publisher(JointState, topics.SAMPLES, rosqos.samples_qos(self.opt["qos"]))
        self.diag_pub = self.create_publisher(DiagnosticArray, topics.DIAGNOSTICS, 10)
        self.create_subscription(Float64, topics.SPEED_REF, self._on_ref, rosqos.qos("speed_ref"))
        for name, call in (("start", "start"), ("stop", "stop"), ("fault_ack", "fault_ack")):
            self.create_service(Trigger, f"~/{name}", lambda req, resp, c=call: self._service(c, resp))
        self.msg = None
        self.session = Session(cfg, self._on_samples)
        self._last = {}
        self.create_timer(float(self.opt["diagnostics_period_s"]), self._diagnostics)
        self._wait = self.create_timer(0.05, self._maybe_start)
        self.get_logger().info(f"{cfg.port} at {cfg.baud} baud, {cfg.sample_rate_hz:g} Hz datalog, payload CRC "
                               f"{'required' if cfg.payload_crc else 'off'}, autostart {cfg.autostart}")

    def _maybe_start(self):
        if self.pub.get_subscription_count() >= int(self.opt["wait_for_subscribers"]):
            self._wait.cancel()
            self.session.start_thread()

    def _on_samples(self, stamps_ns, values):  # the session's I/O thread
        if not self.context.ok():
            return
        frame = self.opt["frame_id"]
        for t, row in zip(stamps_ns.tolist(), values):
            self.msg = msgconv.values_to_msg(t, row, frame, self.msg)
            self.pub.publish(self.msg)

    def _on_ref(self, msg):
        try:
            want = msgconv.msg_to_speed_ref(msg)
        except ValueError as exc:
            self.get_logger().warning(f"ignored speed_ref: {exc}")
            return
        got = self.session.set_speed_ref(want)
        if got != want:
            self.get_logger().warning(f"speed_ref {want:.3f} rad/s clamped to {got:.3f} rad/s",
                                      throttle_duration_sec=5.0)

    def _service(self, call, resp):
        try:
            status, data = getattr(self.session, call)().result(timeout=3.0)
            resp.success = status in (0, None)
            resp.message = data.decode(errors="replace") if status is None else f"MCP status {status}"
        except Exception as exc:  # LinkError, timeout
            resp.success, resp.message = False, str(exc)
        self.get_logger().info(f"{call}: {'ok' if resp.success else 'refused'} {resp.message}")
        return resp

    def _diagnostics(self):
        from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

        level, text, self._last = self.session.health(self._last)
        st = DiagnosticStatus(name="uart_bridge_node: link", hardware_id=self._last["port"], message=text,
                              level=(DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR)[level])
        st.values = [KeyValue(key=k, value=str(v)) for k, v in self._last.items()]
        arr = DiagnosticArray(status=[st])
        arr.header.stamp = self.get_clock().now().to_msg()
        self.diag_pub.publish(arr)

    def destroy_node(self):
        self.session.close()
        s = self.session.stats()
        self.get_logger().info(f"published {s['samples']} samples, missing {s['missing_samples']}, errors "
                               f"{s['errors']} (crc {s['crc_errors']}, resyncs {s['resyncs']}), "
                               f"link losses {s['link_losses']}")
        if self.opt["stats_file"]:
            with open(self.opt["stats_file"], "w") as f:
                json.dump({"stats": s, "events": list(self.session.events)}, f, indent=1)
        return super().destroy_node()


def main(args=None) -> int:
    """Ctrl-C / SIGTERM first stop the motor and the datalog (rclpy still publishes the last samples)."""
    import logging
    import signal

    import rclpy
    from rclpy.exceptions import ParameterException
    from rclpy.signals import SignalHandlerOptions

    from bldc_core.estimator_node import make_executor

    logging.basicConfig(level=logging.INFO, format="[uart_link] %(message)s")
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    stop = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.append(1))
    try:
        node = UartBridgeNode()
    except (ValueError, ParameterException) as exc:
        print(f"uart_bridge_node: error: {exc}", file=sys.stderr)
        rclpy.try_shutdown()
        return 2
    executor = make_executor()
    executor.add_node(node)
    try:
        while rclpy.ok() and not stop:
            executor.spin_once(timeout_sec=0.1)
    finally:
        node.destroy_node()
        executor.shutdown()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
