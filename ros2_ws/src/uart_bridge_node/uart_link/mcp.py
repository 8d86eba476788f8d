"""ST Motor Control Protocol (MCP, MCSDK 6.x) payloads: commands, registers, the datalog (no rclpy).

A command is a DATA packet whose payload starts with a little-endian u16 = command id | motor
(motor 1 = 1); the board answers with a RESPONSE whose last byte is the MCP status. Register ids are
u16: element id << 6 | type << 3 | motor. Values are little-endian, sized by type (8/16/32-bit,
NUL-terminated string, raw = u16 size + bytes). Datalog ("MCPA", register ASYNC_UARTA, raw) streams
ASYNC packets: u32 board timestamp (HF-task counter), HF records of 16-bit values, MF values, a mark
byte and an async id 0. Sources and every assumption: docs/uart_protocol.md.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

import numpy as np

MOTOR1 = 1

# commands (mcp.h)
GET_MCP_VERSION, SET_DATA_ELEMENT, GET_DATA_ELEMENT = 0x00, 0x08, 0x10
START_MOTOR, STOP_MOTOR, STOP_RAMP, START_STOP, FAULT_ACK = 0x18, 0x20, 0x28, 0x30, 0x38
COMMAND_NAMES = {GET_MCP_VERSION: "GET_MCP_VERSION", SET_DATA_ELEMENT: "SET_DATA_ELEMENT",
                 GET_DATA_ELEMENT: "GET_DATA_ELEMENT", START_MOTOR: "START_MOTOR", STOP_MOTOR: "STOP_MOTOR",
                 STOP_RAMP: "STOP_RAMP", START_STOP: "START_STOP", FAULT_ACK: "FAULT_ACK"}

# MCP status codes (mcp.h)
MCP_CMD_OK, MCP_CMD_NOK, MCP_CMD_UNKNOWN = 0x00, 0x01, 0x02
STATUS_NAMES = {0x00: "OK", 0x01: "NOK", 0x02: "CMD_UNKNOWN", 0x03: "DATAID_UNKNOWN", 0x04: "RO_REG",
                0x05: "UNKNOWN_REG", 0x06: "STRING_FORMAT", 0x07: "BAD_DATA_TYPE", 0x08: "NO_TXSYNC_SPACE",
                0x09: "NO_TXASYNC_SPACE", 0x0A: "BAD_RAW_FORMAT", 0x0B: "WO_REG"}

# register types and ids (register_interface.h)
T8, T16, T32, TSTR, TRAW = 1 << 3, 2 << 3, 3 << 3, 4 << 3, 5 << 3


def reg(element: int, typ: int, motor: int = MOTOR1) -> int:
    return (element << 6) | typ | motor


REG_STATUS = reg(1, T8)
REG_CONTROL_MODE = reg(2, T8)
REG_BUS_VOLTAGE = reg(22, T16)
REG_HEATS_TEMP = reg(23, T16)
REG_I_ALPHA_MEAS = reg(33, T16)
REG_I_BETA_MEAS = reg(34, T16)
REG_V_ALPHA = reg(41, T16)
REG_V_BETA = reg(42, T16)
REG_ENCODER_EL_ANGLE = reg(43, T16)
REG_ENCODER_SPEED = reg(44, T16)
REG_FAULTS_FLAGS = reg(0, T32)
REG_SPEED_MEAS = reg(1, T32)
REG_SPEED_REF = reg(2, T32)
REG_FW_NAME = reg(0, TSTR, 0)
REG_ASYNC_UARTA = reg(20, TRAW)

#: HF datalog registers, in the order of topics.SAMPLE_FIELDS (v_alpha v_beta i_alpha i_beta theta_e omega)
SAMPLE_REGS = (REG_V_ALPHA, REG_V_BETA, REG_I_ALPHA_MEAS, REG_I_BETA_MEAS, REG_ENCODER_EL_ANGLE, REG_ENCODER_SPEED)
#: MF registers logged once per datalog buffer (MFRate 254): faults and state ride along with the data
MF_REGS = (REG_FAULTS_FLAGS, REG_STATUS)

# MCI_State_t (mc_type.h)
STATES = {0: "IDLE", 2: "ALIGNMENT", 4: "START", 6: "RUN", 8: "STOP", 10: "FAULT_NOW", 11: "FAULT_OVER",
          12: "ICLWAIT", 16: "CHARGE_BOOT_CAP", 17: "OFFSET_CALIB", 19: "SWITCH_OVER", 20: "WAIT_STOP_MOTOR"}
IDLE, RUN, FAULT_NOW, FAULT_OVER = 0, 6, 10, 11

# fault bits (mc_type.h); MC_REG_FAULTS_FLAGS = current faults << 16 | past (occurred) faults
FAULTS = {0x0001: "DURATION", 0x0002: "OVER_VOLT", 0x0004: "UNDER_VOLT", 0x0008: "OVER_TEMP", 0x0010: "START_UP",
          0x0020: "SPEED_FDBK", 0x0040: "OVER_CURR", 0x0080: "SW_ERROR", 0x0100: "SAMPLEFAULT",
          0x0200: "OVERCURR_SW", 0x0400: "DP_FAULT"}
MC_OVER_CURR, MC_OVERCURR_SW = 0x0040, 0x0200


def fault_names(bits16: int) -> list[str]:
    return [name for b, name in FAULTS.items() if bits16 & b] + ([f"0x{bits16 & ~sum(FAULTS):04x}"]
                                                                  if bits16 & ~sum(FAULTS) & 0xFFFF else [])


class McpError(RuntimeError):
    def __init__(self, command: int, status: int):
        self.command, self.status = command, status
        super().__init__(f"{COMMAND_NAMES.get(command, hex(command))} answered "
                         f"{STATUS_NAMES.get(status, hex(status))}")


def value_size(reg_id: int, data: bytes = b"", at: int = 0) -> int:
    t = reg_id & 0x38
    if t == T8:
        return 1
    if t == T16:
        return 2
    if t == T32:
        return 4
    if t == TSTR:
        end = data.find(b"\0", at)
        return (end - at + 1) if end >= 0 else len(data) - at
    if t == TRAW:
        return 2 + int.from_bytes(data[at:at + 2], "little") if len(data) >= at + 2 else len(data) - at
    raise ValueError(f"register 0x{reg_id:04x} has no data type")


def command(cmd: int, payload: bytes = b"", motor: int = MOTOR1) -> bytes:
    return struct.pack("<H", cmd | motor) + payload


def parse_command(payload: bytes) -> tuple[int, int, bytes]:
    """(command, motor, rest) of a DATA payload (the board side)."""
    if len(payload) < 2:
        raise ValueError("MCP command shorter than its 2-byte header")
    h = int.from_bytes(payload[:2], "little")
    return h & 0xFFF8, h & 0x7, payload[2:]


def encode_value(reg_id: int, value) -> bytes:
    t = reg_id & 0x38
    if t == T8:
        return struct.pack("<B", int(value) & 0xFF)
    if t == T16:
        return struct.pack("<h" if int(value) < 0 else "<H", int(value))
    if t == T32:
        return struct.pack("<i" if int(value) < 0 else "<I", int(value))
    if t == TSTR:
        return str(value).encode() + b"\0"
    if t == TRAW:
        raw = bytes(value)
        return struct.pack("<H", len(raw)) + raw
    raise ValueError(f"register 0x{reg_id:04x} has no data type")


def decode_value(reg_id: int, data: bytes, at: int = 0):
    t = reg_id & 0x38
    n = value_size(reg_id, data, at)
    raw = data[at:at + n]
    if len(raw) < n or n <= 0:
        raise ValueError(f"response too short for register 0x{reg_id:04x}")
    if t == T8:
        return raw[0], n
    if t == T16:
        return int.from_bytes(raw, "little", signed=True), n
    if t == T32:
        return int.from_bytes(raw, "little", signed=True), n
    if t == TSTR:
        return raw.rstrip(b"\0").decode(errors="replace"), n
    return raw[2:], n


def set_registers(items) -> bytes:
    """SET_DATA_ELEMENT payload for [(reg_id, value), ...]."""
    return command(SET_DATA_ELEMENT, b"".join(struct.pack("<H", r) + encode_value(r, v) for r, v in items))


def get_registers(reg_ids) -> bytes:
    return command(GET_DATA_ELEMENT, b"".join(struct.pack("<H", r) for r in reg_ids))


def split_response(payload: bytes) -> tuple[int, bytes]:
    """(MCP status, data) of a RESPONSE payload: the status is the last byte."""
    if not payload:
        raise ValueError("empty MCP response")
    return payload[-1], payload[:-1]


def decode_registers(reg_ids, data: bytes) -> dict:
    out, at = {}, 0
    for r in reg_ids:
        out[r], n = decode_value(r, data, at)
        at += n
    return out


# --- datalog (MCPA) ------------------------------------------------------------------------------

@dataclass(frozen=True)
class DatalogLayout:
    """What the bridge asks the board to log, and how the ASYNC packets look.

    hf_rate: the board logs one HF record every hf_rate + 1 HF-task periods (MCPA HFRate);
    samples_per_buffer: records per ASYNC packet (chosen through buffSize, see buffer_size);
    mark: non-zero tag written at the end of every packet (0 switches the log off)."""

    hf_regs: tuple = SAMPLE_REGS
    mf_regs: tuple = MF_REGS
    hf_rate: int = 9
    samples_per_buffer: int = 10
    mark: int = 0x5A

    @property
    def record_bytes(self) -> int:
        return 2 * len(self.hf_regs)

    @property
    def mf_bytes(self) -> int:
        return sum(value_size(r) for r in self.mf_regs)

    @property
    def buffer_size(self) -> int:
        """buffSize so MCPA sends exactly samples_per_buffer records per packet: 4 (timestamp) + records
        + MF values + mark + async id (mcpa.c: a record is added while index <= buffSize - logSize - 2)."""
        return 4 + self.samples_per_buffer * self.record_bytes + self.mf_bytes + 2

    def config_payload(self) -> bytes:
        """Raw value of ASYNC_UARTA: buffSize u16, HFRate u8, HFNum u8, MFRate u8 (254: once per buffer),
        MFNum u8, the register ids, then the mark."""
        ids = b"".join(struct.pack("<H", r) for r in (*self.hf_regs, *self.mf_regs))
        return struct.pack("<HBBBB", self.buffer_size, self.hf_rate, len(self.hf_regs), 254, len(self.mf_regs)) \
            + ids + bytes([self.mark])

    def off_payload(self) -> bytes:
        return struct.pack("<HBBBB", 0, 0, 0, 0, 0) + b"\0"

    @classmethod
    def parse_config(cls, raw: bytes) -> "DatalogLayout | None":
        """The board side: None = switch off."""
        if len(raw) < 7:
            raise ValueError("datalog config too short")
        size, hf_rate, hf_num, mf_rate, mf_num = struct.unpack_from("<HBBBB", raw)
        if size == 0:
            return None
        need = 6 + 2 * (hf_num + mf_num) + 1
        if len(raw) < need or mf_rate != 254:
            raise ValueError("datalog config malformed or MF rate other than 254 (once per buffer)")
        ids = struct.unpack_from(f"<{hf_num + mf_num}H", raw, 6)
        lay = cls(tuple(ids[:hf_num]), tuple(ids[hf_num:]), hf_rate, 1, raw[need - 1])
        per = size - 4 - lay.mf_bytes - 2
        if per <= 0 or per % lay.record_bytes:
            raise ValueError(f"datalog buffer size {size} does not hold whole records")
        return cls(lay.hf_regs, lay.mf_regs, hf_rate, per // lay.record_bytes, lay.mark)

    def encode(self, timestamp: int, records: np.ndarray, mf_values) -> bytes:
        """The board side: one ASYNC payload."""
        mf = b"".join(encode_value(r, v) for r, v in zip(self.mf_regs, mf_values))
        return struct.pack("<I", timestamp & 0xFFFFFFFF) + records.astype("<i2").tobytes() + mf + bytes([self.mark, 0])

    def decode(self, payload: bytes):
        """(timestamp u32, records int16 [n, hf], mf values tuple) or None when the payload is not a
        record of this layout (wrong length / mark / async id): such packets are never published."""
        n_rec, rem = divmod(len(payload) - 4 - self.mf_bytes - 2, self.record_bytes)
        if rem or not (1 <= n_rec <= self.samples_per_buffer) or payload[-2] != self.mark or payload[-1] != 0:
            return None
        ts = int.from_bytes(payload[:4], "little")
        end = 4 + n_rec * self.record_bytes
        recs = np.frombuffer(payload, dtype="<i2", count=n_rec * len(self.hf_regs), offset=4).reshape(n_rec, -1)
        mf, at = [], end
        for r in self.mf_regs:
            v, k = decode_value(r, payload, at)
            mf.append(v & 0xFFFFFFFF if (r & 0x38) == T32 else v)
            at += k
        return ts, recs, tuple(mf)


@dataclass(frozen=True)
class Scaling:
    """Board units -> SI. MCSDK logs 16-bit fixed point: currents in s16A (A = digit * current_a_per_lsb,
    i.e. 1 / CURRENT_CONV_FACTOR of the generated firmware), voltages in s16V (full scale assumed =
    Vbus/sqrt(3) at 48 V), the encoder angle in s16degree (65536 = one electrical turn) and the speed in
    SPEED_UNIT (MCSDK 6 default U_01HZ: 0.1 Hz mechanical). Set them from the board's firmware."""

    current_a_per_lsb: float = 1.0 / 2000.0
    voltage_v_per_lsb: float = 48.0 / math.sqrt(3.0) / 32768.0
    speed_unit_hz: float = 0.1

    def to_si(self, recs: np.ndarray) -> np.ndarray:
        """int16 [n, 6] records (SAMPLE_REGS order) -> float64 [n, 6] in SAMPLE_FIELDS order and SI."""
        r = recs.astype(np.float64)
        out = np.empty_like(r)
        out[:, 0:2] = r[:, 0:2] * self.voltage_v_per_lsb
        out[:, 2:4] = r[:, 2:4] * self.current_a_per_lsb
        out[:, 4] = (recs[:, 4].astype(np.int64) & 0xFFFF) * (2.0 * math.pi / 65536.0)
        out[:, 5] = r[:, 5] * (self.speed_unit_hz * 2.0 * math.pi)
        return out

    def from_si(self, values) -> tuple[np.ndarray, int]:
        """The board side: SI [n, 6] -> int16 [n, 6] (rounded, saturated); also the count of saturated values."""
        v = np.atleast_2d(np.asarray(values, dtype=np.float64))
        q = np.empty(v.shape, dtype=np.float64)
        q[:, 0:2] = v[:, 0:2] / self.voltage_v_per_lsb
        q[:, 2:4] = v[:, 2:4] / self.current_a_per_lsb
        q[:, 5] = v[:, 5] / (self.speed_unit_hz * 2.0 * math.pi)
        q = np.where(np.isfinite(q), np.rint(q), 0.0)
        ang = np.rint(np.nan_to_num(v[:, 4]) * (65536.0 / (2.0 * math.pi))).astype(np.int64) & 0xFFFF
        sat = int(np.sum(q[:, [0, 1, 2, 3, 5]] > 32767) + np.sum(q[:, [0, 1, 2, 3, 5]] < -32768))
        q = np.clip(q, -32768, 32767)
        q[:, 4] = np.where(ang >= 32768, ang - 65536, ang)
        return q.astype(np.int16), sat
