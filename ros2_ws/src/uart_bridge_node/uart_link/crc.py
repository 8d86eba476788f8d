"""CRCs of the ASPEP link (pure Python + numpy, no rclpy).

Header CRC-4 (ASPEP, ST MCSDK 6.x `aspep.c`): 4 bits in the most significant nibble of the 32-bit
little-endian packet header, computed over the 7 lower nibbles, least significant nibble first; a
header is valid when the CRC run over all 8 nibbles gives 0. The firmware documents the generator
as x^4 + x + 1 (CCITT G.704); its nibble table (reproduced by `_T4` below, checked in the tests) is a
left-shifting register that xors 0x7 on overflow. Known-good headers captured from a real board
(public ST community post) are in tests/test_uart.py.

Payload CRC-16: ASPEP reserves 2 bytes after the payload when both ends announce DATA_CRC = 1 in
the beacon, but the public MCSDK 6.x firmware fills them with a dummy 0xCA 0xFE ("TODO: compute real
CRC"). This project *assumes* CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no final
xor; little-endian on the wire), see docs/uart_protocol.md. binascii.crc_hqx computes it in C.
"""

from __future__ import annotations

import binascii

import numpy as np


def _nibble_table() -> list[int]:
    out = []
    for v in range(16):
        c = v
        for _ in range(4):
            c <<= 1
            if c & 0x10:
                c ^= 0x17  # x^4 overflow folded back (reproduces the firmware's CRC4_Lookup4)
        out.append(c & 0xF)
    return out


_T4 = _nibble_table()
#: one byte = low nibble then high nibble (the firmware's CRC4_Lookup8)
_T8 = [_T4[_T4[b & 0xF] ^ (b >> 4)] for b in range(256)]
_T8_NP = np.array(_T8, dtype=np.uint8)


def crc4_compute(header28: int) -> int:
    """CRC-4 of the 28 low bits of a header word."""
    h = header28 & 0x0FFFFFFF
    c = _T8[h & 0xFF]
    c = _T8[c ^ ((h >> 8) & 0xFF)]
    c = _T8[c ^ ((h >> 16) & 0xFF)]
    return _T4[c ^ ((h >> 24) & 0xF)]


def crc4_seal(header28: int) -> int:
    """The 32-bit header word with its CRC-4 in bits 28..31."""
    h = header28 & 0x0FFFFFFF
    return h | (crc4_compute(h) << 28)


def crc4_ok_bytes(b0: int, b1: int, b2: int, b3: int) -> bool:
    """True when the 4 header bytes (little-endian word) carry a valid CRC-4."""
    return _T8[_T8[_T8[_T8[b0] ^ b1] ^ b2] ^ b3] == 0


def crc4_ok_array(a: np.ndarray) -> np.ndarray:
    """Vectorised check: bool array, True at each offset i where a[i:i+4] is a valid header CRC.
    Length len(a) - 3 (empty when a is shorter than 4 bytes)."""
    n = a.size - 3
    if n <= 0:
        return np.zeros(0, dtype=bool)
    c = _T8_NP[a[:n]]
    c = _T8_NP[c ^ a[1:n + 1]]
    c = _T8_NP[c ^ a[2:n + 2]]
    c = _T8_NP[c ^ a[3:n + 3]]
    return c == 0


def crc16(data, init: int = 0xFFFF) -> int:
    """CRC-16/CCITT-FALSE of bytes-like `data`."""
    return binascii.crc_hqx(data, init)
