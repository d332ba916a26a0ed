"""CRC-8 SAE J1850 and E2E Profile 1 CRC against published vectors and independent implementations."""

from __future__ import annotations

import pytest
from crccheck.crc import Crc8SaeJ1850  # crccheck ships with cantools; an independent implementation
from hypothesis import given
from hypothesis import strategies as st

from bridge.protocol.crc import CRC8_TABLE, crc8_sae_j1850, crc8_update, e2e_p01_crc, e2e_p01_seed

# AUTOSAR SWS CRC Library, CRC8 (SAE J1850) check values, and the catalogue check for "123456789".
PUBLISHED_VECTORS = [
    ("00000000", 0x59),
    ("F20183", 0x37),
    ("0FAA0055", 0x79),
    ("00FF5511", 0xB8),
    ("332255AABBCCDDEEFF", 0xCB),
    ("926B55", 0x8C),
    ("FFFFFFFF", 0x74),
    ("313233343536373839", 0x4B),  # "123456789"
]


def bitwise_crc8(data: bytes, init: int, xorout: int) -> int:
    """Textbook MSB-first bitwise CRC-8 with polynomial x^8 + x^4 + x^3 + x^2 + 1 (0x1D)."""
    register = init
    for byte in data:
        register ^= byte
        for _ in range(8):
            register = ((register << 1) ^ 0x1D) & 0xFF if register & 0x80 else (register << 1) & 0xFF
    return register ^ xorout


@pytest.mark.parametrize(("hex_data", "expected"), PUBLISHED_VECTORS)
def test_published_vectors(hex_data: str, expected: int) -> None:
    assert crc8_sae_j1850(bytes.fromhex(hex_data)) == expected


@given(st.binary(max_size=64))
def test_matches_crccheck_and_bitwise_reference(data: bytes) -> None:
    assert crc8_sae_j1850(data) == Crc8SaeJ1850.calc(data) == bitwise_crc8(data, 0xFF, 0xFF)


@given(st.integers(0, 0xFFFF), st.binary(max_size=63))
def test_p01_crc_is_plain_poly_over_id_then_data(data_id: int, data: bytes) -> None:
    # Profile 1's chained library calls net out to init 0x00, xorout 0x00 over [id_lo, id_hi, data]
    expected = bitwise_crc8(bytes([data_id & 0xFF, data_id >> 8]) + data, 0x00, 0x00)
    assert e2e_p01_crc(data_id, data) == expected


@given(st.integers(0, 0xFFFF), st.binary(max_size=15))
def test_p01_seed_is_the_register_after_the_data_id(data_id: int, data: bytes) -> None:
    # the codec precomputes the seed per arbitration id and continues the table loop over the payload
    assert e2e_p01_seed(data_id) == bitwise_crc8(bytes([data_id & 0xFF, data_id >> 8]), 0x00, 0x00)
    assert crc8_update(e2e_p01_seed(data_id), data) == e2e_p01_crc(data_id, data)
    assert [CRC8_TABLE[byte] for byte in range(256)] == [bitwise_crc8(bytes([b]), 0, 0) for b in range(256)]


def test_p01_crc_against_autosar_e2e_package() -> None:
    p01 = pytest.importorskip("e2e.p01", reason="autosar-e2e (independent C implementation) not installed")
    for data_id in (0x0000, 0x0123, 0x0101, 0x0287, 0xFFFF):
        for length in (2, 4, 5, 7, 8, 16):
            for counter in range(15):
                frame = bytearray(length)
                frame[1] = counter
                for index in range(2, length):
                    frame[index] = (index * 37 + counter * 11 + data_id) & 0xFF
                reference = bytearray(frame)
                p01.e2e_p01_protect(reference, data_id, increment_counter=False)
                assert e2e_p01_crc(data_id, frame[1:]) == reference[0]


def test_p01_zero_frame_value() -> None:
    # Data ID 0x123, 8 zero bytes: 0xCC (checked with the autosar-e2e package, notes/can-drives.md §2)
    assert e2e_p01_crc(0x123, bytes(7)) == 0xCC


def test_data_id_must_be_16_bit() -> None:
    with pytest.raises(ValueError, match="16-bit"):
        e2e_p01_crc(0x10000, b"")
    with pytest.raises(ValueError, match="16-bit"):
        e2e_p01_seed(-1)
