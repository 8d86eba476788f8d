"""The host side of the link (no rclpy): one I/O thread owns the serial port and runs the session.

    port -> StreamParser -> frames -> { ASYNC datalog -> samples (tick, SI values) -> ClockSync ->
                                          on_samples(stamps_ns, values) ; RESPONSE -> request done }

Session state: closed -> beacon -> ping -> setup -> streaming (docs/uart_protocol.md, "Session").
Requests (MCP commands) go one at a time (ASPEP has one sync transaction in flight); a response
that does not come within `request_timeout_s` is followed by a PING: its answer proves that nothing
older is still in flight, then the request is sent again (all requests used are idempotent), up to
`retries` times; then the link counts as lost.

Safety (all in this file, tested in tests/test_uart.py):
- speed references are clamped to +-max_speed_rad_s and slewed at <= max_accel_rad_s2;
- START is only sent in `streaming`, i.e. after a confirmed beacon + ping handshake, a confirmed
  STOP and a confirmed datalog configuration, and never while a board fault is latched;
- watchdog: no valid packet for `watchdog_s` while streaming = link lost: STOP is written at once
  (best effort), the motor is not restarted after a reconnect unless `restart_after_link_loss`, and
  every reconnect begins with a confirmed STOP;
- a board fault (any FAULTS_FLAGS bit, e.g. OVER_CURR) latches: STOP is sent, START refused until
  fault_ack() and a re-read shows the faults cleared;
- close(): STOP and datalog off, each confirmed or timed out, then the port is closed.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from concurrent.futures import Future
from dataclasses import asdict, dataclass

import numpy as np

from . import framing as fr
from . import mcp
from .clock_sync import ClockSync, Stamper

log = logging.getLogger("uart_link")
RAD_S_PER_RPM = 2.0 * math.pi / 60.0
#: MCI states in which the motor is being driven (start-up sequence included)
RUNNING_STATES = {2, 4, 6, 16, 17, 19}


@dataclass
class LinkConfig:
    port: str = "/dev/ttyACM0"        # serial device (the emulator prints its pty link)
    baud: int = 1843200               # MCSDK / Motor Pilot default for the ASPEP USART (8N1, no flow control)
    payload_crc: bool = True          # require a real payload CRC-16 (DATA_CRC = 1); see docs/uart_protocol.md
    board_hf_hz: float = 10000.0      # board HF task rate = GLOBAL_TIMESTAMP ticks per second
    sample_rate_hz: float = 1000.0    # datalog rate; board_hf_hz / sample_rate_hz must be a whole number
    samples_per_packet: int = 10      # datalog records per ASYNC packet (10 -> 100 packets/s)
    request_timeout_s: float = 0.25   # response timeout of one MCP request
    retries: int = 3                  # re-sends of a request before the link counts as lost
    keepalive_s: float = 0.1          # period of the STATUS + FAULTS_FLAGS poll while streaming
    watchdog_s: float = 0.5           # no valid packet this long while streaming = link lost (this PC stalls 35-180 ms)
    reconnect_s: float = 0.2          # retry period to reopen a vanished port
    beacon_period_s: float = 0.35     # beacon / ping repeat period in the handshake (ASPEP TBEACON)
    max_speed_rad_s: float = 314.159  # |speed reference| limit (3000 rpm)
    max_accel_rad_s2: float = 500.0   # slew-rate limit of the speed reference sent to the board
    ref_period_s: float = 0.02        # at most one speed-reference write per this period
    autostart: bool = False           # start the motor once after the first handshake
    restart_after_link_loss: bool = False  # start again after a reconnect if it was running (default: stay stopped)
    clock_slew: float = 0.05          # max stamp correction per sample, fraction of the sample period
    current_a_per_lsb: float = mcp.Scaling.current_a_per_lsb
    voltage_v_per_lsb: float = mcp.Scaling.voltage_v_per_lsb
    speed_unit_hz: float = mcp.Scaling.speed_unit_hz

    def validate(self) -> "LinkConfig":
        d = self.board_hf_hz / self.sample_rate_hz
        if not (self.sample_rate_hz > 0 and d >= 1 and abs(d - round(d)) < 1e-9 and round(d) <= 256):
            raise ValueError(f"board_hf_hz / sample_rate_hz must be a whole number 1..256, got {d}")
        for k in ("request_timeout_s", "watchdog_s", "keepalive_s", "max_speed_rad_s", "max_accel_rad_s2",
                  "ref_period_s", "reconnect_s", "beacon_period_s"):
            if not getattr(self, k) > 0:
                raise ValueError(f"{k} must be > 0, got {getattr(self, k)}")
        if not 1 <= self.samples_per_packet <= 100:
            raise ValueError(f"samples_per_packet must be 1..100, got {self.samples_per_packet}")
        return self

    @property
    def scaling(self) -> mcp.Scaling:
        return mcp.Scaling(self.current_a_per_lsb, self.voltage_v_per_lsb, self.speed_unit_hz)

    @property
    def layout(self) -> mcp.DatalogLayout:
        return mcp.DatalogLayout(hf_rate=int(round(self.board_hf_hz / self.sample_rate_hz)) - 1,
                                 samples_per_buffer=self.samples_per_packet)


@dataclass
class LinkStats:
    samples: int = 0            # samples handed to on_samples
    packets: int = 0            # datalog packets accepted
    missing_samples: int = 0    # gaps in the board counter between published samples
    duplicates: int = 0         # samples not newer than the last published one (never published)
    bad_records: int = 0        # ASYNC packets with a valid CRC but not of our layout
    ignored_packets: int = 0    # datalog packets before the session is configured
    phase_jumps: int = 0        # counter gaps that are not whole samples (datalog restarted)
    board_resets: int = 0       # board counter went backwards
    requests: int = 0
    timeouts: int = 0
    retries: int = 0
    nacks: int = 0
    failed_requests: int = 0
    link_losses: int = 0
    reconnects: int = 0         # completed handshakes
    port_errors: int = 0
    stops_sent: int = 0
    faults_latched: int = 0
    callback_errors: int = 0


class LinkError(RuntimeError):
    pass


class _Req:
    __slots__ = ("payload", "name", "future", "attempts", "deadline", "stage", "then", "critical")

    def __init__(self, payload, name, then=None, critical=False):
        self.payload, self.name, self.then, self.critical = payload, name, then, critical
        self.future = Future()
        self.attempts, self.deadline, self.stage = 0, 0.0, "queued"


def serial_transport(cfg: LinkConfig):
    import serial

    return serial.Serial(cfg.port, cfg.baud, bytesize=8, parity="N", stopbits=1, timeout=0.005,
                         write_timeout=0.2, exclusive=True)


class Session:
    """on_samples(stamps_ns int64[n], values float64[n, 6]) is called from the I/O thread."""

    def __init__(self, cfg: LinkConfig, on_samples=None, transport=serial_transport, framing_cls=fr.AspepFraming,
                 clock_ns=time.time_ns, monotonic=time.monotonic):
        self.cfg = cfg.validate()
        self.on_samples = on_samples or (lambda stamps, values: None)
        self.transport, self.clock_ns, self.mono = transport, clock_ns, monotonic
        self.framing = framing_cls("host", cfg.payload_crc)
        need = cfg.layout.buffer_size
        self.framing.max_payload[fr.ASYNC] = need
        self.parser = fr.StreamParser(self.framing, accept={fr.ASYNC, fr.RESPONSE, fr.NACK})
        self.layout, self.scaling = cfg.layout, cfg.scaling
        self.decim = self.layout.hf_rate + 1
        self.sync = ClockSync(cfg.board_hf_hz)
        self.stamper = Stamper(self.sync, cfg.clock_slew)
        self.st = LinkStats()
        self.events: deque = deque(maxlen=200)
        self.port = None
        self.state = "closed"
        self.error = ""               # why the link is not streaming (diagnostics)
        self.board = {"state": None, "faults": 0, "fw": ""}
        self.caps = None
        self._inbox: deque = deque()
        self._queue: deque = deque()
        self._out: _Req | None = None
        self._closing = self._closed = False
        self._thread = None
        self._next_open = 0.0
        self._hs_deadline = 0.0
        self._hs_tries = 0
        self._ping_no = 0
        self._ping_until = 0.0
        self._pings_sent: deque = deque(maxlen=16)
        self._data_parity = 0
        self._last_rx = 0.0
        self._last_loop = None
        self._next_keepalive = 0.0
        self._ts32 = None
        self._tick64 = 0
        self._last_pub_tick = None
        self._run = False              # the motor should run (start confirmed and not stopped since)
        self._start_by = None          # deadline for the board state to confirm a START
        self._autostart = cfg.autostart
        self._resume = False
        self._fault = 0                # latched fault bits (current | past); 0 = none
        self._ack_pending = False
        self._ref_target = 0.0
        self._ref_out = 0.0
        self._ref_t = None
        self._ref_next = 0.0
        self._ref_sent_rpm = None
        self._ref_req = None
        self._rate = [0.0, 0, 0.0]     # window start, samples at start, last rate

    # --- public API (any thread) ---------------------------------------------------------------

    def start_thread(self):
        self._thread = threading.Thread(target=self.run, name="uart_link", daemon=True)
        self._thread.start()
        return self

    def run(self):
        try:
            while not self._closed:
                self.loop_once()
        finally:
            self._close_port()

    def close(self, timeout: float = 2.0):
        """Clean stop: STOP and datalog off (each confirmed or timed out), then close the port."""
        self._inbox.append(("close", None))
        if self._thread is not None:
            self._thread.join(timeout)
        self._closed = True

    def start(self) -> Future:
        return self._call("start")

    def stop(self) -> Future:
        return self._call("stop")

    def fault_ack(self) -> Future:
        return self._call("fault_ack")

    def set_speed_ref(self, rad_s: float) -> float:
        """Target speed (mechanical rad/s); returns the value after the magnitude clamp."""
        v = float(rad_s)
        if not math.isfinite(v):
            raise ValueError(f"speed reference must be finite rad/s, got {v}")
        lim = self.cfg.max_speed_rad_s
        v = min(max(v, -lim), lim)
        self._ref_target = v
        return v

    def stats(self) -> dict:
        p = self.parser.stats
        return {
            "state": self.state, "error": self.error, "port": self.cfg.port, **asdict(self.st),
            "frames": p.frames, "bytes_in": p.bytes_in, "crc_errors": p.crc_errors, "resyncs": p.resyncs,
            "skipped_bytes": p.skipped_bytes, "errors": p.errors() + self.st.bad_records,
            "sample_rate_hz": round(self._rate[2], 1), "motor_running": self._run,
            "board_state": mcp.STATES.get(self.board["state"], self.board["state"]),
            "board_faults": mcp.fault_names((self.board["faults"] >> 16) | (self.board["faults"] & 0xFFFF)),
            "fault_latched": mcp.fault_names(self._fault), "board_fw": self.board["fw"],
            "speed_ref_rad_s": round(self._ref_out, 4), "speed_target_rad_s": round(self._ref_target, 4),
            "clock_drift_ppm": round(self.sync.drift_ppm, 3), "stamp_lag_ms": round(self.stamper.lag_ns / 1e6, 4),
            "stamp_bound_ms": round((abs(self.stamper.lag_ns) + self.sync.bound_ns()) / 1e6, 4),
            "data_crc": None if self.caps is None else bool(self.caps.data_crc),
        }

    def health(self, prev: dict | None = None) -> tuple[int, str, dict]:
        """(level 0 OK / 1 WARN / 2 ERROR, message, stats) for /diagnostics; `prev` = the last stats."""
        s, prev = self.stats(), prev or {}
        new_err = s["errors"] - prev.get("errors", 0)
        new_miss = s["missing_samples"] - prev.get("missing_samples", 0)
        if s["fault_latched"]:
            return 2, f"board fault {','.join(s['fault_latched'])} latched: stopped, acknowledge with ~/fault_ack", s
        if s["state"] != "streaming":
            return 2, f"link {s['state']}: {s['error'] or 'connecting'}", s
        if new_err or new_miss:
            return 1, f"{new_err} frame errors, {new_miss} samples missing since the last report", s
        return 0, f"streaming {s['sample_rate_hz']:g} Hz", s

    # --- the I/O loop --------------------------------------------------------------------------

    def _call(self, what) -> Future:
        f = Future()
        self._inbox.append((what, f))
        return f

    def _event(self, what, **kw):
        ev = {"t": round(self.clock_ns() / 1e9, 6), "event": what, **kw}
        self.events.append(ev)
        log.info("%s %s", what, kw or "")

    def loop_once(self):
        now = self.mono()
        stalled = self._last_loop is not None and now - self._last_loop > 0.5 * self.cfg.watchdog_s
        self._last_loop = now
        if self.port is None:
            self._process_inbox(now)
            if self._closing:
                self._closed = True
                return
            if now >= self._next_open:
                self._open(now)
            if self.port is None:
                time.sleep(0.02)
                return
        try:
            data = self.port.read(self.port.in_waiting or 1)
        except Exception as exc:  # pyserial raises SerialException / OSError when the device vanishes
            self._port_lost(f"read failed: {exc}")
            return
        if data:
            self.feed(data, self.clock_ns(), self.mono())
        now = self.mono()
        self._process_inbox(now)
        self._tick(now, stalled)

    def feed(self, data, arrival_ns: int, now: float):
        """Parse received bytes and act on the frames (the I/O loop; tests call it directly)."""
        for f in self.parser.feed(data):
            try:
                self._on_frame(f, arrival_ns, now)
            except (ValueError, IndexError) as exc:  # a well-framed packet with a bad MCP body
                self.st.bad_records += 1
                log.debug("bad packet %r: %s", f, exc)

    def _open(self, now):
        try:
            self.port = self.transport(self.cfg)
        except Exception as exc:
            self.port = None
            self._next_open = now + self.cfg.reconnect_s
            self.error = f"cannot open {self.cfg.port}: {exc}"
            return
        self.parser.reset()
        self.error = "handshake in progress"
        self._event("port_open", port=self.cfg.port)
        self._begin_handshake(now)

    def _close_port(self):
        if self.port is not None:
            try:
                self.port.close()
            except Exception:
                pass
        self.port = None

    def _write(self, data: bytes) -> bool:
        if self.port is None:
            return False
        try:
            self.port.write(data)
            return True
        except Exception as exc:
            self._port_lost(f"write failed: {exc}")
            return False

    def _port_lost(self, why):
        self.st.port_errors += 1
        self._link_lost(why, port_error=True)

    # --- handshake -----------------------------------------------------------------------------

    def _our_caps(self) -> fr.Capabilities:
        txa = -(-self.layout.buffer_size // 64)  # async packets must hold one datalog buffer
        return fr.Capabilities(version=0, data_crc=int(self.cfg.payload_crc), rx_max=7, txs_max=7, txa_max=max(1, txa))

    def _begin_handshake(self, now):
        self.state, self._hs_tries = "beacon", 0
        self.caps = None
        self._send_beacon(self._our_caps(), now)

    def _send_beacon(self, caps, now):
        self._hs_caps = caps
        self.parser.accept = {fr.BEACON, fr.ASYNC, fr.NACK}
        self._hs_deadline = now + self.cfg.beacon_period_s
        self._hs_tries += 1
        self._write(self.framing.encode(fr.BEACON, info=caps.info()))

    def _send_ping(self, now):
        self._ping_no = (self._ping_no + 1) & 0xFFFF
        self._pings_sent.append(self._ping_no)
        self._ping_until = now + 2 * max(self.cfg.request_timeout_s, self.cfg.beacon_period_s)
        self.parser.accept.add(fr.PING)
        self._write(self.framing.encode(fr.PING, info=fr.ping_info(0, 0, self._ping_no)))

    def _on_beacon(self, info, now):
        if self.state != "beacon":
            return
        got = fr.Capabilities.from_info(info)
        if got == self._hs_caps:  # the board accepted these capabilities: it is CONFIGURED
            self.caps = got
            self.framing.payload_crc = bool(got.data_crc)
            self.framing.max_payload[fr.RESPONSE] = got.txs_bytes
            self.framing.max_payload[fr.ASYNC] = min(got.txa_bytes, 8191)
            self.state, self._hs_tries = "ping", 0
            self._pings_sent.clear()
            self._hs_deadline = now + self.cfg.beacon_period_s
            self.parser.accept = {fr.PING, fr.ASYNC, fr.NACK}
            self._send_ping(now)
            return
        if self.cfg.payload_crc and not got.data_crc:
            self.error = ("board firmware announces no payload CRC (DATA_CRC = 0); samples would be unprotected. "
                          "Use firmware with the CRC-16 patch (docs/uart_protocol.md) or payload_crc:=false")
        elif got.txa_bytes < self.layout.buffer_size:
            self.error = f"board async packets hold {got.txa_bytes} B, the datalog needs {self.layout.buffer_size} B"
        else:  # the board lowered some limit: agree to its values (ASPEP connection procedure)
            self._send_beacon(fr.Capabilities(got.version, got.data_crc, got.rx_max, got.txs_max, got.txa_max), now)
            return
        self._event("handshake_refused", reason=self.error)
        self._hs_deadline = now + 2.0  # try again later (the firmware may be reflashed)

    def _on_ping(self, info, now):
        c_bit, n_bit, number = fr.ping_fields(info)
        if self.state == "ping":
            # a slow board may answer an earlier ping of this handshake; once CONNECTED it echoes header
            # byte 1 instead of the number (A10): accept both forms of any ping sent since the beacon
            if not c_bit or not any(number in (n, (n & 0xF) << 4) for n in self._pings_sent):
                return
            self._data_parity = n_bit
            self._enter_setup(now)
        elif self._out is not None and self._out.stage == "pinging":
            # everything the board sent before this answer has arrived: no stale response can follow
            r = self._out
            lost = "response" if n_bit == self._data_parity else "request"
            log.debug("request %s: %s was lost, re-sending", r.name, lost)
            self._data_parity = n_bit
            self._resend(r, now)

    def _enter_setup(self, now):
        self.state = "setup"
        self.error = ""
        self.parser.accept = {fr.ASYNC, fr.RESPONSE, fr.NACK}
        for r in list(self._queue):
            if not r.critical:
                self._queue.remove(r)
                r.future.set_exception(LinkError("link re-established; request dropped"))
        self._request(mcp.command(mcp.STOP_MOTOR), "STOP_MOTOR", self._after_stop, critical=True, front=True)
        self._request(mcp.get_registers([mcp.REG_FW_NAME]), "GET FW_NAME", self._after_fw)
        self._request(mcp.get_registers([mcp.REG_STATUS, mcp.REG_FAULTS_FLAGS]), "GET STATUS", self._after_status)
        self._request(mcp.set_registers([(mcp.REG_ASYNC_UARTA, self.layout.config_payload())]), "SET DATALOG",
                      self._after_datalog, critical=True)

    # --- requests ------------------------------------------------------------------------------

    def _request(self, payload, name, then=None, critical=False, front=False) -> _Req:
        r = _Req(payload, name, then, critical)
        (self._queue.appendleft if front else self._queue.append)(r)
        return r

    def _send_next(self, now):
        if self._out is not None or not self._queue or self.state not in ("setup", "streaming"):
            return
        r = self._queue.popleft()
        self._out = r
        self.st.requests += 1
        self._transmit(r, now)

    def _transmit(self, r, now):
        r.attempts += 1
        r.stage, r.deadline = "sent", now + self.cfg.request_timeout_s
        self._data_parity ^= 1
        if r.name == "STOP_MOTOR":
            self.st.stops_sent += 1
        self._write(self.framing.encode(fr.DATA, r.payload))

    def _resend(self, r, now):
        if r.attempts > self.cfg.retries:
            self._out = None
            self.st.failed_requests += 1
            r.future.set_exception(LinkError(f"{r.name}: no response after {r.attempts} tries"))
            self._link_lost(f"{r.name} unanswered", port_error=False)
            return
        self.st.retries += 1
        self._transmit(r, now)

    def _on_response(self, payload, now):
        r = self._out
        if r is None:
            return  # a late duplicate
        self._out = None
        status, data = mcp.split_response(payload)
        if r.then is not None:
            r.then(status, data)
        if not r.future.done():
            r.future.set_result((status, data))

    def _on_nack(self, info, now):
        self.st.nacks += 1
        r = self._out
        if r is not None and r.stage == "sent":  # the board saw a damaged packet of ours
            self._data_parity ^= 1
            self._resend(r, now)

    def _check_timeouts(self, now):
        r = self._out
        if r is None or now < r.deadline:
            return
        self.st.timeouts += 1
        if r.stage == "pinging":  # the ping went unanswered too: that costs a try
            r.attempts += 1
        if r.attempts > self.cfg.retries:
            self._resend(r, now)  # fails it
            return
        r.stage, r.deadline = "pinging", now + self.cfg.request_timeout_s
        self._send_ping(now)

    # --- request continuations -----------------------------------------------------------------

    def _after_stop(self, status, data):
        self._run = False
        self._event("stop_confirmed", status=mcp.STATUS_NAMES.get(status, status))

    def _after_fw(self, status, data):
        if status == mcp.MCP_CMD_OK:
            self.board["fw"] = mcp.decode_registers([mcp.REG_FW_NAME], data)[mcp.REG_FW_NAME]

    def _after_status(self, status, data):
        if status != mcp.MCP_CMD_OK:
            return
        v = mcp.decode_registers([mcp.REG_STATUS, mcp.REG_FAULTS_FLAGS], data)
        faults = v[mcp.REG_FAULTS_FLAGS] & 0xFFFFFFFF
        if self._ack_pending:
            self._ack_pending = False
            if not faults:
                self._event("fault_cleared", was=mcp.fault_names(self._fault))
                self._fault = 0
        self._board_report(v[mcp.REG_STATUS], faults)

    def _after_datalog(self, status, data):
        if status != mcp.MCP_CMD_OK:
            self.error = f"board refused the datalog configuration: {mcp.STATUS_NAMES.get(status, status)}"
            self._link_lost(self.error, port_error=False)
            return
        self.state = "streaming"
        self.st.reconnects += 1
        self._last_rx = self.mono()
        self._event("streaming", fw=self.board["fw"], data_crc=bool(self.caps.data_crc) if self.caps else None)
        if self._autostart or self._resume:
            self._autostart = self._resume = False
            self._do_start(None)

    # --- board state and safety ----------------------------------------------------------------

    def _board_report(self, state, faults):
        self.board["state"], self.board["faults"] = state, faults
        if self._run:
            if state in RUNNING_STATES:
                self._start_by = None  # START confirmed by the board state
            elif self._start_by is None or self.mono() > self._start_by:
                self._run = False  # the board is not running although we think it is (A8, or it stopped itself)
                self._event("board_not_running", state=mcp.STATES.get(state, state))
        bits = ((faults >> 16) | faults) & 0xFFFF
        if bits and not self._ack_pending and bits & ~self._fault:
            self._fault |= bits
            self.st.faults_latched += 1
            self._event("board_fault", faults=mcp.fault_names(bits), state=mcp.STATES.get(state, state))
            self._safety_stop("board fault " + ",".join(mcp.fault_names(bits)))

    def _safety_stop(self, why):
        self._run = False
        self._resume = False
        self._ref_out = 0.0
        if self.state in ("setup", "streaming") and not any(r.name == "STOP_MOTOR" for r in self._queue):
            self._request(mcp.command(mcp.STOP_MOTOR), "STOP_MOTOR", self._after_stop, critical=True, front=True)
        self._event("stop_commanded", reason=why)

    def _link_lost(self, why, port_error):
        was = self.state
        self.st.link_losses += 1
        self.error = why
        self._resume = (self._run or self._resume) and self.cfg.restart_after_link_loss
        self._run = False
        self._ref_out = 0.0
        if self.port is not None and not port_error and was in ("setup", "streaming"):
            # best effort, right now: the board may still hear us even if it does not answer
            self.st.stops_sent += 1
            try:
                self.port.write(self.framing.encode(fr.DATA, mcp.command(mcp.STOP_MOTOR)))
                self._data_parity ^= 1
            except Exception:
                port_error = True
        self._event("link_lost", reason=why, state=was, stop_written=not port_error and was in ("setup", "streaming"))
        self._event("stop_commanded", reason="link lost")
        reqs = ([self._out] if self._out else []) + list(self._queue)
        self._out = None
        self._queue.clear()
        for r in reqs:
            if not r.future.done():
                r.future.set_exception(LinkError(f"link lost: {why}"))
        if port_error:
            self._close_port()
            self.state = "closed"
            self._next_open = self.mono() + self.cfg.reconnect_s
        else:
            self._begin_handshake(self.mono())

    def _do_start(self, fut):
        def fail(msg):
            if fut is not None:
                fut.set_exception(LinkError(msg))
            self._event("start_refused", reason=msg)

        if self.state != "streaming":
            return fail(f"link not ready ({self.state}): start needs a confirmed handshake")
        if self._fault or self._ack_pending:
            return fail(f"board fault {mcp.fault_names(self._fault)} latched: acknowledge it first")
        if self.board["state"] in (mcp.FAULT_NOW, mcp.FAULT_OVER):
            return fail("board is in a fault state: acknowledge it first")
        self._ref_out, self._ref_sent_rpm = 0.0, 0
        self._request(mcp.set_registers([(mcp.REG_SPEED_REF, 0)]), "SET SPEED_REF")

        def started(status, data):
            if status == mcp.MCP_CMD_OK:
                self._run = True
                self._ref_t = None
                self._start_by = self.mono() + 1.0  # the board state must show it running by then (A8)
                self._event("started")
            else:
                self._event("start_refused", reason=mcp.STATUS_NAMES.get(status, status))

        r = self._request(mcp.command(mcp.START_MOTOR), "START_MOTOR", started)
        if fut is not None:
            r.future.add_done_callback(lambda rf: _chain(rf, fut))

    def _process_inbox(self, now):
        while self._inbox:
            what, fut = self._inbox.popleft()
            if what == "start":
                self._do_start(fut)
            elif what == "stop":
                self._safety_stop("stop requested")
                stop = next((r for r in self._queue if r.name == "STOP_MOTOR"), None)
                if stop is None:
                    fut.set_result((None, b"link down: a confirmed STOP opens every reconnect"))
                else:
                    stop.future.add_done_callback(lambda rf, fut=fut: _chain(rf, fut))
            elif what == "fault_ack":
                if self.state != "streaming":
                    fut.set_exception(LinkError(f"link not ready ({self.state})"))
                    continue
                self._ack_pending = True
                self._request(mcp.command(mcp.FAULT_ACK), "FAULT_ACK")

                def acked(rf, fut=fut):
                    if rf.exception() is None and self._fault:
                        fut.set_exception(LinkError(f"fault {mcp.fault_names(self._fault)} still present"))
                    else:
                        _chain(rf, fut)

                self._request(mcp.get_registers([mcp.REG_STATUS, mcp.REG_FAULTS_FLAGS]), "GET STATUS",
                              self._after_status).future.add_done_callback(acked)
            elif what == "close":
                self._closing = True
                self._close_deadline = now + 1.0
                if self.state in ("setup", "streaming"):
                    self._queue.clear()
                    self._safety_stop("shutdown")
                    self._request(mcp.set_registers([(mcp.REG_ASYNC_UARTA, self.layout.off_payload())]),
                                  "SET DATALOG OFF")

    # --- periodic work -------------------------------------------------------------------------

    def _tick(self, now, stalled):
        if self._closing and (now > self._close_deadline or (self._out is None and not self._queue)
                              or self.state not in ("setup", "streaming")):
            self._closed = True
            return
        if self.state == "beacon" and now >= self._hs_deadline:
            self._send_beacon(self._our_caps(), now)  # (re)start the negotiation from our capabilities
        elif self.state == "ping" and now >= self._hs_deadline:
            if self._hs_tries >= 5:
                self._begin_handshake(now)
            else:
                self._hs_tries += 1
                self._hs_deadline = now + self.cfg.beacon_period_s
                self._send_ping(now)
        if now > self._ping_until and fr.PING in self.parser.accept and self.state != "ping":
            self.parser.accept.discard(fr.PING)
        self._check_timeouts(now)
        if self.state == "streaming":
            if not stalled and now - self._last_rx > self.cfg.watchdog_s:
                self._link_lost(f"no valid packet for {self.cfg.watchdog_s * 1e3:.0f} ms", port_error=False)
                return
            self._update_ref(now)
            if now >= self._next_keepalive and self._out is None and not self._queue:
                self._next_keepalive = now + self.cfg.keepalive_s
                self._request(mcp.get_registers([mcp.REG_STATUS, mcp.REG_FAULTS_FLAGS]), "GET STATUS",
                              self._after_status)
        self._send_next(now)
        if now - self._rate[0] >= 1.0:
            dt = now - self._rate[0]
            self._rate = [now, self.st.samples, (self.st.samples - self._rate[1]) / dt if self._rate[0] else 0.0]

    def _update_ref(self, now):
        if not self._run:
            self._ref_out, self._ref_t = 0.0, now
            return
        dt = 0.0 if self._ref_t is None else min(now - self._ref_t, 0.1)
        self._ref_t = now
        step = self.cfg.max_accel_rad_s2 * dt
        self._ref_out += min(max(self._ref_target - self._ref_out, -step), step)
        rpm = int(round(self._ref_out / RAD_S_PER_RPM))
        if rpm == self._ref_sent_rpm or now < self._ref_next:
            return
        if self._ref_req is not None and not self._ref_req.future.done():
            return
        self._ref_next = now + self.cfg.ref_period_s
        self._ref_sent_rpm = rpm
        self._ref_req = self._request(mcp.set_registers([(mcp.REG_SPEED_REF, rpm)]), "SET SPEED_REF")

    # --- frames --------------------------------------------------------------------------------

    def _on_frame(self, f, arrival_ns, now):
        k = f.kind
        if k == fr.ASYNC:
            if self.state == "streaming":
                self._last_rx = now
                self._on_datalog(f.payload, arrival_ns)
            else:
                self.st.ignored_packets += 1
        elif k == fr.RESPONSE:
            self._last_rx = now
            self._on_response(f.payload, now)
        elif k == fr.BEACON:
            self._on_beacon(f.info, now)
        elif k == fr.PING:
            self._on_ping(f.info, now)
        elif k == fr.NACK:
            self._on_nack(f.info, now)

    def _on_datalog(self, payload, arrival_ns):
        d = self.layout.decode(payload)
        if d is None:
            self.st.bad_records += 1
            return
        ts, recs, mf = d
        n = recs.shape[0]
        if self._ts32 is None:
            tick0 = ts
        else:
            diff = (ts - self._ts32) & 0xFFFFFFFF
            if diff >= 1 << 31:
                back = (1 << 32) - diff
                if back <= 10 * self.cfg.board_hf_hz:  # an old packet: never publish it again
                    self.st.duplicates += n
                    return
                self.st.board_resets += 1  # the counter restarted: new time base, stamps still go forward
                self._event("board_counter_reset", back_ticks=back)
                self.sync.reset()
                self.stamper.rebase()
                self._last_pub_tick = None
                tick0 = ts
            else:
                tick0 = self._tick64 + diff
        self._ts32, self._tick64 = ts, tick0
        ticks = tick0 + self.decim * np.arange(n, dtype=np.int64)
        if self._last_pub_tick is not None:
            keep = ticks > self._last_pub_tick
            if not keep.all():
                self.st.duplicates += int(n - keep.sum())
                ticks, recs = ticks[keep], recs[keep]
                if not ticks.size:
                    return
            gap, rem = divmod(int(ticks[0] - self._last_pub_tick), self.decim)
            if rem:
                self.st.phase_jumps += 1  # datalog restarted on another HF phase
            self.st.missing_samples += gap - 1 if not rem else gap
        self.sync.update(int(ticks[-1]), arrival_ns)
        stamps = self.stamper.stamps(ticks)
        self._last_pub_tick = int(ticks[-1])
        self.st.packets += 1
        self.st.samples += ticks.size
        self._board_report(mf[1], mf[0])
        try:
            self.on_samples(stamps, self.scaling.to_si(recs))
        except Exception:
            self.st.callback_errors += 1
            log.exception("on_samples failed")


def _chain(src: Future, dst: Future):
    if dst.done():
        return
    exc = src.exception()
    if exc is not None:
        dst.set_exception(exc)
    else:
        dst.set_result(src.result())
