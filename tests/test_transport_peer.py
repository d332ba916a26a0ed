"""Peer program for the multi-process transport tests, plus a check of its frame set.

Run as ``python tests/test_transport_peer.py <mode> '<json config>'``; the config holds
``kind``, ``channel``, ``options`` (for ``open_transport``) and mode parameters. Modes:

* ``echo``: answer each received frame with id ^ 0x400 and the data reversed, until
  ``count`` frames were answered or ``deadline_s`` passed.
* ``drive``: send ``frame_sequence(count, fd)`` in windows of ``window`` frames, collect
  the answers after each window; print them.
* ``hold``: open, announce, and sit idle (for liveliness tests) up to ``deadline_s``.
* ``probe_udp_echo``: report whether a raw python-can udp_multicast bus receives its own
  frame, and whether our transport does.

Each mode prints ``READY`` once the transport is open, then one JSON line with results.
"""

from __future__ import annotations

import json
import selectors
import subprocess
import sys
import time
from typing import Any

from bridge.transport import Frame, open_transport

ECHO_ID_XOR = 0x400


def frame_sequence(count: int, fd: bool = False) -> list[Frame]:
    """A deterministic mix: ids over 32 keys, every 7th 29-bit, data lengths 0..8 (FD: 12/64)."""
    frames = []
    for index in range(count):
        extended = index % 7 == 3
        arbitration_id = (0x18FF_0000 + index) if extended else (0x100 + index % 32)
        length = index % 9
        is_fd = fd and index % 5 == 2
        if is_fd:
            length = 12 if index % 2 else 64
        data = bytes((index * 7 + k * 13) & 0xFF for k in range(length))
        frames.append(Frame(arbitration_id, data, is_fd=is_fd, is_extended_id=extended))
    return frames


def frame_to_json(frame: Frame) -> list[Any]:
    return [frame.arbitration_id, frame.data.hex(), frame.is_fd, frame.is_extended_id]


def frame_from_json(item: list[Any]) -> Frame:
    return Frame(item[0], bytes.fromhex(item[1]), is_fd=item[2], is_extended_id=item[3])


def read_line(process: subprocess.Popen[str], timeout: float) -> str | None:
    """Next stdout line of ``process`` within ``timeout`` s, or None (timeout or EOF)."""
    assert process.stdout is not None
    with selectors.DefaultSelector() as selector:
        selector.register(process.stdout, selectors.EVENT_READ)
        if not selector.select(timeout):
            return None
    line = process.stdout.readline()
    return line.strip() if line else None


def _echo(config: dict[str, Any]) -> dict[str, Any]:
    count = config["count"]
    deadline = time.monotonic() + config.get("deadline_s", 20.0)
    echoed = 0
    with open_transport(config["kind"], config.get("channel"), **config.get("options", {})) as transport:
        print("READY", flush=True)
        while echoed < count and time.monotonic() < deadline:
            frame = transport.recv(timeout=0.2)
            if frame is None:
                continue
            transport.send(
                Frame(
                    frame.arbitration_id ^ ECHO_ID_XOR,
                    frame.data[::-1],
                    is_fd=frame.is_fd,
                    is_extended_id=frame.is_extended_id,
                )
            )
            echoed += 1
        # Give the last reply time to leave before the session/socket closes.
        time.sleep(config.get("linger_s", 0.2))
        counters = transport.counters
    return {"echoed": echoed, "sent": counters.sent, "received": counters.received}


def _drive(config: dict[str, Any]) -> dict[str, Any]:
    frames = frame_sequence(config["count"], config.get("fd", False))
    window = config.get("window", 1)
    reply_timeout = config.get("reply_timeout_s", 2.0)
    replies: list[Frame] = []
    with open_transport(config["kind"], config.get("channel"), **config.get("options", {})) as transport:
        print("READY", flush=True)
        for start in range(0, len(frames), window):
            chunk = frames[start : start + window]
            for frame in chunk:
                transport.send(frame)
            for _ in chunk:
                reply = transport.recv(timeout=reply_timeout)
                if reply is None:
                    break
                replies.append(reply)
        counters = transport.counters
    return {
        "replies": [frame_to_json(frame) for frame in replies],
        "sent": counters.sent,
        "received": counters.received,
    }


def _hold(config: dict[str, Any]) -> dict[str, Any]:
    with open_transport(config["kind"], config.get("channel"), **config.get("options", {})):
        print("READY", flush=True)
        time.sleep(config.get("deadline_s", 30.0))
    return {}


def _probe_udp_echo(config: dict[str, Any]) -> dict[str, Any]:
    import can  # only this mode needs raw python-can

    group = config["channel"]
    probe = can.Message(arbitration_id=0x321, data=b"\xaa\x55", is_extended_id=False)
    with can.Bus(interface="udp_multicast", channel=group, ignore_config=True) as raw:
        raw.send(probe)
        raw_own = raw.recv(0.5)
    with open_transport("udp_multicast", group) as transport:
        transport.send(Frame(0x321, b"\xaa\x55"))
        transport_own = transport.recv(0.5)
    return {
        "raw_receives_own": raw_own is not None and bytes(raw_own.data) == b"\xaa\x55",
        "raw_own_is_rx": None if raw_own is None else raw_own.is_rx,
        "transport_receives_own": transport_own is not None,
    }


MODES = {"echo": _echo, "drive": _drive, "hold": _hold, "probe_udp_echo": _probe_udp_echo}


def main(argv: list[str]) -> int:
    mode, config = argv[0], json.loads(argv[1])
    result = MODES[mode](config)
    print(json.dumps(result), flush=True)
    return 0


def test_frame_sequence_is_deterministic_and_valid() -> None:
    # Independent spot checks of the formula the multi-process tests rely on.
    frames = frame_sequence(10, fd=True)
    assert frames[0] == Frame(0x100, b"")
    assert frames[3] == Frame(0x18FF_0003, bytes([21, 34, 47]), is_extended_id=True)
    assert frames[2].is_fd and len(frames[2].data) == 64
    assert frames[7].is_fd and len(frames[7].data) == 12
    assert frame_sequence(10, fd=True) == frames
    assert [frame_from_json(frame_to_json(f)) for f in frames] == frames


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
