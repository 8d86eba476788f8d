"""UART link to the EVSPIN32G4 (uart_link): CRCs, framing, resync, fuzz, MCP payloads, clock sync,
session safety against the pty board emulator, and the ROS bridge node end to end."""

import json
import math
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from uart_link import crc, mcp
from uart_link import framing as fr
from uart_link.bench import _raw_of, fuzz, match
from uart_link.clock_sync import ClockSync, Stamper
from uart_link.link import LinkConfig, LinkError, Session

# --- CRC and captured frames ---------------------------------------------------------------------

# CRC4_Lookup4 and the first two rows of CRC4_Lookup8 of ST MCSDK 6.x aspep.c
FW_T4 = [0x00, 0x07, 0x0E, 0x09, 0x0B, 0x0C, 0x05, 0x02, 0x01, 0x06, 0x0F, 0x08, 0x0A, 0x0D, 0x04, 0x03]
FW_T8_ROWS = [[0x00, 0x02, 0x04, 0x06, 0x08, 0x0A, 0x0C, 0x0E, 0x07, 0x05, 0x03, 0x01, 0x0F, 0x0D, 0x0B, 0x09],
              [0x07, 0x05, 0x03, 0x01, 0x0F, 0x0D, 0x0B, 0x09, 0x00, 0x02, 0x04, 0x06, 0x08, 0x0A, 0x0C, 0x0E]]
# bytes exchanged by ST's Motor Pilot and a real board (MCSDK 6.1), quoted in a public ST community thread
CAPTURED_NACK = bytes.fromhex("0F0404C0")
CAPTURED_REQUEST = bytes.fromhex("690100B0110019005900591B9900D1059105110BD10A49008900")
CAPTURED_RESPONSE = bytes.fromhex("BA0100500400000000000000000000003C000000190020000000C1BA0B0300")


def test_crc4_tables_match_the_firmware():
    assert crc._T4 == FW_T4
    assert crc._T8[:16] == FW_T8_ROWS[0] and crc._T8[16:32] == FW_T8_ROWS[1]


def test_captured_board_traffic_parses():
    for raw in (CAPTURED_NACK, CAPTURED_REQUEST[:4], CAPTURED_RESPONSE[:4]):
        assert crc.crc4_ok_bytes(*raw)
        assert crc.crc4_seal(int.from_bytes(raw, "little") & 0x0FFFFFFF) == int.from_bytes(raw, "little")
    host = fr.StreamParser(fr.AspepFraming("host", payload_crc=False))  # Motor Pilot runs with DATA_CRC = 0
    frames = host.feed(CAPTURED_NACK + b"\x00\xff" + CAPTURED_RESPONSE)
    assert [f.kind for f in frames] == [fr.NACK, fr.RESPONSE] and host.stats.resyncs == 1
    assert fr.NACK_CODES[fr.nack_code(frames[0].info)] == "BAD_CRC_HEADER"
    ids = [mcp.REG_FAULTS_FLAGS, mcp.REG_SPEED_MEAS, mcp.reg(109, mcp.T32), mcp.REG_SPEED_REF, mcp.REG_HEATS_TEMP,
           mcp.REG_BUS_VOLTAGE, mcp.REG_ENCODER_SPEED, mcp.REG_ENCODER_EL_ANGLE, mcp.REG_STATUS, mcp.REG_CONTROL_MODE]
    board = fr.StreamParser(fr.AspepFraming("board", payload_crc=False), accept={fr.DATA})
    (req,) = board.feed(CAPTURED_REQUEST)
    assert req.payload == mcp.get_registers(ids)  # our encoder produces Motor Pilot's request byte for byte
    status, data = mcp.split_response(frames[1].payload)
    v = mcp.decode_registers(ids, data)
    assert status == mcp.MCP_CMD_OK and v[mcp.REG_FAULTS_FLAGS] == 0x4 and mcp.fault_names(4) == ["UNDER_VOLT"]
    assert (v[mcp.REG_SPEED_REF], v[mcp.REG_HEATS_TEMP], v[mcp.REG_BUS_VOLTAGE]) == (60, 25, 32)
    assert mcp.STATES[v[mcp.REG_STATUS]] == "FAULT_OVER" and v[mcp.REG_CONTROL_MODE] == 3


# --- framing and resync --------------------------------------------------------------------------

def _packets(f, n, rng):
    out = []
    for i in range(n):
        kind = (fr.ASYNC, fr.RESPONSE, fr.NACK)[i % 3]
        payload = rng.bytes(int(rng.integers(1, 130))) if kind != fr.NACK else b""
        out.append((kind, payload, f.encode(kind, payload, fr.nack_info(4) if kind == fr.NACK else 0)))
    return out


def test_frames_survive_garbage_and_any_split():
    rng = np.random.default_rng(1)
    f = fr.AspepFraming("host")
    f.max_payload[fr.ASYNC] = 256
    pk = _packets(f, 60, rng)
    stream = b""
    for i, (_, _, b) in enumerate(pk):
        stream += (rng.bytes(int(rng.integers(1, 40))) if i % 4 == 1 else b"") + b
    for step in (1, 7, 64, len(stream)):
        p = fr.StreamParser(f)
        got = [x for i in range(0, len(stream), step) for x in p.feed(stream[i:i + step])]
        assert [(x.kind, x.payload) for x in got] == [(k, pl) for k, pl, _ in pk]
        assert p.stats.resyncs == 15 and p.stats.crc_errors == 0


def test_flipped_bits_are_counted_and_never_emitted():
    rng = np.random.default_rng(2)
    f = fr.AspepFraming("host")
    good = [f.encode(fr.ASYNC, rng.bytes(131)) for _ in range(200)]
    bad_idx = set(rng.choice(200, 20, replace=False).tolist())
    stream = bytearray()
    for i, b in enumerate(good):
        b = bytearray(b)
        if i in bad_idx:
            for _ in range(int(rng.integers(1, 4))):
                b[int(rng.integers(len(b)))] ^= 1 << int(rng.integers(8))
        stream += b
    p = fr.StreamParser(f)
    got = p.feed(bytes(stream))
    assert len(got) == 180 and all(g.payload == good[i][4:-2] for g, i in zip(got, sorted(set(range(200)) - bad_idx)))
    assert p.stats.errors() == 20  # one error per damaged packet, header or payload


def test_vectorised_scan_agrees_with_the_header_check():
    rng = np.random.default_rng(3)
    buf = bytearray(rng.bytes(200000))
    for direction in ("host", "board"):
        f = fr.AspepFraming(direction)
        for accept in ({fr.ASYNC, fr.RESPONSE, fr.NACK}, {fr.PING, fr.BEACON, fr.DATA}):
            slow = [p for p in range(len(buf) - 3) if f.header(buf, p, accept)]
            assert slow == f.candidates(buf, 0, accept).tolist()


def test_control_fields_roundtrip():
    caps = fr.Capabilities(0, 1, 5, 6, 3)
    assert fr.Capabilities.from_info(caps.info()) == caps and caps.txa_bytes == 192 and caps.rx_bytes == 192
    assert caps.matched(fr.Capabilities(0, 0, 7, 7, 32)) == fr.Capabilities(0, 0, 5, 6, 3)
    assert fr.ping_fields(fr.ping_info(1, 0, 0xBEEF)) == (1, 0, 0xBEEF)
    assert fr.nack_code(fr.nack_info(5)) == 5


def test_fuzz_one_megabyte_publishes_nothing():
    r = fuzz(1.0, seed=11)
    assert r["exception"] is None and r["samples_published"] == 0 and r["bytes"] == 1_000_000
    assert r["resyncs"] > 0  # the parser did see (and reject) the garbage


# --- MCP payloads --------------------------------------------------------------------------------

def test_datalog_layout_roundtrip_and_rejects():
    lay = mcp.DatalogLayout()
    assert lay.buffer_size == 4 + 10 * 12 + 5 + 2
    assert mcp.DatalogLayout.parse_config(lay.config_payload()) == lay
    assert mcp.DatalogLayout.parse_config(lay.off_payload()) is None
    recs = np.arange(60, dtype=np.int16).reshape(10, 6) - 30
    pl = lay.encode(0xFFFFFFF0, recs, (0x00400040, mcp.FAULT_NOW))
    ts, got, mf = lay.decode(pl)
    assert ts == 0xFFFFFFF0 and np.array_equal(got, recs) and mf == (0x00400040, mcp.FAULT_NOW)
    assert lay.decode(pl[:-2] + bytes([0x11, 0])) is None  # wrong mark
    assert lay.decode(pl[:-3]) is None                        # wrong length


def test_scaling_is_exactly_invertible():
    sc = mcp.Scaling()
    raw = np.random.default_rng(4).integers(-32768, 32768, size=(5000, 6)).astype(np.int16)
    si = sc.to_si(raw)
    assert np.all((si[:, 4] >= 0) & (si[:, 4] < 2 * math.pi))
    assert np.array_equal(sc.from_si(si)[0], raw) and np.array_equal(_raw_of(si, sc), raw)
    assert sc.from_si([[1e9, 0, 0, 0, 0, 0]])[1] == 1  # saturation is counted


def test_bench_matching_is_exact_on_repeated_values():
    sent = np.zeros((8, 6), np.int16)
    sent[0, 0], sent[5, 0] = 5, 6
    intact = np.array([True, True, False, True, True, True, True, True])
    m = match(sent, sent[[0, 2, 3, 5, 6]], intact)  # rows 2 and 3 are equal: row 2 was damaged
    assert m.tolist() == [0, 1, 3, 5, 6] and intact[m].all()
    assert match(sent, np.array([[9, 9, 9, 9, 9, 9]], np.int16)).tolist() == [-1]
    assert match(sent, sent[[5, 0]]).tolist() == [5, -2]  # out of order
    sent[2, 1] = 7  # a value that only a damaged packet carried
    assert match(sent, sent[[2]], intact).tolist() == [-3]


# --- clock sync ----------------------------------------------------------------------------------

def test_clock_sync_estimates_drift_and_stamps_stay_monotonic():
    rng = np.random.default_rng(5)
    hz, ppm, d_min = 10000.0, 80.0, 2e6
    sync = ClockSync(hz)
    stamper = Stamper(sync)
    t0 = 1.7e18
    errs, last = [], None
    for pkt in range(3000):  # 30 s of 10-sample packets
        ticks = (pkt * 10 + np.arange(10)) * 10
        true = t0 + ticks * 1e5 * (1 + ppm * 1e-6)
        delay = d_min + rng.exponential(3e6) + (150e6 if rng.random() < 0.01 else 0.0)
        if 1200 <= pkt < 1700:  # 5 s in which every packet is late, growing to 100 ms (a starved sender)
            delay += (pkt - 1200) * 2e5
        sync.update(int(ticks[-1]), int(true[-1] + delay))
        st = stamper.stamps(ticks)
        assert last is None or st[0] > last
        assert np.all(np.diff(st) > 0)
        last = st[-1]
        if pkt > 2200 or 300 < pkt < 1200:
            errs.append(np.abs(st - (true + d_min)).max())
    assert abs(sync.drift_ppm - ppm) < 10
    assert max(errs) < 1.0e6  # < 1 ms from sample instant + d_min after convergence
    sync.reset()
    stamper.rebase()  # a board reset: ticks restart, stamps must not
    sync.update(90, int(t0))  # (an arrival time that would map before the last stamp)
    st = stamper.stamps(np.arange(10) * 10)
    assert st[0] > last


# --- the session against the pty board emulator --------------------------------------------------

@pytest.fixture
def emulator(tmp_path):
    from bldc_sim.stream import SimStream
    from uart_link.emulator import Board, FaultPlan, PtyEmulator

    made = []

    def make(plan=None, duration=15.0, **board_kw):
        link = str(tmp_path / f"board{len(made)}")
        emu = PtyEmulator(Board(SimStream(seed=2, profile="none"), **board_kw), link, plan or FaultPlan(),
                          record=str(tmp_path / f"rec{len(made)}.npz"))
        th = threading.Thread(target=emu.run, args=(duration,), daemon=True)
        th.start()
        for _ in range(100):
            if os.path.exists(link):
                break
            time.sleep(0.02)
        made.append((emu, th))
        return emu, link

    yield make
    for emu, th in made:
        emu.running = False
        th.join(5)


def _wait(cond, timeout):
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if cond():
            return True
        time.sleep(0.02)
    return False


def test_start_needs_a_confirmed_handshake_and_refs_are_limited():
    s = Session(LinkConfig(port="/nonexistent/tty", max_speed_rad_s=50.0, max_accel_rad_s2=100.0))
    s._process_inbox(0.0)
    f = s.start()
    s._process_inbox(0.0)
    with pytest.raises(LinkError, match="handshake"):
        f.result(0)
    assert s.set_speed_ref(1e3) == 50.0 and s.set_speed_ref(-1e3) == -50.0
    with pytest.raises(ValueError):
        s.set_speed_ref(float("nan"))
    s._run, s._ref_t = True, 0.0
    s.set_speed_ref(40.0)
    s._update_ref(0.1)
    assert s._ref_out == pytest.approx(10.0)  # 100 rad/s^2 for 0.1 s


def test_handshake_accepts_a_late_ping_answer():
    s = Session(LinkConfig(port="none"))
    s._begin_handshake(0.0)
    caps = s._hs_caps
    s.feed(s.framing.encode(fr.BEACON, info=caps.info()), 0, 0.0)
    assert s.state == "ping"
    first = s._ping_no
    s._tick(0.5, False)  # no answer in time: a second ping goes out
    assert s._ping_no != first and s.state == "ping"
    board = fr.AspepFraming("board")
    s.feed(board.encode(fr.PING, info=fr.ping_info(1, 0, (first + 7) & 0xFFFF)), 0, 0.6)
    assert s.state == "ping"  # a number we never sent
    s.feed(board.encode(fr.PING, info=fr.ping_info(1, 0, first)), 0, 0.6)  # the answer to the first one
    assert s.state == "setup" and s._queue[0].name == "STOP_MOTOR"  # and setup opens with STOP


def test_session_recovers_from_corruption_and_disconnect(emulator):
    from uart_link.emulator import FaultPlan

    emu, link = emulator(FaultPlan(corrupt_rate=0.03, disconnects=[(2.0, 1.0)], delay_s=0.5, seed=3))
    got = []
    s = Session(LinkConfig(port=link, autostart=True), lambda st, v: got.append((st, v))).start_thread()
    s.set_speed_ref(20.0)
    assert _wait(lambda: s.state == "streaming" and s._run, 5)
    assert _wait(lambda: s.st.link_losses == 1, 5)
    assert not s._run  # link lost -> motor stop commanded, no restart by itself
    assert _wait(lambda: s.state == "streaming" and s.st.reconnects == 2, 5)
    n0 = s.st.samples
    assert _wait(lambda: s.st.samples > n0 + 500, 5)
    s.close()
    emu.running = False
    time.sleep(0.3)
    stamps = np.concatenate([g[0] for g in got])
    assert np.all(np.diff(stamps) > 0)
    injected = emu.inj["corrupt_packets"]
    assert injected > 0 and s.parser.stats.errors() >= injected
    log = np.array(emu.sent_log)
    sent_status = log[:, 2]
    # every published sample comes from an intact packet, and the bridge counted every missing one
    pub = np.concatenate([mcp.Scaling().from_si(g[1])[0] for g in got])
    m = match(log[:, 4:].astype(np.int16), pub, sent_status == 0)
    assert np.all(m >= 0)
    span = (log[m[-1], 0] - log[m[0], 0]) // 10 + 1
    assert s.st.missing_samples == span - len(m)
    ev = [e["event"] for e in s.events]
    assert ev.index("link_lost") < ev.index("stop_commanded")
    cmds = [e[2] for e in emu.board.events if e[1] == "cmd"]
    assert cmds[:2] == ["STOP_MOTOR", "START_MOTOR"] and cmds[2] == "STOP_MOTOR"  # the reconnect opens with STOP
    assert "START_MOTOR" not in cmds[2:]


def test_board_fault_latches_stop_until_acknowledged(emulator):
    from uart_link.emulator import FaultPlan

    emu, link = emulator(FaultPlan(board_faults=[(1.0, 0.05)]))
    s = Session(LinkConfig(port=link, autostart=True)).start_thread()
    assert _wait(lambda: s._run, 5)
    assert _wait(lambda: s._fault, 5)
    assert not s._run and s.stats()["fault_latched"] == ["OVER_CURR"]
    with pytest.raises(LinkError, match="fault"):
        s.start().result(2)
    assert _wait(lambda: emu.board.state == mcp.FAULT_OVER, 2)
    assert s.fault_ack().result(2)[0] == mcp.MCP_CMD_OK and not s._fault
    assert s.start().result(2)[0] == mcp.MCP_CMD_OK and _wait(lambda: emu.board.state == mcp.RUN, 2)
    s.close()
    cmds = [e[2] for e in emu.board.events if e[1] == "cmd"]
    i_fault = next(i for i, e in enumerate(emu.board.events) if e[1] == "fault")
    after = [e[2] for e in emu.board.events[i_fault:] if e[1] == "cmd"]
    assert after[:2] == ["STOP_MOTOR", "START_MOTOR"] or after[0] == "STOP_MOTOR"
    assert cmds[-1] == "STOP_MOTOR"  # clean stop on close
    assert emu.board.layout is None  # datalog switched off on close


def test_stock_firmware_without_payload_crc_is_refused(emulator):
    emu, link = emulator(payload_crc=False)
    s = Session(LinkConfig(port=link)).start_thread()
    assert _wait(lambda: "payload CRC" in s.error, 3)
    assert s.state == "beacon"
    s.close()


# --- the ROS node end to end ---------------------------------------------------------------------

rclpy = pytest.importorskip("rclpy")


def test_bridge_node_streams_stamps_and_stops(tmp_path):
    from diagnostic_msgs.msg import DiagnosticArray
    from sensor_msgs.msg import JointState
    from std_srvs.srv import Trigger

    from bldc_core import msgconv, rosqos, topics

    env = dict(os.environ, ROS_DOMAIN_ID=str(150 + os.getpid() % 80), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
               PYTHONUNBUFFERED="1")
    old = {k: os.environ.get(k) for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE")}
    os.environ.update(ROS_DOMAIN_ID=env["ROS_DOMAIN_ID"], ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    link, rec, stats = str(tmp_path / "board"), str(tmp_path / "emu.npz"), str(tmp_path / "bridge.json")
    emu = subprocess.Popen([sys.executable, "-m", "bldc_core.cli", "board-emulator", "--pty", "--link", link,
                            "--record", rec, "--corrupt-rate", "0.02", "--garbage-rate", "0.02", "--fault-delay", "0.3"],
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    bridge = None
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx)
    try:
        assert emu.stdout.readline().startswith("ready")
        node = rclpy.create_node("uart_test", context=ctx)
        samples, diags = [], []
        node.create_subscription(JointState, topics.SAMPLES, lambda m: samples.append(m), rosqos.qos("samples"))
        node.create_subscription(DiagnosticArray, topics.DIAGNOSTICS, lambda m: diags.append(m), 10)
        cli = node.create_client(Trigger, "/uart_bridge_node/stop")
        bridge = subprocess.Popen([sys.executable, "-m", "uart_bridge_node.node", "--ros-args", "-p", f"port:={link}",
                                   "-p", "autostart:=true", "-p", f"stats_file:={stats}", "-p", "wait_for_subscribers:=1"],
                                  stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
        ex = rclpy.executors.SingleThreadedExecutor(context=ctx)
        ex.add_node(node)
        t_end = time.monotonic() + 30
        while time.monotonic() < t_end and (len(samples) < 3000 or not diags):
            ex.spin_once(timeout_sec=0.05)
        assert len(samples) >= 3000, bridge.stdout.read() if bridge.poll() is not None else "too few samples"
        assert cli.wait_for_service(timeout_sec=5)
        fut = cli.call_async(Trigger.Request())
        ex.spin_until_future_complete(fut, timeout_sec=5)
        res = fut.result()
        assert res.success or "link" in res.message, res.message  # (a loaded machine may drop the link meanwhile)
        bridge.send_signal(signal.SIGINT)
        assert bridge.wait(15) == 0
        emu.send_signal(signal.SIGTERM)
        emu.wait(10)
    finally:
        for p in (bridge, emu):
            if p is not None and p.poll() is None:
                p.kill()
        rclpy.try_shutdown(context=ctx)
        for k, v in old.items():
            os.environ.pop(k) if v is None else os.environ.__setitem__(k, v)
    st = np.array([msgconv.stamp_to_ns(m.header.stamp) for m in samples])
    assert np.all(np.diff(st) > 0) and tuple(samples[0].name) == topics.SAMPLE_FIELDS
    assert samples[0].header.frame_id == "evspin32g4"
    d = np.load(rec)
    pub = _raw_of(np.array([m.position for m in samples]), mcp.Scaling())
    m = match(d["raw"], pub, d["status"] == 0)
    assert np.all(m >= 0)  # every sample equals an intact sent one, in order: nothing corrupted was published
    with open(stats) as f:
        s = json.load(f)["stats"]
    with open(str(tmp_path / "emu.json")) as f:
        inj = json.load(f)["injected"]
    assert inj["corrupt_packets"] > 0 and s["crc_errors"] + s["resyncs"] >= inj["corrupt_packets"]
    keys = {kv.key for kv in diags[-1].status[0].values}
    assert {"crc_errors", "resyncs", "missing_samples", "sample_rate_hz", "board_faults"} <= keys
    with open(str(tmp_path / "emu.json")) as f:
        cmds = [e[2] for e in json.load(f)["events"] if e[1] == "cmd"]
    assert cmds[-1] == "STOP_MOTOR" and "START_MOTOR" in cmds
