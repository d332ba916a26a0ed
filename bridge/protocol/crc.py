"""CRC-8 SAE J1850 and the AUTOSAR E2E Profile 1 CRC built on it.

Two parameterisations are in use and both are provided:

* ``crc8_sae_j1850(data)``: the stand-alone CRC of the AUTOSAR CRC library (``Crc_CalculateCRC8``):
  polynomial 0x1D, initial value 0xFF, final XOR 0xFF, no reflection. Check value
  ``crc8_sae_j1850(b"123456789") == 0x4B``.
* ``e2e_p01_crc(data_id, data)``: the CRC that E2E Profile 1 writes into a frame. Profile 1 calls the
  library function with start value 0xFF and ``IsFirstCall = FALSE`` for each chunk (Data ID low byte,
  Data ID high byte, then the payload without the CRC byte) and XORs the result with 0xFF. The library's
  hidden start/final XORs cancel across the chained calls, so the net algorithm is the same polynomial
  with initial value 0x00 and final XOR 0x00 over ``[id_lo, id_hi, *payload]``.
"""

from __future__ import annotations

SAE_J1850_POLY = 0x1D


def _make_table(poly: int) -> tuple[int, ...]:
    table = []
    for byte in range(256):
        register = byte
        for _ in range(8):
            register = ((register << 1) ^ poly) & 0xFF if register & 0x80 else (register << 1) & 0xFF
        table.append(register)
    return tuple(table)


_TABLE = _make_table(SAE_J1850_POLY)


def crc8_update(register: int, data: bytes | bytearray | memoryview) -> int:
    """Feed ``data`` into a raw CRC-8/0x1D register (no initial or final XOR applied)."""
    table = _TABLE
    for byte in data:
        register = table[register ^ byte]
    return register


def crc8_sae_j1850(data: bytes | bytearray | memoryview, init: int = 0xFF, xorout: int = 0xFF) -> int:
    """CRC-8 SAE J1850 (poly 0x1D, init 0xFF, xorout 0xFF by default) of ``data``."""
    return crc8_update(init, data) ^ xorout


CRC8_TABLE = _TABLE  # 256-entry lookup table of CRC-8/0x1D, for callers that inline the byte loop


def e2e_p01_seed(data_id: int) -> int:
    """The E2E Profile 1 CRC register after the two Data ID bytes (low, high), before the payload.

    ``e2e_p01_crc(data_id, data) == crc8_update(e2e_p01_seed(data_id), data)``; a codec can compute
    the seed once per arbitration id.
    """
    if not 0 <= data_id <= 0xFFFF:
        raise ValueError(f"E2E Data ID must be a 16-bit unsigned integer, got {data_id}")
    register = _TABLE[data_id & 0xFF]  # init 0x00: first byte indexes the table directly
    return _TABLE[register ^ (data_id >> 8)]


def e2e_p01_crc(data_id: int, data: bytes | bytearray | memoryview) -> int:
    """E2E Profile 1 CRC (Data ID mode BOTH) over the 16-bit ``data_id`` and ``data``.

    ``data`` is the frame without its CRC byte (for this project's layout: ``frame[1:]``).
    """
    return crc8_update(e2e_p01_seed(data_id), data)
