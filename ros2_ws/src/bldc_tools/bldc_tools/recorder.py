"""`recorder`: the contract topics -> one standard ROS 2 MCAP file (bldc_tools.bag, docs/recording.md).

Subscribes (raw CDR, no deserialisation) to /bldc/samples, /bldc/speed_ref, /diagnostics, /clock and
every /bldc/estimate/<name> that appears (graph polled each second), plus `topics`. Each message is
written with its receive time (node clock: wall time, or /clock with use_sim_time) as log time.
Chunks close every `flush_interval_s` (or at `chunk_size`), so SIGKILL loses at most that much;
SIGINT/SIGTERM close the file cleanly. Metadata records: `bldc` at start (git revision, versions,
start time, checkpoints, user `metadata`), `bldc_nodes` with the parameters of the drive and estimator
nodes (motor, load, checkpoint, EKF config) once they answer. Publishes its own status on /diagnostics.
"""

from __future__ import annotations

import hashlib
import importlib
import json
import os
import socket
import sys
import time
from datetime import datetime, timezone

from rclpy.node import Node

from bldc_core import rosparams, rosqos, topics

from . import bag as bagmod

FIXED = {topics.SAMPLES: "sensor_msgs/msg/JointState", topics.SPEED_REF: "std_msgs/msg/Float64",
         topics.DIAGNOSTICS: "diagnostic_msgs/msg/DiagnosticArray", topics.CLOCK: "rosgraph_msgs/msg/Clock"}
RECORD_DEPTH = 1000  # subscription history of every recorded topic: 1 s of samples in a stall

OPTIONS = {
    "output": ("", "MCAP file to write; empty = bags/bldc_<UTC date_time>.mcap"),
    "overwrite": (False, "replace an existing file (default: refuse)"),
    "topics": ([""], "extra topics to record besides the contract ones (type from the ROS graph)"),
    "discover_estimates": (True, "record every /bldc/estimate/<name> topic that appears"),
    "chunk_size": (bagmod.DEFAULT_CHUNK_SIZE, "bytes: a chunk is closed when it grows past this"),
    "flush_interval_s": (bagmod.DEFAULT_FLUSH_INTERVAL_S, "s: a chunk is closed this long after its first message "
                         "(what a SIGKILL can lose at most)"),
    "fsync_interval_s": (bagmod.DEFAULT_FSYNC_INTERVAL_S, "s between fsyncs (bounds a power loss); 0 = never"),
    "compression": ("zstd", "chunk compression: zstd | lz4 | none"),
    "metadata": ([""], "extra key=value pairs for the bldc metadata record (e.g. motor=..., load=...)"),
    "query_nodes": (["sim_node", "uart_bridge_node", "icl_estimator_node", "ekf_node"],
                    "nodes whose parameters are stored in the bldc_nodes metadata record"),
    "max_duration_s": (0.0, "stop and close after this many seconds of recording; 0 = until SIGINT/SIGTERM"),
    "status_period_s": (1.0, "s between status messages on /diagnostics; 0 = none"),
}


def _type_class(type_name: str):
    pkg, _, name = type_name.split("/")
    return getattr(importlib.import_module(f"{pkg}.msg"), name)


def default_output() -> str:
    return os.path.join("bags", datetime.now(timezone.utc).strftime("bldc_%Y%m%d_%H%M%S.mcap"))


def checkpoint_info() -> dict:
    """The shipped transformer checkpoints (path, sha256) when icl is installed."""
    out = {}
    try:
        from icl.stream import default_checkpoint
    except ImportError:
        return out
    for kind in ("low", "high"):
        try:
            p = default_checkpoint(kind)
            out[f"icl_{kind}"] = {"path": str(p), "sha256": hashlib.sha256(p.read_bytes()).hexdigest()}
        except (FileNotFoundError, OSError):
            pass
    return out


class Recorder(Node):
    def __init__(self, **kwargs):
        super().__init__("recorder", **kwargs)
        for name, (default, text) in OPTIONS.items():
            rosparams.declare(self, name, default, text)
        opt = {k: self.get_parameter(k).value for k in OPTIONS}
        for k in ("chunk_size",):
            opt[k] = rosparams.to_number(k, opt[k], 1)
        for k in ("flush_interval_s", "fsync_interval_s", "max_duration_s", "status_period_s"):
            opt[k] = rosparams.to_number(k, opt[k], 1.0)
        self.opt = opt
        path = opt["output"] or default_output()
        user_meta = {}
        for item in opt["metadata"]:
            if item:
                if "=" not in item:
                    raise ValueError(f"metadata item {item!r} must look like key=value")
                k, v = item.split("=", 1)
                user_meta[k.strip()] = v.strip()
        for type_name in FIXED.values():  # schema texts ready before the first message arrives
            bagmod.message_definition(type_name)
        self.writer = bagmod.BagWriter(path, chunk_size=opt["chunk_size"], flush_interval_s=opt["flush_interval_s"],
                                       compression=opt["compression"], fsync_interval_s=opt["fsync_interval_s"],
                                       overwrite=opt["overwrite"])
        self.use_sim_time = bool(self.get_parameter("use_sim_time").value)
        from .bag_recording import git_revision, versions

        start = time.time_ns()
        self.writer.add_metadata("bldc", {
            "kind": "recording", "start_time": datetime.now(timezone.utc).isoformat(timespec="milliseconds"),
            "start_time_ns": str(start), "git_revision": git_revision(), "versions": versions(),
            "checkpoints": checkpoint_info(), "host": socket.gethostname(),
            "ros_domain_id": os.environ.get("ROS_DOMAIN_ID", "0"), "clock": "sim" if self.use_sim_time else "system",
            "recorder": {k: opt[k] for k in ("chunk_size", "flush_interval_s", "fsync_interval_s", "compression")},
            **user_meta})
        self.subs = {}
        self.failed = None
        self.stop = False
        self.t_start = time.monotonic()
        for topic, type_name in FIXED.items():
            self._subscribe(topic, type_name)
        self.extra = [t for t in opt["topics"] if t]
        self.queried: dict[str, dict] = {}
        self._pending: dict[str, object] = {}
        self._param_clients: dict[str, object] = {}
        self.create_timer(min(0.05, max(opt["flush_interval_s"] / 2, 0.005)), self._poll)
        self.create_timer(1.0, self._discover)
        self.diag_pub = None
        if opt["status_period_s"] > 0:
            from diagnostic_msgs.msg import DiagnosticArray

            self.diag_pub = self.create_publisher(DiagnosticArray, topics.DIAGNOSTICS, 10)
            self.create_timer(opt["status_period_s"], self._status)
        self._discover()
        self.get_logger().info(f"recording to {path} (chunks <= {opt['chunk_size']} B or {opt['flush_interval_s']} s, "
                               f"{opt['compression']})")

    # --- subscriptions --------------------------------------------------------------------------

    def _qos(self, topic: str):
        kind = {topics.SAMPLES: "samples", topics.SPEED_REF: "speed_ref", topics.CLOCK: "clock"}.get(topic)
        if kind is None and topic.startswith(topics.ESTIMATE_PREFIX):
            kind = "estimate"
        return rosqos.qos(kind or "speed_ref", depth=RECORD_DEPTH)

    def _subscribe(self, topic: str, type_name: str):
        if topic in self.subs:
            return
        try:
            cls = _type_class(type_name)
        except (ImportError, AttributeError, ValueError):
            self.get_logger().warning(f"cannot record {topic}: message type {type_name} is not installed")
            self.subs[topic] = None
            return
        state = {"cid": None}
        writer = self.writer
        clock = self.get_clock()
        sim = self.use_sim_time

        def on_msg(data):
            if self.failed:
                return
            now = clock.now().nanoseconds if sim else time.time_ns()
            try:
                if state["cid"] is None:
                    state["cid"] = writer.add_topic(topic, type_name)
                writer.write(state["cid"], now, data)
            except bagmod.BagError as exc:
                self._fail(exc)

        self.subs[topic] = self.create_subscription(cls, topic, on_msg, self._qos(topic), raw=True)

    def _discover(self):
        if self.opt["max_duration_s"] and time.monotonic() - self.t_start >= self.opt["max_duration_s"]:
            self.stop = True
        for topic, types in self.get_topic_names_and_types():
            if topic in self.subs or not types:
                continue
            if (self.opt["discover_estimates"] and topic.startswith(topics.ESTIMATE_PREFIX)) or topic in self.extra:
                self._subscribe(topic, types[0])
                self.get_logger().info(f"recording {topic} ({types[0]})")
        self._query_nodes()

    def _query_nodes(self):
        from rclpy.parameter_client import AsyncParameterClient

        present = {n for n, _ in self.get_node_names_and_namespaces()}
        for name in self.opt["query_nodes"]:
            if not name or name in self.queried or name in self._pending or name not in present:
                continue
            client = self._param_clients.get(name) or self._param_clients.setdefault(name, AsyncParameterClient(self, name))
            if not client.services_are_ready():
                continue
            self._pending[name] = client

            def got_names(fut, name=name, client=client):
                try:
                    names = list(fut.result().result.names)
                except Exception:  # noqa: BLE001 - node went away: try again later
                    self._pending.pop(name, None)
                    return
                client.get_parameters(names, callback=lambda f, n=names: got_values(f, n))

            def got_values(fut, names, name=name):
                from rclpy.parameter import parameter_value_to_python

                try:
                    values = fut.result().values
                    self.queried[name] = {k: parameter_value_to_python(v) for k, v in zip(names, values)}
                except Exception:  # noqa: BLE001
                    self._pending.pop(name, None)
                    return
                self._pending.pop(name, None)
                try:
                    self.writer.add_metadata("bldc_nodes", {name: json.dumps(self.queried[name], default=str)})
                except bagmod.BagError as exc:
                    self._fail(exc)

            client.list_parameters(callback=got_names)

    # --- writing --------------------------------------------------------------------------------

    def _poll(self):
        if self.failed:
            return
        try:
            self.writer.poll()
        except bagmod.BagError as exc:
            self._fail(exc)

    def _fail(self, exc):
        if not self.failed:
            self.failed = str(exc)
            self.get_logger().error(f"recording stopped: {exc}")
        self.stop = True

    def _status(self):
        from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

        w = self.writer
        st = DiagnosticStatus(level=DiagnosticStatus.ERROR if self.failed else DiagnosticStatus.OK, name="recorder",
                              message=self.failed or f"recording {w.path}", hardware_id=str(w.path))
        st.values = [KeyValue(key="messages", value=str(w.message_count)),
                     KeyValue(key="bytes", value=str(self._size())),
                     KeyValue(key="chunks", value=str(w.chunks_flushed))] + \
                    [KeyValue(key=f"count {t}", value=str(e["count"])) for t, e in w.topics.items()]
        arr = DiagnosticArray(status=[st])
        arr.header.stamp = self.get_clock().now().to_msg()
        self.diag_pub.publish(arr)

    def _size(self) -> int:
        try:
            return os.path.getsize(self.writer.path)
        except OSError:
            return 0

    def close(self) -> str:
        w = self.writer
        if not w.closed:
            if self.failed:
                w.abort()
            else:
                w.close()
        counts = ", ".join(f"{t} {e['count']}" for t, e in w.topics.items()) or "nothing"
        return f"{'aborted' if self.failed else 'closed'} {w.path}: {w.message_count} messages ({counts})"


def _finish(node) -> int:
    try:
        summary = node.close()
    except bagmod.BagError as exc:
        node.failed = node.failed or str(exc)
        summary = f"recorder: error: {exc}"
    print(summary, file=sys.stderr if node.failed else sys.stdout, flush=True)
    if node.failed:
        print(f"recorder: error: {node.failed}", file=sys.stderr)
        return 1
    return 0


def main(args=None) -> int:
    from bldc_core.estimator_node import run

    return run(Recorder, args, "recorder", until=lambda n: n.stop, finish=_finish, errors=(bagmod.BagError,))


if __name__ == "__main__":
    sys.exit(main())
