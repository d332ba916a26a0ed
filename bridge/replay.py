"""``fjr replay``: a run's controller fed its own record of the bus again, offline (docs/replay.md).

The controller host records every frame it handled, in the order it handled them
(``controller_bus.log``, bridge.results.spool.HandledFrames). Replay builds a fresh controller side
from the run's ``scenario.json`` — the same code the host runs, with no transport, no clock and no
plant — feeds it the received frames in that order, and compares every frame a cycle's answer
carries with the frame the host sent, bit for bit. The controller side is a pure function of the
frames it is given (its time is ``k · step_s``; a frame's arrival stamp only feeds the records'
``wall_s`` and feedback age), so the commands come out equal unless something else went in: a hidden
input (wall clock, a random source), another build of the controller, or an edited record.

Commands are matched in order: a cycle's answer joins a queue and each frame the record shows the
host sending takes the head of that queue. Frames the host sends of its own accord between frames
(a configuration resent every 0.5 s until acknowledged) are timed by its clock, not by the frames:
the replay sends each once, and a recorded repeat of one of them is counted, not compared. A bus
recorded by another tool (``candump -L can0``) works the same way once each frame's direction is
known: there, a frame the controller listens to (its profile's ``receive_ids``) is fed, any other
frame is one the controller sent.

With ``--set`` (a what-if) the same measurements go into another controller, open loop: what it
would have commanded, not what the plant would then have done.
"""

from __future__ import annotations

import binascii
import contextlib
import gc
import math
import os
import re
import time
from collections import deque
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bridge.cycle.assembly import make_controller_side
from bridge.protocol.profiles import get_profile
from bridge.results.jsonio import read_json, write_json
from bridge.results.spool import CONTROLLER_BUS_LOG
from bridge.scenario import Scenario
from bridge.transport import Frame
from bridge.transport.frame import STANDARD_ID_MAX, checked_frame, trusted_frame

#: Exit codes of ``fjr replay`` (0: every command equal).
EXIT_CANNOT_REPLAY = 2
EXIT_DIFFERS = 10

#: What a replay writes into its out folder.
REPLAY_FILES = ("replay.json", "replay.csv", "replay.png")

#: A candump -L line: ``(stamp) interface id#data`` (``id#R`` remote, ``id##<flags>data`` CAN FD),
#: and python-can's direction suffix `` R`` / `` T`` when it wrote the file.
_CANDUMP_LINE = re.compile(
    rb"^\((\d+\.\d+)\)[ \t]+\S+[ \t]+([0-9A-Fa-f]{1,8})(#{1,2})([0-9A-Fa-f]*|R[0-9A-Fa-f]?)"
    rb"(?:[ \t]+([RT]))?[ \t]*\r?$",
    re.MULTILINE,
)


class ReplayError(ValueError):
    """The folder or file cannot be replayed (what is missing or wrong, in one line)."""


#: A frame the controller sent, as the record holds it: (arbitration_id, data, is_fd,
#: is_extended_id, is_remote) — a tuple, compared field by field (a Frame costs ≈ 1 µs to build).
Sent = tuple[int, bytes, bool, bool, bool]


@dataclass(frozen=True)
class BusRecord:
    """Frames in the order they were handled: stamps (s), each a Frame the controller received or a
    :data:`Sent` tuple it sent, and True for the received ones."""

    path: Path
    stamps: list[float]
    frames: list[Any]
    received: list[bool]
    #: Where each frame's direction came from: "recorded" (the controller's own record) or
    #: "by id" (a log of another tool: the profile's receive_ids).
    direction: str


@contextlib.contextmanager
def _collector_paused() -> Iterator[None]:
    """No cyclic garbage collection inside: reading a record and the replay loop allocate hundreds of
    thousands of small, acyclic objects (frames, tuples), and each collection the allocations trigger
    scans every one kept so far (the reading took 0.13 s with the collector, 0.07 s without). What
    was kept is frozen afterwards, out of later collections' sight, as the hosts' loops do."""
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.freeze()
            gc.enable()


def read_bus_record(path: Path, receive_ids: Iterable[int] | None = None) -> BusRecord:
    """A bus log (candump ``.log``, or any format python-can reads: ``.blf``, ``.asc``, ``.trc`` …).

    ``receive_ids``: the ids the controller listens to; given, each frame's direction is taken from
    its id (a log of another tool: a drive's, a sniffer's); None, from the file's own direction
    marks (the controller's record, which has one on every line).
    """
    if not path.is_file():
        raise ReplayError(f"{path}: no such file")
    with _collector_paused():
        if path.suffix.lower() == ".log":
            stamps, frames, marks = read_candump(path.read_bytes(), path)
        else:
            stamps, frames, marks = _read_python_can(path)
    if receive_ids is None:
        # The controller's own record: its marks are the directions (and the readers made every
        # frame marked T a Sent tuple already).
        if None in marks:
            line = marks.index(None) + 1
            raise ReplayError(
                f"{path}: frame {line} has no direction mark (R/T): not the controller's own record; "
                "give the scenario (--scenario) to replay a log of another tool"
            )
        return BusRecord(path, stamps, frames, marks, "recorded")  # type: ignore[arg-type]
    listened = set(receive_ids)
    received = [_id_of(frame) in listened for frame in frames]
    frames = [_as_received(f) if rx else _as_sent(f) for f, rx in zip(frames, received, strict=True)]
    return BusRecord(path, stamps, frames, received, "by id")


def _id_of(frame: Frame | Sent) -> int:
    return frame[0] if type(frame) is tuple else frame.arbitration_id


def _as_sent(frame: Frame | Sent) -> Sent:
    if type(frame) is tuple:
        return frame
    return (frame.arbitration_id, frame.data, frame.is_fd, frame.is_extended_id, frame.is_remote)


def _as_received(frame: Frame | Sent) -> Frame:
    return frame if type(frame) is not tuple else sent_frame(frame)


def sent_frame(sent: Sent) -> Frame:
    """The Frame of a :data:`Sent` tuple (for reports)."""
    arbitration_id, data, is_fd, is_extended_id, is_remote = sent
    return trusted_frame(arbitration_id, data, is_fd, is_extended_id, 0.0, is_remote)


def _compiled_candump() -> Any:
    """bridge/transport/_native.c's parse_candump, where built and not turned off by FJR_NATIVE=0."""
    if os.environ.get("FJR_NATIVE", "1").strip() == "0":
        return None
    try:
        from bridge.transport._native import parse_candump
    except ImportError:  # not built here (no compiler or headers), or built before it existed
        return None
    return parse_candump


def read_candump(raw: bytes, path: Path) -> tuple[list[float], list[Frame | Sent], list[bool | None]]:
    """candump -L text: stamps, frames (a line marked T as a :data:`Sent` tuple), direction marks
    (True R, False T, None none). python-can's LogReader takes ≈ 10 µs a frame, more than the
    replay of a whole cycle may cost (docs/replay.md, "Speed"): the compiled reader takes the text
    in one pass, else the controller's own record (four fields a line) is split at once in Python;
    anything else, or a line either refuses, goes line by line (and a bad line is named)."""
    compiled = _compiled_candump()
    if compiled is not None:
        parsed = compiled(raw, Frame)
        if parsed is not None:
            return parsed
    return read_candump_python(raw, path)


def read_candump_python(raw: bytes, path: Path) -> tuple[list[float], list[Frame | Sent], list[bool | None]]:
    """:func:`read_candump` in Python: the reference of the compiled reader, and what names a bad line."""
    tokens = raw.split()
    lines = [line for line in raw.split(b"\n") if line.strip()]
    if tokens and len(tokens) == 4 * len(lines):
        stamps, frames, marks = tokens[0::4], tokens[2::4], tokens[3::4]
        if set(marks) <= {b"R", b"T"} and all(stamp[:1] == b"(" for stamp in stamps):
            try:
                return _parsed(stamps, frames, marks)
            except ValueError:
                pass  # (the line-by-line reading names the line)
    return _read_candump_lines(raw, path)


def _parsed(
    stamps: list[bytes], texts: list[bytes], marks: list[bytes]
) -> tuple[list[float], list[Frame | Sent], list[bool | None]]:
    """The controller's record, split: a frame it received becomes a Frame (the same Frame object
    for the same text: a Sync's 256 values, a status that did not change), one it sent a tuple."""
    unhexlify = binascii.unhexlify
    frames: list[Frame | Sent] = []
    append = frames.append
    cache: dict[bytes, Frame] = {}
    for text, mark in zip(texts, marks, strict=True):
        if mark == b"R":
            frame = cache.get(text)
            if frame is None:
                ident, _, data = text.partition(b"#")
                if data[:1] in (b"#", b"R") or len(ident) > 3:
                    frame = _frame(ident, data)
                else:
                    payload = unhexlify(data)
                    frame_id = int(ident, 16)
                    if frame_id > STANDARD_ID_MAX or len(payload) > 8:
                        raise ValueError(text)
                    frame = trusted_frame(frame_id, payload)
                if len(cache) < 65536:
                    cache[text] = frame
            append(frame)
            continue
        ident, _, data = text.partition(b"#")
        if data[:1] in (b"#", b"R") or len(ident) > 3:
            append(_as_sent(_frame(ident, data)))
            continue
        payload = unhexlify(data)
        frame_id = int(ident, 16)
        if frame_id > STANDARD_ID_MAX or len(payload) > 8:
            raise ValueError(text)
        append((frame_id, payload, False, False, False))
    received: list[bool | None] = [mark == b"R" for mark in marks]
    return [float(stamp[1:-1]) for stamp in stamps], frames, received


def _frame(ident: bytes, data: bytes) -> Frame:
    """One frame of candump's text: ``ID#DATA``, ``ID#R`` (remote), ``ID##<flags>DATA`` (CAN FD);
    an 8-digit id is extended. Checked as any frame from outside (FrameError: ValueError)."""
    fd = data[:1] == b"#"
    remote = data[:1] == b"R"
    payload = b"" if remote else binascii.unhexlify(data[2:] if fd else data)
    return checked_frame(int(ident, 16), payload, fd, len(ident) > 3, 0.0, remote)


def _read_candump_lines(raw: bytes, path: Path) -> tuple[list[float], list[Frame | Sent], list[bool | None]]:
    stamps: list[float] = []
    frames: list[Frame | Sent] = []
    marks: list[bool | None] = []
    number = 0
    for line in raw.splitlines():
        number += 1
        if not line.strip():
            continue
        match = _CANDUMP_LINE.match(line)
        try:
            if match is None:
                raise ValueError("not a candump -L line")
            stamp, ident, hashes, data, mark = match.groups()
            frame = _frame(ident, (b"#" if len(hashes) == 2 else b"") + data)
            frames.append(_as_sent(frame) if mark == b"T" else frame)
        except (ValueError, binascii.Error) as exc:
            text = line.decode(errors="replace")[:80]
            why = str(exc) if match is not None else "not a candump -L line"
            raise ReplayError(f"{path}:{number}: {why}: {text!r}") from None
        stamps.append(float(stamp))
        marks.append(None if not mark else mark == b"R")
    return stamps, frames, marks


def _read_python_can(path: Path) -> tuple[list[float], list[Frame | Sent], list[bool | None]]:
    import can

    stamps: list[float] = []
    frames: list[Frame | Sent] = []
    marks: list[bool | None] = []
    try:
        reader = can.LogReader(str(path))
    except (ValueError, NotImplementedError) as exc:
        raise ReplayError(f"{path}: not a bus log python-can reads ({exc})") from None
    with reader:
        for message in reader:
            if message.is_error_frame:
                continue
            try:
                frame = checked_frame(
                    message.arbitration_id,
                    bytes(message.data),
                    message.is_fd,
                    message.is_extended_id,
                    0.0,
                    message.is_remote_frame,
                )
            except ValueError as exc:
                raise ReplayError(f"{path}: frame {len(frames) + 1}: {exc}") from None
            frames.append(frame if message.is_rx else _as_sent(frame))
            stamps.append(float(message.timestamp))
            marks.append(message.is_rx)
    return stamps, frames, marks


@dataclass
class Difference:
    """The first frame the replayed controller sent that is not the one the host sent."""

    cycle: int | None
    arbitration_id: int
    recorded: Frame | None
    replayed: Frame | None
    #: Where in the record (0-based frame index), and what went wrong, in words.
    record_index: int | None
    what: str


@dataclass
class ReplayResult:
    """What a replay found: the counts replay.json reports, the first difference, the side it ran."""

    cycles: int = 0
    commands_compared: int = 0
    commands_equal: int = 0
    frames_fed: int = 0
    frames_recorded_sent: int = 0
    #: Frames the host sent of its own accord again (resends timed by its clock): counted, not compared.
    resent: int = 0
    differences: int = 0
    first_difference: Difference | None = None
    loop_s: float = 0.0
    #: The measurement of each step the controller made, in order (that of the record's rows).
    inputs: list[Any] = field(default_factory=list)
    side: Any = None


class _NoBudget:
    """The cycle budget's interface, measuring nothing: a replay has no cycle time to account for.
    Its two methods are C builtins that ignore what they are given (a Python no-op costs ≈ 0.1 µs
    a call, and a cycle makes a dozen)."""

    lap = staticmethod(id)
    end_cycle = staticmethod(tuple)


def _cycle_being_answered(side: Any) -> int:
    """The cycle a host's command answers when the replay answered none: the one the latest Sync
    announced (fjr), else the one after the last answered."""
    last = side.last_cycle if side.last_cycle is not None else -1
    announced = side.last_sync_cycle
    return announced if announced is not None and announced > last else last + 1


def _key(frame: Frame) -> Sent:
    return (frame.arbitration_id, bytes(frame.data), frame.is_fd, frame.is_extended_id, frame.is_remote)


def replay_frames(
    scenario: Scenario,
    record: BusRecord,
    native: bool | None = None,
    clock_offset_s: float = 0.0,
) -> ReplayResult:
    """Feed ``record``'s received frames to a fresh controller side of ``scenario``; compare every
    frame its cycles answer with what the record shows sent (see the module's description)."""
    with _collector_paused():
        # The common case first: every frame the replay sends is the next one the record shows sent.
        # Anything else (a difference, a resend, a lag) and the replay runs again, frame by frame.
        for loop in (_replay_equal, _replay_loop):
            side = make_controller_side(scenario, native=native)
            side.budget = _NoBudget()
            if scenario.timing.mode == "realtime" and hasattr(side, "sync_period_s"):
                side.sync_period_s = scenario.timing.step_s  # as the host: SYNC from the master's clock
            result = loop(side, ReplayResult(side=side), record, clock_offset_s)
            if result is not None:
                return result
    raise AssertionError("the frame-by-frame replay always gives a result")


def _with_due_sync(replies: list[Frame], take_due: Any) -> list[Frame]:
    """An answer and the SYNC a CANopen master's host sends after it in realtime (its clock's), as
    the host does (bridge.hosts.controller_host)."""
    if take_due is not None:
        due = take_due()
        if due is not None:
            return [*replies, due[1]]
    return replies


def _replay_equal(
    side: Any, result: ReplayResult, record: BusRecord, clock_offset_s: float
) -> ReplayResult | None:
    """:func:`replay_frames` when the record is what the replay sends, in order and nothing else:
    each frame the replayed controller sends is compared with the record's next sent frame, no
    queue. None at the first that is not (the frame-by-frame loop then finds and names it)."""
    received, frames, stamps = record.received, record.frames, record.stamps
    sent = [frame for frame, is_rx in zip(frames, received, strict=True) if not is_rx]
    if not sent:
        return None
    end = len(received) - received[::-1].index(False)  # after the host's last send
    position, total = 0, len(sent)
    on_frame = side.on_frame
    keep = result.inputs.append
    take_due = getattr(side, "take_due_sync", None)
    started = time.perf_counter()
    compared = fed = cycles = 0
    replies = side.startup_frames()
    for frame, is_rx, stamp in zip(frames[:end], received, stamps, strict=False):
        if replies:
            if position + len(replies) > total:
                return None
            for reply in replies:
                recorded = sent[position]
                if (
                    reply.data != recorded[1]
                    or reply.arbitration_id != recorded[0]
                    or reply.is_fd != recorded[2]
                    or reply.is_extended_id != recorded[3]
                    or reply.is_remote != recorded[4]
                ):
                    return None
                position += 1
        if not is_rx:
            replies = None
            continue
        fed += 1
        replies = on_frame(frame, stamp - clock_offset_s)
        if replies:
            replies = _with_due_sync(replies, take_due)
            if side.cycles_done != cycles:
                cycles = side.cycles_done
                keep(side.last_measurement)
                compared += len(replies)
    if replies or position != total:
        return None
    result.loop_s = time.perf_counter() - started
    result.cycles = side.cycles_done
    result.commands_compared = result.commands_equal = compared
    result.frames_fed = fed
    result.frames_recorded_sent = total
    return result


def _replay_loop(side: Any, result: ReplayResult, record: BusRecord, clock_offset_s: float) -> ReplayResult:
    """The loop of :func:`replay_frames` (see there)."""
    take_due = getattr(side, "take_due_sync", None)
    # What the host sends of its own accord (configuration, resends): once, then counted.
    own_accord: set[Sent] = set()
    expected: deque[tuple[int | None, Frame]] = deque()
    for frame in side.startup_frames():
        own_accord.add(_key(frame))
        expected.append((None, frame))
    received, frames, stamps = record.received, record.frames, record.stamps
    sent_at = [i for i, is_rx in enumerate(received) if not is_rx]
    # Frames after the host's last send were never answered in the record (the run ended there).
    end = sent_at[-1] + 1 if sent_at else 0
    result.frames_recorded_sent = len(sent_at)
    on_frame = side.on_frame
    keep = result.inputs.append
    push = expected.extend
    head_of = expected.popleft
    started = time.perf_counter()
    compared = equal = resent = fed = 0
    first: Difference | None = None
    differences = 0
    cycles = 0
    for index, frame, is_rx, stamp in zip(range(end), frames, received, stamps, strict=False):
        if is_rx:
            fed += 1
            replies = on_frame(frame, stamp - clock_offset_s)
            if replies:
                replies = _with_due_sync(replies, take_due)
                if side.cycles_done != cycles:
                    cycles = side.cycles_done
                    k = side.last_cycle
                    keep(side.last_measurement)
                    push([(k, reply) for reply in replies])
                else:
                    for reply in replies:  # not a cycle's answer: a configuration step, a reconfiguration
                        own_accord.add(_key(reply))
                        expected.append((None, reply))
            continue
        # A frame the host sent (a Sent tuple): the head of what the replay answered, or a resend.
        if expected:
            k, head = expected[0]
            if (
                head.data == frame[1]
                and head.arbitration_id == frame[0]
                and head.is_fd == frame[2]
                and head.is_extended_id == frame[3]
                and head.is_remote == frame[4]
            ):
                head_of()
                if k is not None:
                    compared += 1
                    equal += 1
                continue
        if frame in own_accord:
            resent += 1
            continue
        differences += 1
        if expected:
            k, head = head_of()
            if k is not None:
                compared += 1
            if first is None:
                first = Difference(k, frame[0], sent_frame(frame), head, index, "a different frame")
        elif first is None:
            first = Difference(
                _cycle_being_answered(side), frame[0], sent_frame(frame), None, index,
                "the host sent a frame the replayed controller did not",
            )  # fmt: skip
    for k, head in expected:  # answered by the replay, never sent by the host
        if k is None:
            continue
        compared += 1
        differences += 1
        if first is None:
            first = Difference(
                k, head.arbitration_id, None, head, None, "the replay sent a frame the host did not"
            )
    result.loop_s = time.perf_counter() - started
    result.cycles = side.cycles_done
    result.commands_compared, result.commands_equal = compared, equal
    result.resent, result.frames_fed = resent, fed
    result.differences, result.first_difference = differences, first
    return result


# -- the run folder --------------------------------------------------------------------------------
@dataclass
class ReplaySource:
    """What a replay reads: the scenario, the bus record, the recorded controller rows (if any)."""

    scenario: Scenario
    record: BusRecord
    native: bool | None
    clock_offset_s: float
    folder: Path | None
    _rows: tuple[list[str], Any] | None = field(default=None, init=False, repr=False)

    @property
    def recorded(self) -> tuple[list[str], Any] | None:
        """controller.csv as (columns, rows), read on first use (None: the folder has none, or it
        cannot be read — the table then lacks the recorded torques; the frames still compare)."""
        if self._rows is None and self.folder is not None and (self.folder / "controller.csv").exists():
            self._rows = _read_controller_csv(self.folder / "controller.csv")
        return self._rows


def _read_controller_csv(path: Path) -> tuple[list[str], Any] | None:
    """By pyarrow's CSV reader (the records module's csv reading takes 0.3 s for 20 000 rows)."""
    import numpy as np
    import pyarrow as pa
    import pyarrow.csv as pa_csv

    try:
        table = pa_csv.read_csv(path)
    except (pa.ArrowInvalid, OSError):
        return None
    columns = list(table.column_names)
    rows = np.column_stack([table.column(name).to_numpy().astype(float) for name in columns])
    return columns, rows


def load_source(source: Path, scenario_path: Path | None = None) -> ReplaySource:
    """A run folder (its controller_bus.log, scenario.json, controller.json / .csv), or a bus log of
    another tool with ``scenario_path``. ReplayError names what is missing."""
    from bridge.hosts.main import load_any
    from bridge.scenario import ScenarioError

    if source.is_dir():
        folder, log = source, source / CONTROLLER_BUS_LOG
    elif source.is_file():
        folder, log = None, source
    else:
        raise ReplayError(f"{source}: no such run folder or bus log")
    scenario_file = scenario_path or (folder / "scenario.json" if folder else None)
    if scenario_file is None:
        raise ReplayError(f"{source}: a bus log on its own needs the run's scenario (--scenario FILE)")
    if not scenario_file.exists() and scenario_path is None:
        raise ReplayError(
            f"{source}: no scenario.json (the scenario the controller ran: every run folder of fjr run "
            "and fjr controller has one; give one with --scenario)"
        )
    try:
        scenario = load_any(scenario_file)
    except ScenarioError as exc:
        raise ReplayError(str(exc)) from None
    if scenario.transport.kind == "inprocess" and folder is not None and not log.exists():
        raise ReplayError(
            f"{source}: an in-process run hands values over, not frames: there is no bus to replay"
        )
    if folder is not None and not log.exists():
        bus = " (bus.log is the drive's view of the bus, not the order the controller handled it)"
        raise ReplayError(
            f"{source}: no {CONTROLLER_BUS_LOG}, the controller's record of the frames it handled"
            + (bus if (folder / "bus.log").exists() else "")
            + "; runs with outputs.bus_log = false, --no-bus-log or from before fjr-hil recorded it have none"
        )
    info = read_json(folder / "controller.json") if folder is not None else {}
    native = {"native": True, "python": False}.get(info.get("controller_implementation", ""))
    own = folder is not None and scenario_path is None
    receive_ids = None if own else get_profile(scenario.drive.profile).receive_ids(scenario, "controller")
    record = read_bus_record(log, receive_ids)
    if not any(record.received):
        raise ReplayError(f"{log}: no frame the controller received")
    offset = float(info.get("bus_log_clock_offset_s", 0.0)) if own else 0.0
    return ReplaySource(scenario, record, native, offset, folder)


def frame_text(frame: Frame | None) -> str | None:
    if frame is None:
        return None
    data = "R" if frame.is_remote else bytes(frame.data).hex().upper()
    return f"{frame.arbitration_id:03X}#{data}"


def _decoded(decoder: Any, frame: Frame | None) -> dict[str, Any] | None:
    if frame is None or decoder is None:
        return None
    try:
        decoded = decoder.decode(frame.arbitration_id, bytes(frame.data), frame.is_remote)
    except Exception as exc:  # a frame the profile's decoder refuses is shown raw, with why
        return {"error": str(exc)}
    if decoded is None:
        return None
    return {"message": decoded.message, "signals": decoded.signals}


def _row_index(columns: list[str], rows: Any, k: int) -> int | None:
    """Which row of a controller record (column ``k``) is cycle ``k``."""
    if rows is None or not len(rows) or "k" not in columns:
        return None
    column = columns.index("k")
    return next((i for i in range(len(rows)) if rows[i][column] == k), None)


def _row_at(columns: list[str], rows: Any, k: int) -> dict[str, float] | None:
    """The row of cycle ``k`` of a controller record, by name."""
    index = _row_index(columns, rows, k)
    if index is None:
        return None
    return {name: float(value) for name, value in zip(columns, rows[index], strict=True)}


def _measurement_values(measurement: Any) -> list[float]:
    """q, qd, qm, qmd of every joint, in that order (a Measurement holds lists or arrays)."""
    return [
        float(v) for part in (measurement.q, measurement.qd, measurement.qm, measurement.qmd) for v in part
    ]


def describe(result: ReplayResult, source: ReplaySource, scenario: Scenario) -> dict[str, Any]:
    """replay.json: the counts, and the first difference with both frames and the state there."""
    first = result.first_difference
    side = result.side
    report: dict[str, Any] = {
        "source": str(source.record.path),
        "scenario": scenario.name,
        "profile": scenario.drive.profile,
        "controller_implementation": side.controller.implementation,
        "direction": source.record.direction,
        "cycles": result.cycles,
        "commands_compared": result.commands_compared,
        "commands_equal": result.commands_equal,
        "differences": result.differences,
        "frames_fed": result.frames_fed,
        "frames_recorded_sent": result.frames_recorded_sent,
        "resent_frames_not_compared": result.resent,
        "loop_s": result.loop_s,
        "cycles_per_s": result.cycles / result.loop_s if result.loop_s > 0 else None,
        "first_difference": None,
    }
    if first is None:
        return report
    decoder = None
    try:
        decoder = get_profile(scenario.drive.profile).frame_decoder(scenario)
    except Exception:  # the decoded values are an aid; the raw frames are the finding
        decoder = None
    replay_columns = list(side.record.columns)
    difference: dict[str, Any] = {
        "cycle": first.cycle,
        "t_s": None if first.cycle is None else first.cycle * scenario.timing.step_s,
        "what": first.what,
        "arbitration_id": f"0x{first.arbitration_id:03X}",
        "record_frame_index": first.record_index,
        "recorded": {"frame": frame_text(first.recorded), "decoded": _decoded(decoder, first.recorded)},
        "replayed": {"frame": frame_text(first.replayed), "decoded": _decoded(decoder, first.replayed)},
    }
    if first.cycle is not None:
        rows = side.record.data
        index = _row_index(replay_columns, rows, first.cycle)
        if index is not None and index < len(result.inputs):
            values = _measurement_values(result.inputs[index])
            names = [
                f"{name}[{j}]" for name in ("q", "qd", "qm", "qmd") for j in range(1, scenario.n_joint + 1)
            ]
            difference["measurement"] = dict(zip(names, values, strict=True))
        difference["controller_state_replayed"] = _row_at(replay_columns, rows, first.cycle)
        if source.recorded is not None:
            difference["controller_state_recorded"] = _row_at(*source.recorded, first.cycle)
    report["first_difference"] = difference
    return report


def last_line(report: dict[str, Any], what_if: bool) -> str:
    first = report["first_difference"]
    counts = f"{report['commands_equal']} of {report['commands_compared']} commands equal bit for bit"
    if first is None:
        return f"replayed {report['cycles']} cycles: {counts}"
    where = (
        "at start-up" if first["cycle"] is None else f"at cycle {first['cycle']} (t = {first['t_s']:.3f} s)"
    )
    frames = f"recorded {first['recorded']['frame']}, replayed {first['replayed']['frame']}"
    prefix = "what-if (open loop): the commands differ from the recorded ones" if what_if else "differs"
    return f"{prefix}: first {where}, {first['arbitration_id']}: {frames}; {counts}"


def write_table(path: Path, result: ReplayResult, source: ReplaySource, scenario: Scenario) -> Path:
    """replay.csv: per replayed cycle k, t, the measurement given, the recorded and replayed torque."""
    n = scenario.n_joint
    side = result.side
    columns = list(side.record.columns)
    rows = side.record.data
    k_index = columns.index("k")
    u_index = [columns.index(f"u[{j}]") for j in range(1, n + 1)]
    recorded_u: dict[int, list[float]] = {}
    if source.recorded is not None:
        rec_columns, rec_rows = source.recorded
        if "k" in rec_columns and all(f"u[{j}]" in rec_columns for j in range(1, n + 1)):
            rk = rec_columns.index("k")
            ru = [rec_columns.index(f"u[{j}]") for j in range(1, n + 1)]
            recorded_u = {int(row[rk]): [float(row[i]) for i in ru] for row in rec_rows}
    inputs = result.inputs
    header = ["k", "t"]
    for name in ("q", "qd", "qm", "qmd"):
        header += [f"{name}[{j}]" for j in range(1, n + 1)]
    header += [f"u_recorded[{j}]" for j in range(1, n + 1)] + [f"u_replayed[{j}]" for j in range(1, n + 1)]
    nan = [math.nan] * n
    lines = [",".join(header)]
    for index, row in enumerate(rows):
        k = int(row[k_index])
        given = _measurement_values(inputs[index]) if index < len(inputs) else [math.nan] * 4 * n
        values = [k, k * scenario.timing.step_s, *given]
        values += recorded_u.get(k, nan) + [float(row[i]) for i in u_index]
        lines.append(",".join(map(repr, map(float, values))))
    path.write_text("\n".join(lines) + "\n")
    return path


def plot(path: Path, table: Path, scenario: Scenario, what: str) -> Path:
    """replay.png: per joint, the recorded command and the replayed one over each other."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    data = np.genfromtxt(table, delimiter=",", names=True)
    n = scenario.n_joint
    figure, axes = plt.subplots(n, 1, figsize=(9, 2.6 * n), sharex=True, squeeze=False)
    for j in range(1, n + 1):
        axis = axes[j - 1][0]
        axis.plot(data["t"], data[f"u_recorded{j}"], label="recorded (closed loop)", linewidth=1.0)
        axis.plot(data["t"], data[f"u_replayed{j}"], label=what, linewidth=1.0, linestyle="--")
        axis.set_ylabel(f"u[{j}] (N·m)")
        axis.grid(True, alpha=0.3)
        axis.legend(loc="upper right", fontsize=8)
    axes[-1][0].set_xlabel("t (s)")
    figure.suptitle(
        f"{scenario.name}: commanded torque on the recorded measurements (open loop: the plant "
        "would have reacted differently)",
        fontsize=9,
    )
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return path


def run_replay(
    source_path: Path,
    out_dir: Path | None,
    assignments: Sequence[str] = (),
    scenario_path: Path | None = None,
) -> tuple[int, str, dict[str, Any]]:
    """``fjr replay``: (exit code, last line, replay.json). ReplayError for what cannot be replayed."""
    from bridge.scenario import ScenarioError, assignment_overrides

    source = load_source(source_path, scenario_path)
    scenario = source.scenario
    what_if = bool(assignments)
    if what_if:
        try:
            scenario = scenario.with_overrides(**assignment_overrides(assignments))
        except ScenarioError as exc:
            raise ReplayError(str(exc)) from None
    if out_dir is None:
        base = source.folder if source.folder is not None else source.record.path.parent
        out_dir = base / ("what-if" if what_if else "replay")
    out_dir.mkdir(parents=True, exist_ok=True)
    for stale in REPLAY_FILES:
        (out_dir / stale).unlink(missing_ok=True)
    native = source.native if not what_if else None
    result = replay_frames(scenario, source.record, native=native, clock_offset_s=source.clock_offset_s)
    report = describe(result, source, scenario)
    report["what_if"] = list(assignments)
    table = write_table(out_dir / "replay.csv", result, source, scenario)
    report["table"] = table.name
    if what_if:
        label = "replayed with " + ", ".join(assignments)
        report["plot"] = plot(out_dir / "replay.png", table, scenario, label).name
        report["note"] = (
            "open loop: the recorded measurements into another controller; the plant would have "
            "reacted to its commands, so what it measured afterwards would have differed"
        )
    if report["commands_compared"] == 0:
        code = EXIT_CANNOT_REPLAY
        line = f"{source.record.path}: nothing to compare: the record holds no command the controller sent"
    else:
        code = 0 if report["first_difference"] is None else EXIT_DIFFERS
        line = last_line(report, what_if)
    report["exit_code"] = code
    write_json(out_dir / "replay.json", report)
    return code, line, report
