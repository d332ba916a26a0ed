"""The compiled bit packing (bridge/protocol/_native.c) against the pure-Python packer, byte for byte.

The Python packer is the judge: test_protocol_codec proves it byte-identical to cantools' strict
encode/decode of the DBC. Here every message of the protocol is packed and unpacked by both, for
values anywhere in (and at the edges of, and just outside) each field's range, with and without
the E2E CRC, and corrupted frames must give the same errors.
"""

from __future__ import annotations

import math
import shutil

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bridge.protocol import DriveCodec, FrameError, layout
from bridge.protocol.codec import _CRC_SEEDS, _IDS, _FastPacker

pytest.importorskip("bridge.protocol._native", reason="compiled bit packing not built")

COMPILED, PYTHON = _FastPacker(native=True), _FastPacker(native=False)


def test_the_packing_is_built_where_a_compiler_is() -> None:
    if shutil.which("cc") is None:
        pytest.skip("no C compiler here")
    assert COMPILED.plans and DriveCodec().implementation == "native"
    assert not PYTHON.plans and DriveCodec(native=False).implementation == "python"


def _value(field: layout.FieldSpec, draw: st.DrawFn) -> float | int:
    if field.is_integer:
        return draw(st.integers(int(field.minimum), int(field.maximum)))
    half = field.scale / 2
    candidates = [field.minimum, field.maximum, 0.0, -0.0, half, -half, 3 * half]
    edge = st.sampled_from([v for v in candidates if field.minimum <= v <= field.maximum])
    inside = st.floats(field.minimum, field.maximum, allow_nan=False)
    return draw(st.one_of(edge, inside))


@st.composite
def messages(draw: st.DrawFn) -> tuple[layout.MessageSpec, int, int, int | None, list]:
    spec = draw(st.sampled_from(layout.MESSAGE_SPECS))
    node = draw(st.sampled_from(layout.node_ids_of(spec)))
    counter = None if spec.counter_start is None else draw(st.integers(0, 14))
    return spec, node, _IDS[spec.function_code][node], counter, [_value(f, draw) for f in spec.fields]


@settings(max_examples=3000, deadline=None)
@given(messages())
@pytest.mark.slow
def test_pack_and_unpack_are_byte_identical(message: tuple) -> None:
    spec, node, arbitration_id, counter, values = message
    data = COMPILED.pack(spec, node, arbitration_id, counter, values)
    assert data == PYTHON.pack(spec, node, arbitration_id, counter, values)
    assert len(data) == spec.dlc
    plan = COMPILED.plans[spec.function_code]
    seed = _CRC_SEEDS[arbitration_id] if spec.crc else -1
    compiled_counter, compiled_values = plan.unpack(data, seed)
    python_counter, python_values = PYTHON.unpack(spec, arbitration_id, data)
    assert compiled_counter == python_counter
    assert compiled_values == python_values
    assert [type(v) for v in compiled_values] == [type(v) for v in python_values]


@pytest.mark.parametrize("spec", [s for s in layout.MESSAGE_SPECS if s.fields], ids=lambda s: s.name)
def test_out_of_range_values_raise_the_python_message(spec: layout.MessageSpec) -> None:
    node = layout.node_ids_of(spec)[0]
    arbitration_id = _IDS[spec.function_code][node]
    counter = None if spec.counter_start is None else 3
    good = [f.minimum if f.is_integer else 0.0 for f in spec.fields]
    for index, field in enumerate(spec.fields):
        step = 1 if field.is_integer else field.scale * 2
        for bad in (field.maximum + step, field.minimum - step):
            values = list(good)
            values[index] = int(bad) if field.is_integer else float(bad)
            errors = []
            for packer in (COMPILED, PYTHON):
                with pytest.raises(FrameError) as caught:
                    packer.pack(spec, node, arbitration_id, counter, values)
                errors.append(str(caught.value))
            assert errors[0] == errors[1]


def test_every_decode_error_is_the_same_through_either_path() -> None:
    codecs = (DriveCodec(gear_ratio=100.0), DriveCodec(gear_ratio=100.0, native=False))
    for spec in layout.MESSAGE_SPECS:
        node = layout.node_ids_of(spec)[0]
        arbitration_id = _IDS[spec.function_code][node]
        values = [f.minimum if f.is_integer else 0.0 for f in spec.fields]
        data = PYTHON.pack(spec, node, arbitration_id, None if spec.counter_start is None else 7, values)
        for position in range(len(data)):
            for bit in range(8):
                flipped = bytearray(data)
                flipped[position] ^= 1 << bit
                outcomes = []
                for codec in codecs:
                    try:
                        outcomes.append(repr(codec.decode(arbitration_id, bytes(flipped))))
                    except FrameError as exc:
                        outcomes.append(f"{type(exc).__name__}: {exc}")
                assert outcomes[0] == outcomes[1], (spec.name, position, bit)


def test_ints_where_floats_are_expected_take_the_python_path() -> None:
    spec = layout.TORQUE_LIMIT_CONFIG
    node = layout.node_ids_of(spec)[0]
    arbitration_id = _IDS[spec.function_code][node]
    for value in (5, 5.0, math.nextafter(5.0, 6.0)):
        assert COMPILED.pack(spec, node, arbitration_id, 2, [value]) == PYTHON.pack(
            spec, node, arbitration_id, 2, [value]
        )


def _decoded_by_the_codec(codec: DriveCodec, values: list, nodes: tuple[int, ...]) -> list[float] | None:
    """What the controller decodes from the frames the drive encodes (the judge of WireValues)."""
    n = len(nodes)
    out = [0.0] * (4 * n)
    for i, node in enumerate(nodes):
        try:
            frames = codec.encode_feedback_values(
                node, values[i], values[n + i], values[2 * n + i], values[3 * n + i], 5
            )
        except FrameError:
            return None
        for arbitration_id, data in frames:
            message = codec.decode(arbitration_id, data)
            if hasattr(message, "q_rad"):
                out[i], out[n + i] = message.q_rad, message.qd_rad_s
            if hasattr(message, "qm_rad"):
                out[2 * n + i], out[3 * n + i] = message.qm_rad, message.qmd_rad_s
    return out


_CODECS: dict[tuple[str, float], DriveCodec] = {}
_FEEDBACK_VALUE = st.one_of(
    st.floats(-4.0, 4.0),
    st.floats(-0.05, 0.05),
    st.sampled_from([0.0, -0.0, math.inf, -math.inf, math.nan, 1e-7, -2.5e-6, 1e300]),
)


@settings(max_examples=1500, deadline=None)
@given(
    st.sampled_from(["compact", "split", "fd"]),
    st.lists(_FEEDBACK_VALUE, min_size=8, max_size=8),
    st.sampled_from([1.0, 100.0, 37.5]),
)
@pytest.mark.slow
def test_handed_over_feedback_equals_encode_then_decode(layout: str, values: list, ratio: float) -> None:
    from bridge.protocol import WireValues

    nodes = (1, 2)
    codec = _CODECS.get((layout, ratio))
    if codec is None:  # building a codec reads the DBC: once per layout and ratio
        codec = _CODECS[layout, ratio] = DriveCodec(gear_ratio=ratio, feedback_layout=layout)
    expected = _decoded_by_the_codec(codec, values, nodes)
    for native in (True, False):
        got = WireValues(layout, [ratio, ratio], native=native).feedback(values)
        if expected is None:
            assert got is None
        else:
            assert got == expected and [math.copysign(1, v) for v in got] == [
                math.copysign(1, v) for v in expected
            ]


@settings(max_examples=600, deadline=None)
@given(
    st.lists(
        st.one_of(st.floats(-524.286, 524.286), st.sampled_from([0.0, -0.0, 0.001, -0.001, 0.003])),
        min_size=1,
        max_size=4,
    )
)
def test_handed_over_torques_equal_encode_then_decode(torques: list) -> None:
    from bridge.protocol import TorqueCommand, WireValues

    codec = _CODECS.get(("compact", 1.0)) or _CODECS.setdefault(("compact", 1.0), DriveCodec())
    expected = []
    for value in torques:
        arbitration_id, data = codec.encode_torque_command(TorqueCommand(1, value, True, 0))
        expected.append(codec.decode(arbitration_id, data).torque_nm)
    for native in (True, False):
        got = WireValues("compact", [1.0], native=native).torques(torques)
        assert got == expected
        assert [math.copysign(1, v) for v in got] == [math.copysign(1, v) for v in expected]
