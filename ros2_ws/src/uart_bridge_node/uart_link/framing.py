"""Byte-stream framing: frames in, frames out, resynchronisation after garbage (no rclpy).

The session layer (link.py) and the emulator speak in `Frame`s of six logical kinds; a `Framing`
class turns them into bytes and recognises them in a stream. `AspepFraming` is the ST MCSDK 6.x
ASPEP packet format; a lab with custom firmware subclasses `Framing` (encode / header /
check_payload, optionally the vectorised `candidates`) and passes it to the Session -- nothing else
changes. `StreamParser` does the buffering, the resync and the error counting for any Framing.

ASPEP packet (little-endian 32-bit header, docs/uart_protocol.md has the details and sources):
  data kinds   bits 0-3 type (0x9 DATA host->board and ASYNC board->host, 0xA RESPONSE),
               4-16 payload length, 17-27 reserved (0), 28-31 CRC-4; then payload, then the
               optional 2-byte payload CRC (DATA_CRC capability)
  control      header only: BEACON 0x5 (capabilities), PING 0x6 (C/N bits, number), NACK 0xF (error)
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import crc

# logical kinds (not wire values)
BEACON, PING, NACK, DATA, RESPONSE, ASYNC = "beacon", "ping", "nack", "data", "response", "async"
CONTROL_KINDS = (BEACON, PING, NACK)

# ASPEP wire types
T_BEACON, T_PING, T_NACK, T_DATA, T_RESPONSE = 0x5, 0x6, 0xF, 0x9, 0xA

#: NACK error codes (aspep.h)
NACK_CODES = {1: "BAD_PACKET_TYPE", 2: "BAD_PACKET_SIZE", 4: "BAD_CRC_HEADER", 5: "BAD_CRC_DATA"}


class Frame:
    """One packet: kind, payload bytes, and `info` = the control packet's header field (bits 4-27)."""

    __slots__ = ("kind", "payload", "info")

    def __init__(self, kind: str, payload: bytes = b"", info: int = 0):
        self.kind, self.payload, self.info = kind, payload, info

    def __repr__(self):
        return f"Frame({self.kind}, {len(self.payload)} B, info=0x{self.info:x})"


class Framing:
    """Base class of a wire format. `direction` is the side that *receives*: 'host' or 'board'."""

    name = "base"
    min_header = 4  # bytes needed before `header` can decide

    def __init__(self, direction: str = "host", payload_crc: bool = True):
        if direction not in ("host", "board"):
            raise ValueError(f"direction must be 'host' or 'board', got {direction!r}")
        self.direction, self.payload_crc = direction, payload_crc
        self.max_payload = {DATA: 256, RESPONSE: 256, ASYNC: 512}

    def encode(self, kind: str, payload: bytes = b"", info: int = 0) -> bytes:
        raise NotImplementedError

    def header(self, buf, pos: int, accept) -> tuple | None:
        """(kind, info, header_len, payload_len, trailer_len) if a plausible header of an accepted kind
        starts at buf[pos] (at least min_header bytes available), else None."""
        raise NotImplementedError

    def check_payload(self, buf, start: int, plen: int, tlen: int) -> bool:
        return True

    def candidates(self, buf, start: int, accept) -> np.ndarray:
        """Absolute offsets >= start where `header` would accept (override with a vectorised scan)."""
        end = len(buf) - self.min_header + 1
        return np.array([p for p in range(start, max(start, end)) if self.header(buf, p, accept)], dtype=np.int64)


class AspepFraming(Framing):
    name = "aspep"

    def _rx_type(self, kind):
        return {DATA: T_DATA, ASYNC: T_DATA, RESPONSE: T_RESPONSE}[kind]

    def encode(self, kind: str, payload: bytes = b"", info: int = 0) -> bytes:
        if kind in CONTROL_KINDS:
            t = {BEACON: T_BEACON, PING: T_PING, NACK: T_NACK}[kind]
            return crc.crc4_seal(t | ((info & 0xFFFFFF) << 4)).to_bytes(4, "little")
        n = len(payload)
        if n >= 1 << 13:
            raise ValueError(f"ASPEP payload is at most 8191 bytes, got {n}")
        head = crc.crc4_seal(self._rx_type(kind) | (n << 4)).to_bytes(4, "little")
        if not self.payload_crc:
            return head + bytes(payload)
        return head + bytes(payload) + crc.crc16(payload).to_bytes(2, "little")

    def _data_kind(self, t):
        if t == T_DATA:
            return DATA if self.direction == "board" else ASYNC
        if t == T_RESPONSE and self.direction == "host":
            return RESPONSE
        return None

    def header(self, buf, pos, accept):
        b0, b1, b2, b3 = buf[pos], buf[pos + 1], buf[pos + 2], buf[pos + 3]
        if not crc.crc4_ok_bytes(b0, b1, b2, b3):
            return None
        t = b0 & 0xF
        kind = self._data_kind(t)
        if kind is not None:
            if kind not in accept or (b2 >> 1) or (b3 & 0xF):  # reserved bits 17..27 are zero
                return None
            n = (b0 >> 4) | (b1 << 4) | ((b2 & 1) << 12)
            if n > self.max_payload[kind] or (kind == ASYNC and n == 0):
                return None
            return kind, 0, 4, n, (2 if self.payload_crc else 0)
        info = ((b0 >> 4) | (b1 << 4) | (b2 << 12) | ((b3 & 0xF) << 20))
        if t == T_NACK and NACK in accept:
            if (b0 >> 4) == 0 and b1 == b2 and not (b3 & 0xF):  # NACK | err << 8 | err << 16
                return NACK, info, 4, 0, 0
        elif t == T_PING and PING in accept:
            if ((b0 >> 4) & 1) == ((b0 >> 5) & 1) and ((b0 >> 6) & 1) == ((b0 >> 7) & 1):  # C, N doubled
                return PING, info, 4, 0, 0
        elif t == T_BEACON and BEACON in accept:
            return BEACON, info, 4, 0, 0
        return None

    def check_payload(self, buf, start, plen, tlen):
        if not tlen:
            return True
        got = buf[start + plen] | (buf[start + plen + 1] << 8)
        return crc.crc16(memoryview(buf)[start:start + plen]) == got

    def candidates(self, buf, start, accept):
        a = np.frombuffer(buf, dtype=np.uint8)[start:]
        ok = crc.crc4_ok_array(a)
        n = ok.size
        if n == 0:
            return np.zeros(0, dtype=np.int64)
        b0, b1, b2, b3 = a[:n], a[1:n + 1], a[2:n + 2], a[3:n + 3]
        t = b0 & 0xF
        hit = np.zeros(n, dtype=bool)
        length = (b0 >> 4).astype(np.int32) | (b1.astype(np.int32) << 4) | ((b2 & 1).astype(np.int32) << 12)
        reserved_ok = ((b2 >> 1) == 0) & ((b3 & 0xF) == 0)
        for kind in (DATA, ASYNC, RESPONSE):
            if kind in accept and (kind == DATA) == (self.direction == "board"):
                wire = self._rx_type(kind)
                m = (t == wire) & reserved_ok & (length <= self.max_payload[kind])
                if kind == ASYNC:
                    m &= length > 0
                hit |= m
        if NACK in accept:
            hit |= (t == T_NACK) & ((b0 >> 4) == 0) & (b1 == b2) & ((b3 & 0xF) == 0)
        if PING in accept:
            hit |= (t == T_PING) & (((b0 >> 4) & 1) == ((b0 >> 5) & 1)) & (((b0 >> 6) & 1) == ((b0 >> 7) & 1))
        if BEACON in accept:
            hit |= t == T_BEACON
        return np.flatnonzero(hit & ok).astype(np.int64) + start


# --- control packet fields (ASPEP) ---------------------------------------------------------------

@dataclass(frozen=True)
class Capabilities:
    """Beacon fields: version (3 b), data_crc (1 b), rx_max (6 b: (n+1)*32 bytes the board can receive),
    txs_max (7 b: (n+1)*32 bytes of a sync response), txa_max (7 b: n*64 bytes of an async packet)."""

    version: int = 0
    data_crc: int = 1
    rx_max: int = 7
    txs_max: int = 7
    txa_max: int = 4

    def info(self) -> int:  # bits 4..27 of the header, shifted down by 4
        return ((self.version & 0x7) | ((self.data_crc & 1) << 3) | ((self.rx_max & 0x3F) << 4)
                | ((self.txs_max & 0x7F) << 10) | ((self.txa_max & 0x7F) << 17))

    @classmethod
    def from_info(cls, info: int) -> "Capabilities":
        return cls(info & 0x7, (info >> 3) & 1, (info >> 4) & 0x3F, (info >> 10) & 0x7F, (info >> 17) & 0x7F)

    def matched(self, other: "Capabilities") -> "Capabilities":
        """What a performer answers: the minimum of both sides (aspep.c ASPEP_CheckBeacon)."""
        return Capabilities(self.version, min(self.data_crc, other.data_crc), min(self.rx_max, other.rx_max),
                            min(self.txs_max, other.txs_max), min(self.txa_max, other.txa_max))

    @property
    def rx_bytes(self):
        return (self.rx_max + 1) * 32

    @property
    def txs_bytes(self):
        return (self.txs_max + 1) * 32

    @property
    def txa_bytes(self):
        return self.txa_max * 64


def ping_info(c_bit: int, n_bit: int, number: int, ip_id: int = 0) -> int:
    """PING fields (bits 4..27 >> 4): C doubled, N doubled, 4-bit IP id, 16-bit packet number."""
    c, n = c_bit & 1, n_bit & 1
    return c | (c << 1) | (n << 2) | (n << 3) | ((ip_id & 0xF) << 4) | ((number & 0xFFFF) << 8)


def ping_fields(info: int) -> tuple[int, int, int]:
    """(c_bit, n_bit, number) of a PING."""
    return info & 1, (info >> 2) & 1, (info >> 8) & 0xFFFF


def nack_info(code: int) -> int:
    return ((code & 0xFF) << 4) | ((code & 0xFF) << 12)


def nack_code(info: int) -> int:
    return (info >> 4) & 0xFF


# --- the stream parser ---------------------------------------------------------------------------

@dataclass
class ParserStats:
    frames: int = 0
    bytes_in: int = 0
    crc_errors: int = 0        # plausible header, payload CRC wrong
    resyncs: int = 0           # entered a skip over bytes that are no header (not counting skips caused by a crc error)
    skipped_bytes: int = 0

    def errors(self) -> int:
        return self.crc_errors + self.resyncs


@dataclass
class StreamParser:
    """Feed bytes, get Frames. Never raises on input; `accept` = the kinds currently wanted (the
    session narrows it: control packets are only accepted while one is awaited)."""

    framing: Framing
    accept: set = field(default_factory=lambda: {ASYNC, RESPONSE, NACK})
    stats: ParserStats = field(default_factory=ParserStats)
    max_buffer: int = 1 << 20

    def __post_init__(self):
        self.buf = bytearray()
        self._synced = True      # False while skipping garbage
        self._after_crc = False  # the current skip follows a counted crc error

    def reset(self):
        self.buf.clear()
        self._synced, self._after_crc = True, False

    def feed(self, data) -> list[Frame]:
        buf = self.buf
        if data:
            buf.extend(data)
            self.stats.bytes_in += len(data)
        out = []
        pos, n, fr = 0, len(buf), self.framing
        need, cands = fr.min_header, None
        st = self.stats
        while n - pos >= need:
            h = fr.header(buf, pos, self.accept)
            if h is None:
                if cands is None:
                    cands = fr.candidates(buf, pos, self.accept)
                i = int(np.searchsorted(cands, pos, side="right"))
                nxt = int(cands[i]) if i < cands.size else n - need + 1
                if self._synced:
                    self._synced = False
                    if not self._after_crc:
                        st.resyncs += 1
                st.skipped_bytes += nxt - pos
                pos = nxt
                continue
            kind, info, hl, pl, tl = h
            total = hl + pl + tl
            if n - pos < total:
                break
            if pl + tl and not fr.check_payload(buf, pos + hl, pl, tl):
                st.crc_errors += 1
                self._synced, self._after_crc = False, True
                st.skipped_bytes += 1
                pos += 1
                continue
            out.append(Frame(kind, bytes(buf[pos + hl:pos + hl + pl]), info))
            st.frames += 1
            self._synced, self._after_crc = True, False
            pos += total
        if pos:
            del buf[:pos]
        if len(buf) > self.max_buffer:  # cannot happen with sane max_payload; keep memory bounded anyway
            st.skipped_bytes += len(buf) - need
            del buf[:len(buf) - need]
        return out
