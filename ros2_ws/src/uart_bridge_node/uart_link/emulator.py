"""Board emulator: an EVSPIN32G4 running MCSDK firmware, as far as the link can tell (no rclpy).

`Board` is the firmware side of the protocol: the ASPEP performer state machine (IDLE ->
CONFIGURED -> CONNECTED, capability matching, pings with C/N bits, NACKs), the MCP commands and
registers the bridge uses, and the datalog (MCPA) fed by the simulator (bldc_sim.stream.SimStream at
1 kHz, one sample per 10 HF ticks of 10 kHz). `PtyEmulator` puts it behind a pseudo-terminal, paced
by the wall clock (CatchUpPacer), and injects faults: random garbage bytes, flipped bits, dropped
packets, TX stalls, disconnect/reconnect (the pty vanishes and reappears at the same link path, like
a USB-serial adapter being unplugged) and an over-current board fault. It can record every sample
it sent (board counter, scheduled instant, raw values) and every command it received, so a bench
can check the bridge exactly. Emulation simplifications are listed in docs/uart_protocol.md.
"""

from __future__ import annotations

import json
import math
import os
import random
import select
import signal
import time
import tty
from dataclasses import dataclass, field

import numpy as np

from . import framing as fr
from . import mcp

FW_NAME = "bldc-icl board emulator (MCSDK 6 MCP/ASPEP)"


@dataclass
class FaultPlan:
    """Fault injection. Rates are per transmitted packet and start `delay_s` after the datalog is
    first switched on; schedules are (t, duration) in seconds after that moment."""

    corrupt_rate: float = 0.0       # flip 1..3 random bits of a packet
    drop_rate: float = 0.0          # drop a packet entirely
    garbage_rate: float = 0.0       # insert 1..64 random bytes before a packet
    stalls: list = field(default_factory=list)       # TX silent (RX still processed)
    disconnects: list = field(default_factory=list)  # the pty disappears
    board_faults: list = field(default_factory=list)  # over-current for `duration`
    delay_s: float = 1.0
    seed: int = 0


class Board:
    """Firmware side of the link; `receive(bytes, now)` returns packets to send, `step(now)` runs one
    1 ms sample and returns a datalog packet when a buffer is full."""

    def __init__(self, stream, scaling: mcp.Scaling | None = None, hf_hz: float = 10000.0,
                 payload_crc: bool = True, comm_watchdog_s: float = 1.0, tick0: int = 0):
        self.stream, self.scaling = stream, scaling or mcp.Scaling()
        self.hf_hz = hf_hz
        self.ticks_per_sample = int(round(hf_hz * stream.ts_s))
        self.tick = tick0 & 0xFFFFFFFF
        self.caps = fr.Capabilities(version=0, data_crc=int(payload_crc), rx_max=7, txs_max=7, txa_max=32)
        self.framing = fr.AspepFraming("board", payload_crc=False)
        self.parser = fr.StreamParser(self.framing, accept={fr.BEACON, fr.PING})
        self.aspep = "IDLE"
        self.sync_count = 0
        self.last_response = None
        self.state, self.current_faults, self.past_faults = mcp.IDLE, 0, 0
        self.ref_rpm = 0
        self.fault_until = None
        self.layout = None
        self.every = 1
        self._recs, self._rec_ts, self._k = [], 0, 0
        self.comm_watchdog_s, self.last_rx = comm_watchdog_s, None
        self.events = []          # (t_wall, what, detail)
        self.clipped = 0
        self._nack_seen = 0

    def _event(self, what, detail=""):
        self.events.append((time.time(), what, detail))

    # --- receive side ------------------------------------------------------------------------

    def receive(self, data: bytes, now: float) -> list[bytes]:
        out = []
        for f in self.parser.feed(data):
            self.last_rx = now
            if f.kind == fr.BEACON:
                out.append(self._on_beacon(f.info))
            elif f.kind == fr.PING:
                c, n, number = fr.ping_fields(f.info)
                if self.aspep == "IDLE":
                    out.append(self._ping(0, number))
                elif self.aspep == "CONFIGURED":
                    out.append(self._ping(1, number))
                    self.aspep = "CONNECTED"
                    self.parser.accept = {fr.BEACON, fr.PING, fr.DATA}
                    self._event("aspep_connected")
                else:  # CONNECTED: aspep.c echoes header byte 1 (bits 8..15), not the 16-bit number
                    out.append(self._ping(1, ((f.info << 4) >> 8) & 0xFF))
            elif f.kind == fr.DATA and self.aspep == "CONNECTED":
                self.sync_count += 1
                if f.payload:
                    self.last_response = self.framing.encode(fr.RESPONSE, self._mcp(f.payload))
                if self.last_response is not None:  # zero length = send the last response again
                    out.append(self.last_response)
        st = self.parser.stats
        if self.aspep == "CONNECTED" and st.errors() > self._nack_seen:  # a damaged packet: NACK it
            out.append(self.framing.encode(fr.NACK, info=fr.nack_info(5 if st.crc_errors else 4)))
        self._nack_seen = st.errors()
        return out

    def _ping(self, c_bit, number):
        return self.framing.encode(fr.PING, info=fr.ping_info(c_bit, self.sync_count & 1, number))

    def _on_beacon(self, info):
        master = fr.Capabilities.from_info(info)
        mine = self.caps.matched(master)  # aspep.c narrows its own capabilities to the minimum
        self.caps = mine
        ok = (master.data_crc == mine.data_crc and master.rx_max <= mine.rx_max and master.txs_max == mine.txs_max
              and master.txa_max == mine.txa_max and master.version == mine.version)
        if self.aspep == "IDLE":
            self.aspep = "CONFIGURED" if ok else "IDLE"
        else:
            self.aspep = "CONFIGURED" if ok else "IDLE"
            self.parser.accept = {fr.BEACON, fr.PING}
        if ok:
            self.framing.payload_crc = bool(mine.data_crc)
            self.framing.max_payload[fr.DATA] = mine.rx_bytes
        return self.framing.encode(fr.BEACON, info=mine.info())

    # --- MCP ---------------------------------------------------------------------------------

    def _mcp(self, payload: bytes) -> bytes:
        cmd, motor, body = mcp.parse_command(payload)
        try:
            if cmd == mcp.GET_MCP_VERSION:
                return bytes([1, 0, 0, 0, mcp.MCP_CMD_OK])
            if cmd == mcp.SET_DATA_ELEMENT:
                return self._set(body)
            if cmd == mcp.GET_DATA_ELEMENT:
                return self._get(body)
            if cmd == mcp.START_MOTOR:
                return bytes([self._start()])
            if cmd in (mcp.STOP_MOTOR, mcp.STOP_RAMP):
                self._stop("STOP command")
                return bytes([mcp.MCP_CMD_OK])
            if cmd == mcp.FAULT_ACK:
                self._event("cmd", "FAULT_ACK")
                if self.state == mcp.FAULT_OVER:
                    self.state, self.past_faults = mcp.IDLE, 0
                return bytes([mcp.MCP_CMD_OK])
        except (ValueError, IndexError):
            return bytes([0x0A])  # BAD_RAW_FORMAT
        return bytes([mcp.MCP_CMD_UNKNOWN])

    def _start(self):
        self._event("cmd", "START_MOTOR")
        if self.state in (mcp.FAULT_NOW, mcp.FAULT_OVER) or self.current_faults or self.past_faults:
            return mcp.MCP_CMD_NOK
        self.state = mcp.RUN
        self._event("motor", "RUN")
        return mcp.MCP_CMD_OK

    def _stop(self, why):
        self._event("cmd", "STOP_MOTOR") if why == "STOP command" else self._event("watchdog", why)
        if self.state == mcp.RUN:
            self.state = mcp.IDLE
            self._event("motor", f"IDLE ({why})")

    def _set(self, body):
        at, results = 0, []
        while at < len(body):
            rid = int.from_bytes(body[at:at + 2], "little")
            at += 2
            size = mcp.value_size(rid, body, at)
            if at + size > len(body):
                return bytes(results + [0x0A])
            val, _ = mcp.decode_value(rid, body, at)
            at += size
            key = rid & 0xFFF8
            if key == mcp.REG_SPEED_REF & 0xFFF8:
                self.ref_rpm = int(np.int16(val & 0xFFFF if val >= 0 else val))
                self._event("speed_ref", self.ref_rpm)
                results.append(mcp.MCP_CMD_OK)
            elif key == mcp.REG_ASYNC_UARTA & 0xFFF8:
                results.append(self._datalog(val))
            elif key == mcp.REG_CONTROL_MODE & 0xFFF8:
                results.append(mcp.MCP_CMD_OK)
            else:
                results.append(0x05)  # UNKNOWN_REG
        if len(results) == 1 or all(r == mcp.MCP_CMD_OK for r in results):
            return bytes([results[0] if len(results) == 1 else mcp.MCP_CMD_OK])
        return bytes(results + [mcp.MCP_CMD_NOK])

    def _datalog(self, raw):
        try:
            lay = mcp.DatalogLayout.parse_config(raw)
        except ValueError:
            return 0x0A
        if lay is None or lay.mark == 0:
            self.layout, self._recs = None, []
            self._event("datalog", "off")
            return mcp.MCP_CMD_OK
        d = lay.hf_rate + 1
        if d % self.ticks_per_sample or tuple(lay.hf_regs) != mcp.SAMPLE_REGS:
            return 0x0A  # the emulator logs the six sample registers at multiples of 1 ms only
        if 4 + lay.samples_per_buffer * lay.record_bytes + lay.mf_bytes + 2 > self.caps.txa_bytes:
            return 0x09  # NO_TXASYNC_SPACE
        self.layout, self.every, self._recs = lay, d // self.ticks_per_sample, []
        self._event("datalog", f"on: {lay.samples_per_buffer} samples per packet every {d} ticks")
        return mcp.MCP_CMD_OK

    def _reg_value(self, rid):
        key = rid & 0xFFF8
        if key == mcp.REG_STATUS & 0xFFF8:
            return self.state
        if key == mcp.REG_FAULTS_FLAGS & 0xFFF8:
            return (self.current_faults << 16) | self.past_faults
        if key == mcp.REG_SPEED_MEAS & 0xFFF8:
            return int(round(self._omega * 60 / (2 * math.pi)))
        if key == mcp.REG_SPEED_REF & 0xFFF8:
            return self.ref_rpm
        if key == mcp.REG_BUS_VOLTAGE & 0xFFF8:
            return 48
        if key == mcp.REG_HEATS_TEMP & 0xFFF8:
            return 25
        if key == mcp.REG_FW_NAME & 0xFFF8:
            return FW_NAME
        if key == mcp.REG_CONTROL_MODE & 0xFFF8:
            return 3  # speed mode
        raise KeyError(rid)

    def _get(self, body):
        out = b""
        for i in range(0, len(body) - 1, 2):
            rid = int.from_bytes(body[i:i + 2], "little")
            try:
                out += mcp.encode_value(rid, self._reg_value(rid))
            except KeyError:
                return out + bytes([0x05])
        return out + bytes([mcp.MCP_CMD_OK])

    # --- the 1 ms step -----------------------------------------------------------------------

    _omega = 0.0

    def trigger_fault(self, bits=mcp.MC_OVER_CURR, duration_s=0.02, now=None):
        self.current_faults |= bits
        self.past_faults |= bits
        self.state = mcp.FAULT_NOW
        self.fault_until = (now if now is not None else time.monotonic()) + duration_s
        self._event("fault", ",".join(mcp.fault_names(bits)))
        self._event("motor", "FAULT_NOW (PWM off)")

    def skip(self, n: int):
        """n samples that were never computed (the host running the emulator stalled)."""
        self.tick = (self.tick + n * self.ticks_per_sample) & 0xFFFFFFFF
        self._recs = []

    def step(self, now: float):
        """One sample: returns (datalog packet bytes or None, (tick, raw int16[6]) of the sample logged or None)."""
        if self.fault_until is not None and now >= self.fault_until:
            self.current_faults, self.fault_until = 0, None
            if self.state == mcp.FAULT_NOW:
                self.state = mcp.FAULT_OVER
        if (self.state == mcp.RUN and self.comm_watchdog_s > 0 and self.last_rx is not None
                and now - self.last_rx > self.comm_watchdog_s):
            self._stop("comm watchdog")
        self.stream.external_ref = self.ref_rpm * (2 * math.pi / 60) if self.state == mcp.RUN else 0.0
        row = self.stream.next()
        tick = self.tick
        self.tick = (self.tick + self.ticks_per_sample) & 0xFFFFFFFF
        self._omega = row[6]
        lay = self.layout
        if lay is None:
            return None, None
        self._k += 1
        if self._k % self.every:
            return None, None
        raw, sat = self.scaling.from_si([row[1:]])
        self.clipped += sat
        if not self._recs:
            self._rec_ts = tick
        self._recs.append(raw[0])
        logged = (tick, raw[0])
        if len(self._recs) < lay.samples_per_buffer:
            return None, logged
        recs, self._recs = np.array(self._recs), []
        payload = lay.encode(self._rec_ts, recs, ((self.current_faults << 16) | self.past_faults, self.state))
        return self.framing.encode(fr.ASYNC, payload), logged


# --- the pseudo-terminal runner ------------------------------------------------------------------

class PtyEmulator:
    def __init__(self, board: Board, link_path: str, plan: FaultPlan | None = None, clock_ppm: float = 0.0,
                 record: str | None = None):
        self.board, self.link_path, self.plan = board, link_path, plan or FaultPlan()
        self.rng = random.Random(self.plan.seed)
        self.period_s = board.stream.ts_s * (1.0 + clock_ppm * 1e-6)  # the board crystal's error
        self.record = record
        self.master = self.slave = None
        self.pending = bytearray()
        self.inj = {"corrupt_packets": 0, "dropped_packets": 0, "garbage_bursts": 0, "garbage_bytes": 0,
                    "stalled_packets": 0, "disconnected_packets": 0, "overflow_packets": 0}
        self.outages = []  # (kind, start_wall, end_wall)
        self.sent_log = []  # (tick, due_ns, raw...) per sample actually written
        self.stream_t0 = None
        self._pkt_samples = []
        self.running = True

    # pty handling
    def _open_pty(self):
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        os.set_blocking(self.master, False)
        tmp = f"{self.link_path}.tmp{os.getpid()}"
        if os.path.lexists(tmp):
            os.unlink(tmp)
        os.symlink(os.ttyname(self.slave), tmp)
        os.replace(tmp, self.link_path)

    def _close_pty(self):
        for fd in (self.master, self.slave):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self.master = self.slave = None
        self.pending.clear()
        if os.path.lexists(self.link_path):
            os.unlink(self.link_path)

    def _in(self, kind, t_rel):
        for start, dur in getattr(self.plan, kind):
            if start <= t_rel < start + dur:
                return True
        return False

    # status of each sample the board logged (column 2 of the record; columns: tick, scheduled instant,
    # status, instant the emulator actually computed it, six raw values)
    INTACT, CORRUPT, DROPPED, STALLED, OFFLINE, OVERFLOW = range(6)

    def _emit(self, pkt: bytes, samples, now):
        """Send one packet through the fault injector; `samples` = the (tick, due_ns, gen_ns, raw) it carries."""
        t_rel = None if self.stream_t0 is None else now - self.stream_t0
        faults_on = t_rel is not None and t_rel >= self.plan.delay_s
        p = self.plan
        status, data = self.INTACT, None
        if self.master is None or self.board.aspep != "CONNECTED" and samples:
            status = self.OFFLINE  # no pty, or ASPEP not connected: MCPA cannot send (aspep.c)
            self.inj["disconnected_packets"] += 1
        elif t_rel is not None and self._in("stalls", t_rel):
            status = self.STALLED
            self.inj["stalled_packets"] += 1
        elif faults_on and p.drop_rate and self.rng.random() < p.drop_rate:
            status = self.DROPPED
            self.inj["dropped_packets"] += 1
        elif len(self.pending) > 65536:
            status = self.OVERFLOW
            self.inj["overflow_packets"] += 1
        else:
            data = bytearray(pkt)
            if faults_on and p.corrupt_rate and self.rng.random() < p.corrupt_rate:
                for _ in range(self.rng.randint(1, 3)):
                    data[self.rng.randrange(len(data))] ^= 1 << self.rng.randrange(8)
                self.inj["corrupt_packets"] += 1
                status = self.CORRUPT
            if faults_on and p.garbage_rate and self.rng.random() < p.garbage_rate:
                junk = bytes(self.rng.randrange(256) for _ in range(self.rng.randint(1, 64)))
                self.inj["garbage_bursts"] += 1
                self.inj["garbage_bytes"] += len(junk)
                data[:0] = junk
            self.pending += data
        for tick, due, gen, raw in samples:
            self.sent_log.append((tick, due, status, gen, *raw))

    def _flush(self):
        if self.master is None or not self.pending:
            return
        try:
            n = os.write(self.master, self.pending)
            del self.pending[:n]
        except OSError:  # EAGAIN (reader slow) or EIO: keep / drop on the next close
            pass

    def _schedules(self, t_rel, now):
        """Start/end disconnects, stalls and board faults due at t_rel (s after the datalog started)."""
        b, wall = self.board, time.time_ns()
        for i, (s, d) in enumerate(self.plan.disconnects):
            if self._disc[i] == 0 and t_rel >= s:
                self._disc[i] = 1
                self._close_pty()
                self.outages.append(["disconnect", wall, None])
                self._disc_idx[i] = len(self.outages) - 1
                b._event("disconnect", f"{d} s")
            elif self._disc[i] == 1 and t_rel >= s + d:
                self._disc[i] = 2
                self._open_pty()
                b.parser.reset()
                self.outages[self._disc_idx[i]][2] = wall
                b._event("reconnect", os.ttyname(self.slave))
        for i, (s, d) in enumerate(self.plan.stalls):
            if self._stall[i] == 0 and t_rel >= s:
                self._stall[i] = 1
                self.outages.append(["stall", wall, None])
                self._stall_idx[i] = len(self.outages) - 1
                b._event("stall", f"{d} s")
            elif self._stall[i] == 1 and t_rel >= s + d:
                self._stall[i] = 2
                self.outages[self._stall_idx[i]][2] = wall
        for i, (s, d) in enumerate(self.plan.board_faults):
            if self._fault[i] == 0 and t_rel >= s:
                self._fault[i] = 1
                b.trigger_fault(mcp.MC_OVER_CURR, d, now)
                self.outages.append(["board_fault", wall, wall + int(d * 1e9)])

    def run(self, duration_s: float = 0.0):
        from bldc_sim.stream import CatchUpPacer

        b, p = self.board, self.plan
        self._disc, self._disc_idx = [0] * len(p.disconnects), [0] * len(p.disconnects)
        self._stall, self._stall_idx = [0] * len(p.stalls), [0] * len(p.stalls)
        self._fault = [0] * len(p.board_faults)
        self._open_pty()
        print(f"ready {self.link_path} -> {os.ttyname(self.slave)}", flush=True)
        # a real board is never late; an emulator starved of CPU is: beyond 0.25 s it drops the backlog
        # (counted as skipped_samples, the board counter runs on) instead of sending stale samples
        pacer = CatchUpPacer(self.period_s, 1.0, max_lag_s=0.25)
        pacer.start()
        mono0, real0 = pacer.t0, time.time_ns()
        t_end = mono0 + duration_s if duration_s > 0 else math.inf
        while self.running and time.monotonic() < t_end:
            now = time.monotonic()
            if self.stream_t0 is None and b.layout is not None:
                self.stream_t0 = now
                self.stream_t0_wall = time.time_ns()
                # re-anchor the schedule when the datalog starts: whatever start-up lag the emulator
                # process had is not part of the board's clock
                b.skip(max(0, pacer.due() - 1))
                pacer = CatchUpPacer(self.period_s, 1.0, max_lag_s=0.25)
                pacer.start()
                mono0, real0 = pacer.t0, time.time_ns()
            if self.stream_t0 is not None:
                self._schedules(now - self.stream_t0, now)
            skipped = pacer.skipped
            due = pacer.due()
            if pacer.skipped != skipped:  # the emulator fell > 1 s behind: the board's counter runs on
                b.skip(pacer.skipped - skipped)
                self.inj["skipped_samples"] = self.inj.get("skipped_samples", 0) + pacer.skipped - skipped
            for _ in range(min(due, 20)):  # bounded: the UART is serviced at least every ~20 samples
                due_ns = real0 + int(round((pacer.t0 - mono0 + pacer.sent * pacer.period) * 1e9))
                pkt, logged = b.step(now)
                pacer.mark_sent()
                if logged is not None:
                    self._pkt_samples.append((logged[0], due_ns, time.time_ns(), logged[1].tolist()))
                if pkt is not None:
                    self._emit(pkt, self._pkt_samples, now)
                    self._pkt_samples = []
            wait = max(0.0, min(pacer.wait_s(), 0.005))
            if self.master is None:
                time.sleep(wait)
                continue
            try:
                r, _, _ = select.select([self.master], [self.master] if self.pending else [], [], wait)
            except (OSError, ValueError):
                r = []
            if r:
                try:
                    data = os.read(self.master, 65536)
                except OSError:
                    data = b""
                if data:
                    t = time.monotonic()
                    for pkt in b.receive(data, t):
                        self._emit(pkt, (), t)
            self._flush()
        self._close_pty()
        self.save()

    def save(self):
        if not self.record:
            return
        log = np.array(self.sent_log, dtype=np.int64).reshape(-1, 10)
        np.savez(self.record, tick=log[:, 0], due_ns=log[:, 1], status=log[:, 2].astype(np.int8),
                 gen_ns=log[:, 3], raw=log[:, 4:].astype(np.int16))
        with open(os.path.splitext(self.record)[0] + ".json", "w") as f:
            json.dump({"injected": self.inj, "outages": self.outages, "events": self.board.events,
                       "clipped_values": self.board.clipped, "samples_logged": int(log.shape[0]),
                       "stream_t0_wall_ns": getattr(self, "stream_t0_wall", None)}, f)


def parse_schedule(items, what) -> list:
    """['5:2', '12:0.5'] -> [(5.0, 2.0), (12.0, 0.5)] (start s after the datalog starts : duration s)."""
    out = []
    for it in items or []:
        try:
            a, b = it.split(":") if ":" in it else (it, "0.02")
            out.append((float(a), float(b)))
        except ValueError:
            raise ValueError(f"{what} {it!r} must look like START_S:DURATION_S") from None
    return out


def main_emulator(args) -> int:
    from bldc_sim.stream import SimStream

    plan = FaultPlan(corrupt_rate=args.corrupt_rate, drop_rate=args.drop_rate, garbage_rate=args.garbage_rate,
                     stalls=parse_schedule(args.stall, "--stall"),
                     disconnects=parse_schedule(args.disconnect, "--disconnect"),
                     board_faults=parse_schedule(args.fault, "--fault"), delay_s=args.fault_delay, seed=args.seed)
    stream = SimStream(seed=args.seed, profile="none")
    board = Board(stream, payload_crc=not args.no_payload_crc, comm_watchdog_s=args.comm_watchdog,
                  tick0=args.tick0)
    emu = PtyEmulator(board, args.link, plan, args.clock_ppm, args.record)

    def stop(*_):
        emu.running = False

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    emu.run(args.duration)
    return 0
