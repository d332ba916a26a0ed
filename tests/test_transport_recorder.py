"""BusRecorder: frames written through python-can's writers parse back with python-can's readers."""

from __future__ import annotations

import uuid
from pathlib import Path

import can
import pytest
from test_transport_peer import frame_sequence

from bridge.transport import BusRecorder, Frame, TransportError, open_transport


def _read(path: Path) -> list[can.Message]:
    with can.LogReader(str(path)) as reader:
        return list(reader)


def _as_tuple(message: can.Message) -> tuple:
    return (message.arbitration_id, bytes(message.data), message.is_fd, message.is_extended_id, message.is_rx)


@pytest.mark.parametrize("fd", [False, True], ids=["classic", "fd"])
def test_log_and_blf_contain_exactly_the_frames_sent_and_received(tmp_path: Path, fd: bool) -> None:
    channel = f"rec-{uuid.uuid4().hex[:8]}"
    log_path, blf_path = tmp_path / "bus.log", tmp_path / "bus.blf"
    frames = frame_sequence(60, fd=fd)
    with (
        open_transport("virtual", channel, fd=fd) as sender,
        open_transport("virtual", channel, fd=fd) as receiver,
        BusRecorder(
            [can.CanutilsLogWriter(str(log_path), channel="can0"), can.BLFWriter(str(blf_path))]
        ) as rec,
    ):
        rec.attach(sender).attach(receiver)
        for frame in frames:
            sender.send(frame)
            assert receiver.recv(timeout=1.0) == frame
    # Expected records built from the test's own frame list: each frame once as TX, then as RX.
    expected = []
    for frame in frames:
        expected.append((frame.arbitration_id, frame.data, frame.is_fd, frame.is_extended_id, False))
        expected.append((frame.arbitration_id, frame.data, frame.is_fd, frame.is_extended_id, True))
    assert rec.recorded == 2 * len(frames)
    for path in (log_path, blf_path):
        messages = _read(path)
        assert [_as_tuple(m) for m in messages] == expected, path.suffix
        stamps = [m.timestamp for m in messages]
        assert stamps == sorted(stamps)
    assert {m.channel for m in _read(log_path)} == {"fjr0"}


def test_stop_is_idempotent_and_files_are_closed_on_exception(tmp_path: Path) -> None:
    channel = f"rec-{uuid.uuid4().hex[:8]}"
    log_path, blf_path = tmp_path / "crash.log", tmp_path / "crash.blf"
    recorder = BusRecorder([can.CanutilsLogWriter(str(log_path)), can.BLFWriter(str(blf_path))])

    def crash_while_recording() -> None:
        with open_transport("virtual", channel) as tx, recorder.attach(tx):
            tx.send(Frame(0x2C, b"\x01\x02\x03"))
            tx.send(Frame(0x18FF0001, b"", is_extended_id=True))
            raise RuntimeError("simulated crash")

    with pytest.raises(RuntimeError, match="simulated crash"):
        crash_while_recording()
    assert recorder.stopped
    recorder.stop()  # second stop: no error, no double close
    for path in (log_path, blf_path):
        assert [_as_tuple(m) for m in _read(path)] == [
            (0x2C, b"\x01\x02\x03", False, False, False),
            (0x18FF0001, b"", False, True, False),
        ]


def test_detached_after_stop_and_manual_record_with_given_timestamp(tmp_path: Path) -> None:
    channel = f"rec-{uuid.uuid4().hex[:8]}"
    log_path = tmp_path / "manual.log"
    with open_transport("virtual", channel) as tx:
        recorder = BusRecorder([can.CanutilsLogWriter(str(log_path))]).attach(tx)
        recorder.record(Frame(0x7, b"\x07"), is_rx=True, timestamp=12.5)
        recorder.stop()
        tx.send(Frame(0x8, b"\x08"))  # after stop: not recorded, no error
        with pytest.raises(TransportError, match="stopped"):
            recorder.attach(tx)
    messages = _read(log_path)
    assert [_as_tuple(m) for m in messages] == [(0x7, b"\x07", False, False, True)]
    assert messages[0].timestamp == pytest.approx(12.5)


def test_timestamps_map_monotonic_to_wall_clock(tmp_path: Path) -> None:
    import time

    log_path = tmp_path / "clock.log"
    with BusRecorder([can.CanutilsLogWriter(str(log_path))]) as recorder:
        recorder.record(Frame(0x1, b"", timestamp=time.monotonic()), is_rx=True)
    (message,) = _read(log_path)
    assert abs(message.timestamp - time.time()) < 5.0


def test_recorder_needs_a_writer() -> None:
    with pytest.raises(TransportError, match="at least one"):
        BusRecorder([])
