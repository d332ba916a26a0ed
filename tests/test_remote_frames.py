"""Remote (RTR) frames travel every path a data frame does: python-can buses (``virtual``), Zenoh
(the flag in the sample's attachment, single and bundled), the bundle's compiled and Python
unpacking, and the bus logs (candump ``R``, BLF's remote flag) read back by python-can's own readers.
The emulated ODrive answers a query; odrive-can's ``_request`` against ``fjr drive`` is in
tests/test_odrive_client.py.
"""

from __future__ import annotations

import uuid
from pathlib import Path

import can
import pytest

from bridge.transport import BusRecorder, Frame, TransportError, free_tcp_port, open_transport
from bridge.transport.bundle import pack_bundle, unpack_bundle, unpack_bundle_python
from bridge.transport.errors import FrameError

QUERY = Frame(0x01C, b"", is_remote=True)  # ODrive node 0, Get_Torques (0x1C)
DATA = Frame(0x01C, b"\x00\x00\x80\x3e\x00\x00\x00\x00")
FRAMES = [QUERY, DATA, Frame(0x18FF0001, b"", is_extended_id=True, is_remote=True)]


def test_a_remote_frame_is_classic_and_carries_no_data() -> None:
    assert Frame(0x01C, b"") != QUERY  # the flag is part of what a frame is
    with pytest.raises(FrameError, match="carries no data"):
        Frame(0x01C, b"\x01", is_remote=True)
    with pytest.raises(FrameError, match="carries no data"):
        Frame(0x01C, b"", is_fd=True, is_remote=True)


def test_the_bundle_keeps_the_flag_in_both_unpackers() -> None:
    payload = pack_bundle(FRAMES)
    assert payload[1 + 4] == 0x04  # the first record's flags: bit 2, remote
    assert unpack_bundle(payload) == unpack_bundle_python(payload) == FRAMES
    assert [f.is_remote for f in unpack_bundle(payload)] == [True, False, True]
    bad = bytearray(pack_bundle([QUERY]))
    bad[6] = 1  # a remote record that says it has a data byte
    with pytest.raises(FrameError):
        unpack_bundle(bytes(bad) + b"\x00")


def test_python_can_virtual_carries_remote_frames_and_the_logs_record_them(tmp_path: Path) -> None:
    channel = f"rtr-{uuid.uuid4().hex[:8]}"
    log_path, blf_path = tmp_path / "bus.log", tmp_path / "bus.blf"
    with (
        open_transport("virtual", channel) as sender,
        open_transport("virtual", channel) as receiver,
        BusRecorder(
            [can.CanutilsLogWriter(str(log_path), channel="can0"), can.BLFWriter(str(blf_path))]
        ) as rec,
    ):
        rec.attach(receiver)
        for frame in FRAMES:
            sender.send(frame)
            got = receiver.recv(timeout=1.0)
            assert got == frame and got.is_remote == frame.is_remote
    assert " 01C#R" in log_path.read_text().splitlines()[0]  # candump's remote frame
    for path in (log_path, blf_path):
        with can.LogReader(str(path)) as reader:
            flags = [(m.arbitration_id, m.is_remote_frame) for m in reader]
        assert flags == [(0x01C, True), (0x01C, False), (0x18FF0001, True)], path.suffix


@pytest.mark.parametrize("bundled", [False, True], ids=["one-sample-a-frame", "bundle"])
def test_zenoh_carries_remote_frames(bundled: bool) -> None:
    port = free_tcp_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    with (
        open_transport("zenoh", "rtr", role="drive", listen=[endpoint]) as drive,
        open_transport("zenoh", "rtr", role="controller", connect=[endpoint]) as controller,
    ):
        assert controller.wait_for_peer("drive", 10.0) and drive.wait_for_peer("controller", 10.0)
        if bundled:
            controller.send_many(FRAMES)
        else:
            for frame in FRAMES:
                controller.send(frame)
        got = [drive.recv(timeout=5.0) for _ in FRAMES]
    assert got == FRAMES and [f.is_remote for f in got] == [True, False, True]


def test_a_closed_transport_refuses_a_remote_frame_like_any() -> None:
    transport = open_transport("virtual", f"rtr-{uuid.uuid4().hex[:8]}")
    transport.close()
    with pytest.raises(TransportError):
        transport.send(QUERY)


def test_the_emulated_odrive_answers_every_query_it_models() -> None:
    from bridge_util import paper

    from bridge.cycle.assembly import make_drive_side, make_plant, plant_setup
    from bridge.profiles.odrive.codec import OdriveCodec

    scenario = paper(0.1, **{"drive.profile": "odrive"})
    setup = plant_setup(scenario)
    plant = make_plant(scenario, setup)
    try:
        drive = make_drive_side(scenario, plant, setup)
        codec = OdriveCodec()
        for name in ("Heartbeat", "Get_Encoder_Estimates", "Get_Torques", "Get_Error"):
            query = Frame(codec.arbitration_id(1, name), b"", is_remote=True)
            answers = drive.on_frame(query, 0.0, False)
            assert [a.arbitration_id for a in answers] == [query.arbitration_id], name
            assert not answers[0].is_remote and len(answers[0].data) == codec.dlc(name)
            assert codec.decode(answers[0].arbitration_id, answers[0].data).name == name
    finally:
        plant.close()
