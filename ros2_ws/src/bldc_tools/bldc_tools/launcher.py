"""`bldc up --sim|--hw [--record BAG]`: the nodes of bldc_bringup's launch files as separate processes,
for pip-only machines without ros2launch. Same nodes (STACKS mirrors launch/*.launch.py, a test checks
it), same parameter file (config/<stack>.yaml passed to every node as --params-file), a live status
line (rates, latest estimates, errors) and an orderly Ctrl-C: the drive stops first, then the
estimators, the recorder last so it closes its file cleanly (SIGINT, then SIGTERM, then SIGKILL).
"""

from __future__ import annotations

import importlib.util
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path


@dataclass(frozen=True)
class NodeSpec:
    name: str        # node name (section of the YAML)
    package: str     # ROS package (launch: package=)
    executable: str  # console script (launch: executable=)
    module: str      # python -m fallback in this interpreter
    role: str        # drive | estimator | recorder


DRIVES = {"sim": NodeSpec("sim_node", "bldc_sim_node", "sim_node", "bldc_sim_node.node", "drive"),
          "hw": NodeSpec("uart_bridge_node", "uart_bridge_node", "uart_bridge_node", "uart_bridge_node.node", "drive")}
ESTIMATORS = (NodeSpec("icl_estimator_node", "icl_estimator_node", "icl_estimator_node", "icl_estimator_node.node", "estimator"),
              NodeSpec("ekf_node", "ekf_node", "ekf_node", "ekf_node.node", "estimator"))
RECORDER = NodeSpec("recorder", "bldc_tools", "recorder", "bldc_tools.recorder", "recorder")
#: the nodes of launch/<stack>.launch.py (the recorder only with record:=true / --record)
STACKS = {k: (d, *ESTIMATORS, RECORDER) for k, d in DRIVES.items()}
STOP_ORDER = ("drive", "estimator", "recorder")


def installed(spec: NodeSpec) -> bool:
    try:
        return importlib.util.find_spec(spec.module) is not None
    except (ImportError, ValueError):
        return False


def command(spec: NodeSpec) -> list[str]:
    """How to start a node: this interpreter's module if importable, else the ament install's script."""
    if installed(spec):
        return [sys.executable, "-m", spec.module]
    for prefix in [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]:
        exe = Path(prefix) / "lib" / spec.package / spec.executable
        if exe.exists():
            return [str(exe)]
    exe = shutil.which(spec.executable)
    if exe:
        return [exe]
    raise FileNotFoundError(f"{spec.name}: package {spec.package!r} (executable {spec.executable!r}) is not installed")


def yaml_sections(path) -> dict:
    import yaml

    data = yaml.safe_load(Path(path).read_text()) or {}
    return {k.lstrip("/"): (v or {}).get("ros__parameters", {}) for k, v in data.items()}


def _ros_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_ros_value(x) for x in v) + "]"
    return str(v)


@dataclass
class Child:
    spec: NodeSpec
    proc: subprocess.Popen
    log: Path
    started: float = field(default_factory=time.monotonic)

    @property
    def rc(self):
        return self.proc.poll()


class Stack:
    """Processes started in their own sessions (the terminal's Ctrl-C reaches only the launcher)."""

    def __init__(self, log_dir, env=None):
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.env = dict(env or os.environ, PYTHONUNBUFFERED="1")
        self.children: list[Child] = []

    def start(self, spec: NodeSpec, params_file=None, overrides: dict | None = None, nice: int = 0) -> Child:
        args = ["--ros-args"]
        if params_file:
            args += ["--params-file", str(params_file)]
        for k, v in (overrides or {}).items():
            args += ["-p", f"{k}:={_ros_value(v)}"]
        log = self.log_dir / f"{spec.name}.log"
        f = open(log, "w")
        pre = (lambda: os.setpriority(os.PRIO_PROCESS, 0, nice)) if nice else None
        proc = subprocess.Popen(command(spec) + (args if len(args) > 1 else []), stdout=f, stderr=subprocess.STDOUT,
                                env=self.env, start_new_session=True, preexec_fn=pre)
        f.close()
        child = Child(spec, proc, log)
        self.children.append(child)
        return child

    def get(self, role: str) -> list[Child]:
        return [c for c in self.children if c.spec.role == role]

    def stop(self, children, grace_s: float = 8.0) -> None:
        for sig, wait in ((signal.SIGINT, grace_s), (signal.SIGTERM, 3.0), (signal.SIGKILL, 3.0)):
            for c in children:
                if c.rc is None:
                    c.proc.send_signal(sig)
            deadline = time.monotonic() + wait
            while time.monotonic() < deadline and any(c.rc is None for c in children):
                time.sleep(0.05)
            if all(c.rc is not None for c in children):
                return

    def shutdown(self) -> None:
        for role in STOP_ORDER:
            self.stop(self.get(role))

    def last_error(self, child: Child) -> str:
        try:
            lines = child.log.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        errs = [ln for ln in lines if "ERROR" in ln or "error:" in ln or "Traceback" in ln]
        return (errs[-1] if errs else (lines[-1] if lines else "")).strip()[-160:]


class Monitor:
    """An rclpy node in the launcher: counts /bldc/samples (raw), decodes estimates and /diagnostics."""

    def __init__(self):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from sensor_msgs.msg import JointState

        from bldc_core import rosqos, topics
        from bldc_core.estimator_node import make_executor

        self.rclpy = rclpy
        self.topics = topics
        self.ctx = rclpy.context.Context()
        from rclpy.signals import SignalHandlerOptions

        rclpy.init(context=self.ctx, signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node("bldc_up_monitor", context=self.ctx)
        self.ex = make_executor(context=self.ctx)
        self.ex.add_node(self.node)
        self.counts: dict[str, int] = {}
        self.latest: dict[str, float] = {}
        self.enc_rpm = math.nan
        self.recorder = ""
        self.errors: dict[str, str] = {}
        self.t_rate = time.monotonic()
        self.rates: dict[str, float] = {}
        self._last_counts: dict[str, int] = {}
        self.node.create_subscription(JointState, topics.SAMPLES, self._on_sample, rosqos.qos("samples"), raw=True)
        self.node.create_subscription(DiagnosticArray, topics.DIAGNOSTICS, self._on_diag, 10)
        self.subs = {}

    def _on_sample(self, data):
        n = self.counts.get("samples", 0) + 1
        self.counts["samples"] = n
        if n % 100 == 1:
            from rclpy.serialization import deserialize_message
            from sensor_msgs.msg import JointState

            from bldc_core.msgconv import msg_to_sample
            from bldc_core.units import RPM_PER_RAD_S

            try:
                self.enc_rpm = msg_to_sample(deserialize_message(data, JointState)).omega_rad_s * RPM_PER_RAD_S
            except ValueError:
                pass

    def _on_diag(self, msg):
        for st in msg.status:
            level = st.level[0] if isinstance(st.level, (bytes, bytearray)) else int(st.level)
            if st.name == "recorder":
                kv = {v.key: v.value for v in st.values}
                try:
                    mb = int(kv.get("bytes", "0")) / 1e6
                except ValueError:
                    mb = math.nan
                self.recorder = f"rec {mb:.1f} MB {kv.get('messages', '?')} msg" + (f" ERROR {st.message}" if level >= 2 else "")
            elif level >= 2:
                self.errors[st.name] = st.message

    def _discover(self):
        from geometry_msgs.msg import TwistWithCovarianceStamped

        from bldc_core import rosqos
        from bldc_core.units import RPM_PER_RAD_S

        for topic, _ in self.node.get_topic_names_and_types():
            if topic.startswith(self.topics.ESTIMATE_PREFIX) and topic not in self.subs:
                name = topic[len(self.topics.ESTIMATE_PREFIX):]

                def cb(msg, name=name):
                    self.counts[name] = self.counts.get(name, 0) + 1
                    self.latest[name] = msg.twist.twist.angular.z * RPM_PER_RAD_S
                self.subs[topic] = self.node.create_subscription(TwistWithCovarianceStamped, topic, cb, rosqos.qos("estimate"))

    def wait_for_subscribers(self, n: int, timeout_s: float, alive) -> bool:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end and alive():
            if self.node.count_subscribers(self.topics.SAMPLES) >= n:
                return True
            self.spin(0.1)
        return False

    def spin(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.ex.spin_once(timeout_sec=min(0.05, max(0.0, end - time.monotonic())))

    def line(self) -> str:
        now = time.monotonic()
        dt = max(now - self.t_rate, 1e-3)
        for k, n in self.counts.items():
            self.rates[k] = (n - self._last_counts.get(k, 0)) / dt
        self._last_counts = dict(self.counts)
        self.t_rate = now
        self._discover()
        parts = [f"samples {self.rates.get('samples', 0):5.0f} Hz enc {self.enc_rpm:7.1f} rpm"]
        for name in sorted(self.latest):
            parts.append(f"{name} {self.rates.get(name, 0):4.0f} Hz {self.latest[name]:7.1f} rpm")
        if self.recorder:
            parts.append(self.recorder)
        if self.errors:
            parts.append("ERRORS " + "; ".join(f"{k}: {v}" for k, v in self.errors.items()))
        return " | ".join(parts)

    def close(self):
        self.ex.shutdown()
        self.node.destroy_node()
        self.rclpy.try_shutdown(context=self.ctx)


def run_stack(stack_name: str, params_file, record: str | None, log_dir, drive_overrides=None, exit_with_drive=False,
              max_duration_s: float = 0.0, with_ekf: bool = True, status=True, recorder_meta=None, env=None,
              monitor_in_wait=True, settle_s: float = 1.0, nice: int = 0) -> dict:
    """Start the stack, show the status line until Ctrl-C / the drive exits (exit_with_drive) / max_duration_s,
    then stop everything in order. Returns {node: exit code} and the bag path."""
    params_file = Path(params_file)
    sections = yaml_sections(params_file)
    st = Stack(log_dir, env)
    drive = DRIVES[stack_name]
    specs = [s for s in ESTIMATORS if with_ekf or s.name != "ekf_node"]
    notes = []
    for s in list(specs):
        if not installed(s):
            try:
                command(s)
            except FileNotFoundError as exc:
                notes.append(f"note: {exc}; running without it")
                specs.remove(s)
    for n in notes:
        print(n, flush=True)
    monitor = None
    stop_reason = "Ctrl-C"
    interrupted = {"flag": False}

    def on_term(signum, frame):
        interrupted["flag"] = True
    old_term = signal.signal(signal.SIGTERM, on_term)
    tty = sys.stdout.isatty()
    t0 = time.monotonic()
    try:
        if record:
            meta = [f"{k}={v}" for k, v in (recorder_meta or {}).items()]
            base_meta = sections.get("recorder", {}).get("metadata", [])
            over = {"output": str(record), "overwrite": True}
            if meta:
                over["metadata"] = list(base_meta) + meta
            st.start(RECORDER, params_file, over)
        for s in specs:
            st.start(s, params_file, nice=nice)
        monitor = Monitor() if status else None
        n_subs = len(specs) + (1 if record else 0) + (1 if monitor else 0)
        d_over = dict(drive_overrides or {})
        if "wait_for_subscribers" not in d_over and monitor_in_wait:
            d_over["wait_for_subscribers"] = n_subs
        if monitor:
            # Start the drive only once every consumer is up and idle: a volatile reader that is still busy
            # starting (torch import on a loaded machine) can match the writer late and miss the first samples.
            ready = monitor.wait_for_subscribers(n_subs, timeout_s=90.0, alive=lambda: all(c.rc is None for c in st.children))
            if ready:
                monitor.spin(settle_s)
        st.start(drive, params_file, d_over, nice=nice)
        print(f"bldc up --{stack_name}: {', '.join(c.spec.name for c in st.children)}; params {params_file}; "
              f"logs {st.log_dir}" + (f"; recording {record}" if record else "") + "; Ctrl-C stops", flush=True)
        last_print = 0.0
        while True:
            if interrupted["flag"]:
                stop_reason = "SIGTERM"
                break
            if monitor:
                monitor.spin(0.25)
            else:
                time.sleep(0.25)
            dead = [c for c in st.children if c.rc is not None]
            drive_done = [c for c in dead if c.spec.role == "drive"]
            if exit_with_drive and drive_done and drive_done[0].rc == 0:
                stop_reason = "drive finished"
                break
            failed = [c for c in dead if not (c.spec.role == "drive" and c.rc == 0 and exit_with_drive)]
            if failed:
                c = failed[0]
                stop_reason = f"{c.spec.name} exited (rc {c.rc}): {st.last_error(c)}"
                break
            if max_duration_s and time.monotonic() - t0 > max_duration_s:
                stop_reason = "max duration"
                break
            if monitor and time.monotonic() - last_print >= (1.0 if tty else 5.0):
                last_print = time.monotonic()
                line = f"[{time.monotonic() - t0:6.1f} s] " + monitor.line()
                print(("\r" + line[:200].ljust(200)) if tty else line, end="" if tty else "\n", flush=True)
    except KeyboardInterrupt:
        stop_reason = "Ctrl-C"
    finally:
        if tty:
            print()
        if stop_reason == "drive finished":
            if monitor:
                monitor.spin(1.0)   # estimators publish their last estimates, the recorder takes them
            else:
                time.sleep(1.0)
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # a second Ctrl-C must not abort the orderly stop
        try:
            st.shutdown()
        finally:
            signal.signal(signal.SIGINT, signal.default_int_handler)
            signal.signal(signal.SIGTERM, old_term)
            if monitor:
                monitor.close()
    codes = {c.spec.name: c.rc for c in st.children}
    print(f"stopped ({stop_reason}): " + ", ".join(f"{k} rc {v}" for k, v in codes.items()), flush=True)
    return {"codes": codes, "reason": stop_reason, "bag": str(record) if record else None, "logs": str(st.log_dir),
            "notes": notes, "children": st.children}


def cmd_up(args) -> int:
    from bldc_bringup import config_path

    stack = "hw" if args.hw else "sim"
    params = Path(args.params) if args.params else config_path(stack)
    log_dir = Path(args.log_dir or Path("out") / "up" / time.strftime("%Y%m%d_%H%M%S"))
    res = run_stack(stack, params, args.record, log_dir, with_ekf=not args.no_ekf,
                    max_duration_s=args.duration or 0.0, drive_overrides=None, monitor_in_wait=False,
                    nice=getattr(args, "nice", 0) or 0)
    if res["bag"]:
        print(f"bag: {res['bag']}  (bldc bag info {res['bag']}; bldc eval {res['bag']})")
    return 0 if res["reason"] in ("Ctrl-C", "SIGTERM", "max duration", "drive finished") else 1
