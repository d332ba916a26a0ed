"""The MCAP recording of a run: its channels, their JSON schemas, and how a host's records become them.

Written with foxglove-sdk (``foxglove.open_mcap``), never by hand. Every message's log time is the
**simulated** time (ns), so Foxglove's time line is the run's; the wall clock is a field:

- ``/can/<stream>``: every bus frame, raw (``id``, ``remote``, ``dlc``, ``data``, ``direction``,
  ``node``, ``wall_s``), ``<stream>`` the last segment of the frame's Zenoh key (``torque_command``,
  ``feedback_compact``, ``tpdo2`` …; ``unknown`` for an id the profile does not know);
- ``/decoded/<Message>``: the same frame read by its profile's source of truth (DBC / EDS / the MIT
  layout) in SI units, one channel per message;
- ``/record/plant``, ``/record/controller``: a host's per-cycle record (the CSV's columns), in the
  hosts' parts; ``/joints`` in run.mcap: the two joined on ``k``, the columns of timeseries.csv;
- ``/events``: ``foxglove.Log`` — drive state changes, EMCYs and drive errors, fault injections,
  watchdog trips, the verdict.

A frame's simulated time comes from the drive's cycle starts (plant.csv ``k, t, wall_s``): between
the starts of cycles k and k+1 it is interpolated, so a frame sits inside the cycle it belongs to in
lockstep as in realtime. Frames are placed by their candump stamp (µs), so a run's own recording and
``fjr export`` of its files agree to the nanosecond (docs/results.md).
"""

from __future__ import annotations

import functools
import json
import math
import os
import struct
import sys
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from typing import Any

from bridge.results.spool import FLAG_EXTENDED, FLAG_FD, FLAG_REMOTE, FLAG_RX

RECORDING_FORMAT = "fjr-hil/recording/1"

#: The parts each host's spool writes during the run, by host; fjr run joins them into run.mcap.
PART_FILES = {"drive": "drive.mcap", "controller": "controller.mcap"}
RUN_MCAP = "run.mcap"
#: The recording is flushed (a chunk closed) at least this often: a killed host loses at most this.
FLUSH_S = 1.0


FRAME_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "fjr.CanFrame",
    "description": "One CAN frame as it was on the bus (bus.log), at the simulated time of its cycle",
    "type": "object",
    "properties": {
        "id": {"type": "integer", "minimum": 0, "description": "arbitration id"},
        "remote": {"type": "boolean", "description": "remote (RTR) frame"},
        "dlc": {"type": "integer", "minimum": 0, "maximum": 64, "description": "data length, bytes"},
        "data": {"type": "array", "items": {"type": "integer", "minimum": 0, "maximum": 255}},
        "direction": {"enum": ["tx", "rx"], "description": "sent or received by the recording host"},
        "node": {"type": ["integer", "null"], "description": "drive node, null for a broadcast"},
        "extended": {"type": "boolean"},
        "fd": {"type": "boolean"},
        "wall_s": {"type": "number", "description": "wall clock (epoch s, µs), as in bus.log"},
    },
    "required": ["id", "remote", "dlc", "data", "direction"],
}

LEVELS = {"debug": "Debug", "info": "Info", "warning": "Warning", "error": "Error", "fatal": "Fatal"}


def _json_value(value: float) -> float | None:
    return None if value != value or value in (math.inf, -math.inf) else value


def record_schema(name: str, columns: Sequence[str], arrays: bool = True) -> dict[str, Any]:
    """Per-cycle columns as number fields (null: not recorded that cycle), ``q[1]``… also as arrays
    ``q`` (Foxglove plots ``/joints.q[0]``) unless ``arrays`` is False (the hosts' parts)."""
    properties: dict[str, Any] = {c: {"type": ["number", "null"]} for c in columns}
    for prefix in _array_prefixes(columns) if arrays else ():
        properties[prefix] = {"type": "array", "items": {"type": ["number", "null"]}}
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": name,
        "type": "object",
        "properties": properties,
        "required": list(columns),
    }


def _array_prefixes(columns: Sequence[str]) -> dict[str, list[int]]:
    arrays: dict[str, list[int]] = {}
    for i, column in enumerate(columns):
        if column.endswith("]") and "[" in column:
            arrays.setdefault(column[: column.index("[")], []).append(i)
    return arrays


def decoded_schema(message: str, signals: dict[str, Any], units: dict[str, str]) -> dict[str, Any]:
    def kind(value: Any) -> str:
        return "string" if isinstance(value, str) else "integer" if isinstance(value, int) else "number"

    properties: dict[str, Any] = {
        "id": {"type": "integer"},
        "node": {"type": ["integer", "null"]},
        "direction": {"enum": ["tx", "rx"]},
    }
    for name, value in signals.items():
        properties[name] = {"type": [kind(value), "number"] if kind(value) == "integer" else kind(value)}
        if name in units:
            properties[name]["description"] = units[name]
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": message,
        "type": "object",
        "properties": properties,
    }


_FRAME_JSON = (
    '{{"id":{},"remote":{},"dlc":{},"data":[{}],"direction":"{}","node":{},'
    '"extended":{},"fd":{},"wall_s":{}}}'
)
_BOOL = ("false", "true")


def log_message(log_time_ns: int, level: str, name: str, text: str) -> bytes:
    """A foxglove.Log, encoded (protobuf, the SDK's own schema)."""
    from foxglove import messages

    sec, nsec = divmod(log_time_ns, 1_000_000_000)
    log = messages.Log(
        timestamp=messages.Timestamp(sec=sec, nsec=nsec),
        level=getattr(messages.LogLevel, LEVELS[level]),
        message=text,
        name=name,
    )
    return bytes(log.encode())


def dumps(message: dict[str, Any]) -> bytes:
    # repr floats (json's): the exact value reads back, so a recording equals its CSV bit for bit.
    return json.dumps(message, separators=(",", ":"), allow_nan=False).encode()


def candump_seconds(stamp: float) -> float:
    """A stamp as bus.log carries it (python-can's candump writer: ``%f``, µs)."""
    return float(f"{stamp:f}")


class Sink:
    """One MCAP file written by foxglove-sdk, channels by topic, each message also handed to
    ``forward`` (the live view) when given. The file gets a chunk at least every FLUSH_S."""

    def __init__(self, path: str, forward: Callable[[str, tuple, bytes, int], None] | None = None) -> None:
        import foxglove
        from foxglove.mcap import MCAPCompression, MCAPWriteOptions

        self._foxglove = foxglove
        self.path = path
        self.context = foxglove.Context()  # one per file: never the SDK's default (a live server's)
        self.writer = foxglove.open_mcap(
            path,
            allow_overwrite=True,
            context=self.context,
            writer_options=MCAPWriteOptions(compression=MCAPCompression.Zstd, chunk_size=1 << 20),
        )
        self.channels: dict[str, Any] = {}
        self.definitions: dict[str, tuple] = {}
        self.forward = forward
        self.messages = 0

    def channel(
        self, topic: str, schema_name: str, schema: bytes, schema_encoding: str = "jsonschema",
        message_encoding: str = "json",
    ) -> None:  # fmt: skip
        if topic in self.channels:
            return
        fg = self._foxglove
        self.channels[topic] = fg.Channel(
            topic,
            schema=fg.Schema(name=schema_name, encoding=schema_encoding, data=schema),
            message_encoding=message_encoding,
            context=self.context,
        )
        self.definitions[topic] = (schema_name, schema_encoding, schema, message_encoding)

    def json_channel(self, topic: str, schema: dict[str, Any]) -> None:
        if topic not in self.channels:
            self.channel(topic, schema["title"], json.dumps(schema).encode())

    def log(self, topic: str, data: bytes, log_time_ns: int) -> None:
        self.channels[topic].log(data, log_time=log_time_ns)
        self.messages += 1
        if self.forward is not None:
            self.forward(topic, self.definitions[topic], data, log_time_ns)

    def event(self, log_time_ns: int, level: str, name: str, text: str) -> None:
        if "/events" not in self.channels:
            from foxglove import messages

            schema = messages.Log.get_schema()
            self.channel("/events", schema.name, schema.data, schema.encoding, "protobuf")
        self.log("/events", log_message(log_time_ns, level, name, text), log_time_ns)

    def flush(self) -> None:
        self.writer.flush()

    def metadata(self, name: str, values: dict[str, str]) -> None:
        self.writer.write_metadata(name, values)

    def attach(self, name: str, media_type: str, data: bytes, log_time_ns: int = 0) -> None:
        self.writer.attach(
            log_time=log_time_ns, create_time=log_time_ns, name=name, media_type=media_type, data=data
        )

    def close(self) -> None:
        self.writer.close()


class CycleClock:
    """Simulated time (ns) of a wall-clock stamp, from the cycle starts (epoch s) of the drive."""

    def __init__(self) -> None:
        self.starts: deque[tuple[float, int]] = deque()  # (wall epoch s, simulated ns), in order
        self.final = False

    def add(self, wall_epoch_s: float, t_s: float) -> None:
        if wall_epoch_s == wall_epoch_s:  # a cycle without its stamp (NaN) cannot place frames
            self.starts.append((wall_epoch_s, round(t_s * 1e9)))

    def covers(self, stamp: float) -> bool:
        """Whether the time of ``stamp`` is settled (a later cycle start is known, or no more come)."""
        return self.final or (bool(self.starts) and self.starts[-1][0] > stamp)

    def log_time(self, stamp: float) -> int:
        starts = self.starts
        if not starts:
            return 0
        while len(starts) > 1 and starts[1][0] <= stamp:
            starts.popleft()  # frames come in time order: earlier cycles are done with
        wall, t_ns = starts[0]
        if stamp < wall:  # before the first cycle (start-up): the time line starts at 0
            return max(0, t_ns - round((wall - stamp) * 1e9))
        if len(starts) == 1:  # after the last cycle start: wall seconds
            return t_ns + round((stamp - wall) * 1e9)
        next_wall, next_t = starts[1]
        return t_ns + round((stamp - wall) / (next_wall - wall) * (next_t - t_ns))


def stream_and_node(key: str | None) -> tuple[str, int | None]:
    """``fjr/<robot>/…/n2/torque_command`` → (``torque_command``, 2); broadcast keys: node None."""
    if key is None:
        return "unknown", None
    parts = key.split("/")
    node = parts[-2]
    return parts[-1], int(node[1:]) if node.startswith("n") and node[1:].isdigit() else None


class HostRecording:
    """What one host's records become in its part of the recording (live in its spool, or from its
    files in ``fjr export``): frames placed on the simulated time line, records, events.

    ``scenario``: the resolved scenario (bridge.scenario.Scenario); frames decoded by its profile.
    """

    def __init__(self, sink: Sink, scenario: Any, clock_offset_s: float | None) -> None:
        from bridge.protocol.profiles import get_profile

        self.sink = sink
        self.offset = clock_offset_s
        self.key_map = get_profile(scenario.drive.profile).key_map(scenario)
        self.clock = CycleClock()
        self.pending: deque[tuple[float, int, int, bytes]] = deque()
        self._topics: dict[int, tuple[str, int | None]] = {}
        self._record_columns: dict[str, list[str]] = {}
        self._drive_states: list[float] | None = None
        self._fault_events = sorted(
            ((event.at_s, event) for event in scenario.faults.event), key=lambda pair: pair[0]
        )
        self.frames_written = 0
        # The part is written in log-time order (so it is joined by streaming, not sorting): with a
        # bus log, a plant row waits until the frames up to its cycle start have come (they come in
        # bus.log's order, ~0.35 s after their time, the rows up to 1 s before).
        self.held: deque[tuple[float, int, str, bytes, list[tuple[int, str, str, str]]]] = deque()
        self.frames_through = -math.inf
        self.final = False

    # ---- frames ---------------------------------------------------------------------------
    def frames(self, frames: Sequence[tuple[float, int, int, bytes]]) -> None:
        """(epoch stamp s, id, flags, data), in time order (as bus.log writes them)."""
        self.pending.extend((candump_seconds(stamp), i, flags, data) for stamp, i, flags, data in frames)
        if self.pending:
            self.frames_through = self.pending[-1][0]
        self.write_frames()

    def write_frames(self) -> None:
        """Whatever can be placed now, frames and held rows, in log-time order."""
        pending, clock, held = self.pending, self.clock, self.held
        while True:
            frame_ready = bool(pending) and clock.covers(pending[0][0])
            row_ready = bool(held) and (self.final or held[0][0] <= self.frames_through)
            if frame_ready and (not row_ready or clock.log_time(pending[0][0]) <= held[0][1]):
                self._frame(*pending.popleft())
            elif row_ready:
                _wall, log_time, topic, data, events = held.popleft()
                self._row(topic, data, log_time, events)
            else:
                return

    def _row(self, topic: str, data: bytes, log_time: int, events: list[tuple[int, str, str, str]]) -> None:
        for event in events:
            self.sink.event(*event)
        self.sink.log(topic, data, log_time)

    def _frame(self, stamp: float, arbitration_id: int, flags: int, data: bytes) -> None:
        log_time = self.clock.log_time(stamp)
        topic = self._topics.get(arbitration_id)
        if topic is None:
            try:
                key = self.key_map.key_for(arbitration_id)
            except Exception:  # an id the profile does not know: recorded all the same
                key = None
            stream, node = stream_and_node(key)
            topic = self._topics[arbitration_id] = (f"/can/{stream}", "null" if node is None else str(node))
            self.sink.json_channel(topic[0], FRAME_SCHEMA)
        # Formatted by hand (json.dumps cost 3x as much, and the spool writes every frame); the
        # bytes are what json.dumps would give (a test parses them back).
        self.sink.log(
            topic[0],
            _FRAME_JSON.format(
                arbitration_id, _BOOL[bool(flags & FLAG_REMOTE)], len(data), ",".join(map(str, data)),
                "rx" if flags & FLAG_RX else "tx", topic[1], _BOOL[bool(flags & FLAG_EXTENDED)],
                _BOOL[bool(flags & FLAG_FD)], repr(stamp),
            ).encode(),
            log_time,
        )  # fmt: skip
        self.frames_written += 1

    # ---- records ---------------------------------------------------------------------------
    def record_open(self, name: str, columns: list[str]) -> None:
        self._record_columns[name] = list(columns)
        schema = record_schema(f"fjr.record.{name}", columns, arrays=False)
        self.sink.json_channel(f"/record/{name}", schema)

    def rows(self, name: str, rows: Sequence[Sequence[float]], lines: Sequence[str] | None = None) -> None:
        """Per-cycle rows of record ``name``; ``lines``: their CSV text (``repr`` of each value, as the
        spool writes the CSV), which is JSON's text for every finite value, so it is not made twice."""
        columns = self._record_columns[name]
        topic = f"/record/{name}"
        template = "{" + ",".join(f'"{c}":%s' for c in columns) + "}"
        plant = name == "plant"
        k_at, t_at, wall_at = columns.index("k"), columns.index("t"), columns.index("wall_s")
        states = [i for i, c in enumerate(columns) if c.startswith("drive_state[")] if plant else []
        if lines is None:
            lines = [",".join(map(repr, row)) for row in rows]
        for row, line in zip(rows, lines, strict=True):
            fields = line.replace("nan", "null").split(",")
            if "inf" in line:  # JSON has no infinity: null, as for NaN
                fields = ["null" if "inf" in f else f for f in fields]
            log_time = round(row[t_at] * 1e9)
            data = (template % tuple(fields)).encode()
            events = self._events_of_cycle(int(row[k_at]), row[t_at], log_time, [row[i] for i in states])
            if plant and self.offset is not None:
                wall = row[wall_at] + self.offset
                self.clock.add(wall, row[t_at])
                self.held.append((wall if wall == wall else -math.inf, log_time, topic, data, events))
            else:
                self._row(topic, data, log_time, events)
        if plant:
            self.write_frames()

    def _events_of_cycle(
        self, k: int, t_s: float, log_time: int, states: list[float]
    ) -> list[tuple[int, str, str, str]]:
        """(log time, level, name, text) of the fault injections due by this cycle and its drives'
        changes of state."""
        events = []
        while self._fault_events and self._fault_events[0][0] <= t_s + 1e-12:
            at_s, event = self._fault_events.pop(0)
            where = f" of node {event.node}" if event.node is not None else ""
            text = f"fault injection: {event.kind}{where} for {event.duration_ms:g} ms"
            events.append((round(at_s * 1e9), "warning", "faults", text))
        previous = self._drive_states
        for joint, state in enumerate(states):
            if previous is None or state != previous[joint]:
                name = DRIVE_STATE_NAMES.get(int(state), str(state)) if state == state else "unknown"
                level = "error" if name == "FAULT" else "info"
                events.append((log_time, level, "drive", f"joint {joint + 1}: drive {name} (cycle {k})"))
        if states:
            self._drive_states = states
        return events

    def close(self) -> None:
        """No more rows or frames come: what still waits is placed (frames after the last cycle start)."""
        self.clock.final = True
        self.final = True
        self.write_frames()


#: plant.csv drive_state (docs/results.md).
DRIVE_STATE_NAMES = {0: "DISABLED", 1: "ENABLED", 2: "FAULT", 3: "NOT_CONFIGURED"}


class SpooledRecording:
    """A host's part of the recording as its spool writes it: the sink, what feeds it, the flushes."""

    def __init__(self, path: str, scenario: Any, clock_offset_s: float | None, forward: Any = None) -> None:
        import time

        self._time = time
        self.forwarder = forward
        self.sink = Sink(path, forward.send if forward is not None else None)
        self.host = HostRecording(self.sink, scenario, clock_offset_s)
        self._flushed_at = time.monotonic()

    def record_open(self, name: str, columns: list[str]) -> None:
        self.host.record_open(name, columns)

    def rows(self, name: str, rows: Sequence[Sequence[float]], lines: Sequence[str] | None = None) -> None:
        self.host.rows(name, rows, lines)

    def frames(self, frames: Iterable[tuple[float, int, int, bytes]]) -> None:
        self.host.frames(frames)

    def flush_if_due(self) -> None:
        if self.forwarder is not None:
            self.forwarder.flush()
        if self._time.monotonic() - self._flushed_at >= FLUSH_S:
            self.sink.flush()  # a chunk on disk: a kill -9 from now on loses less than FLUSH_S
            self._flushed_at = self._time.monotonic()

    def close(self) -> None:
        self.host.close()
        self.sink.close()
        if self.forwarder is not None:
            self.forwarder.close()


class FrameDecoding:
    """Raw ``/can/…`` messages read by the profile's source of truth: ``/decoded/<Message>`` messages
    and the events the frames report (EMCY, drive errors). Done where the recording is joined (and in
    the live view), not in the spools: cantools and canopen cost ~25 µs a frame, which the spools of a
    lockstep run over Zenoh cannot spare beside the loops on 2 cores (docs/performance.md)."""

    def __init__(self, scenario: Any) -> None:
        from bridge.protocol.profiles import get_profile

        self.decoder = get_profile(scenario.drive.profile).frame_decoder(scenario)
        self.schemas: dict[str, dict[str, Any]] = {}

    def decode(self, raw: bytes) -> tuple[str, dict[str, Any], bytes, tuple[str, str] | None] | None:
        """(topic, schema, message, (level, event text) or None) of one raw frame message, or None."""
        arbitration_id, remote, data, direction, node = _raw_fields(raw)
        decoded = self.decoder.decode(arbitration_id, data, remote)
        if decoded is None:
            return None
        topic = f"/decoded/{decoded.message}"
        schema = self.schemas.get(topic)
        if schema is None:
            schema = self.schemas[topic] = decoded_schema(decoded.message, decoded.signals, decoded.units)
        message = {"id": arbitration_id, "node": node, "direction": direction, **decoded.signals}
        event = (decoded.level, decoded.event) if decoded.event else None
        return topic, schema, dumps(message), event


def _raw_fields(raw: bytes) -> tuple[int, bool, bytes, str, int | None]:
    """id, remote, data, direction, node of a raw frame message: sliced out of the fixed text
    HostRecording writes (json.loads cost 3x as much), parsed in full when it is other JSON."""
    try:
        if not raw.startswith(b'{"id":'):
            raise ValueError
        comma = raw.index(b",", 6)
        start = raw.index(b'"data":[', comma) + 8
        end = raw.index(b"]", start)
        direction_at = end + 14  # '],"direction":"' is 15 bytes; the value is "rx" or "tx"
        node_at = raw.index(b'"node":', end) + 7
        node_text = raw[node_at : raw.index(b",", node_at)]
        return (
            int(raw[6:comma]),
            raw[comma + 10 : comma + 14] == b"true",
            bytes(map(int, raw[start:end].split(b","))) if end > start else b"",
            raw[direction_at + 1 : direction_at + 3].decode(),
            None if node_text == b"null" else int(node_text),
        )
    except ValueError:
        frame = json.loads(raw)
        return frame["id"], frame["remote"], bytes(frame["data"]), frame["direction"], frame["node"]


# ---- run.mcap: the hosts' parts joined (fjr run), or a run folder's files (fjr export) -------------
def joined_columns(plant_columns: Sequence[str], controller_columns: Sequence[str]) -> list[str]:
    """timeseries.csv's columns (bridge.results.merge.write_timeseries)."""
    extra = [c for c in controller_columns if c not in ("k", "t", "wall_s")]
    return [*plant_columns, *(f"ctrl_{c}" if c in plant_columns else c for c in extra)]


def joined_message(
    plant_columns: Sequence[str],
    controller_columns: Sequence[str],
    plant: dict[str, Any],
    controller: dict[str, Any] | None,
) -> dict[str, Any]:
    """One /joints message: the plant row with the controller's columns of the same k (null if none)."""
    extra, columns, arrays = _join_plan(tuple(plant_columns), tuple(controller_columns))
    values = [plant[c] for c in plant_columns] + (
        [controller.get(c) for c in extra] if controller is not None else [None] * len(extra)
    )
    message = dict(zip(columns, values, strict=True))
    for prefix, indexes in arrays:
        message[prefix] = [values[i] for i in indexes]
    return message


@functools.cache
def _join_plan(
    plant_columns: tuple[str, ...], controller_columns: tuple[str, ...]
) -> tuple[list[str], list[str], list[tuple[str, list[int]]]]:
    extra = [c for c in controller_columns if c not in ("k", "t", "wall_s")]
    columns = joined_columns(plant_columns, controller_columns)
    return extra, columns, list(_array_prefixes(columns).items())


def _values(data: bytes) -> list[str]:
    """The value texts of a record message (``{"k":0.0,"t":0.0,...}``: names have no ',' or ':')."""
    return [field[field.index(":") + 1 :] for field in data.decode()[1:-1].split(",")]


def _text_join_plan(plant_columns: Sequence[str], controller_columns: Sequence[str]) -> tuple:
    """What :func:`_joined_text` needs: the names of the joined columns, which controller values
    go, and the arrays (prefix, indexes into the joined values)."""
    columns = joined_columns(plant_columns, controller_columns)
    extra_at = [i for i, c in enumerate(controller_columns) if c not in ("k", "t", "wall_s")]
    keys = [f'"{c}":' for c in columns]
    arrays = [(f'"{prefix}":[', indexes) for prefix, indexes in _array_prefixes(columns).items()]
    return keys, extra_at, arrays


def _joined_text(plan: tuple, plant_values: list[str], controller_values: list[str] | None) -> bytes:
    """The /joints message of :func:`joined_message`, byte for byte, from the parts' texts (the values
    are json's own text already: a dict and json.dumps cost 60 µs a cycle)."""
    keys, extra_at, arrays = plan
    values = plant_values + (
        [controller_values[i] for i in extra_at]
        if controller_values is not None
        else ["null"] * len(extra_at)
    )
    fields = [key + value for key, value in zip(keys, values, strict=True)]
    fields += [prefix + ",".join([values[i] for i in indexes]) + "]" for prefix, indexes in arrays]
    return ("{" + ",".join(fields) + "}").encode()


class PartMessage:
    __slots__ = ("data", "definition", "log_time", "topic")

    def __init__(self, topic: str, definition: tuple, data: bytes, log_time: int) -> None:
        self.topic, self.definition, self.data, self.log_time = topic, definition, data, log_time


def read_part(path: str) -> tuple[Iterable[PartMessage], bool]:
    """A part's messages in file order, which is log-time order (HostRecording writes them so), and
    whether the file was complete. A part whose writer was killed (no footer) is read up to its last
    complete chunk (mcap's NonSeekingReader)."""
    from mcap.exceptions import McapError
    from mcap.reader import NonSeekingReader, make_reader

    try:
        with open(path, "rb") as handle:
            make_reader(handle, validate_crcs=True).get_summary()
        whole = True
    except (McapError, OSError, ValueError, struct.error):
        whole = False

    def messages() -> Iterable[PartMessage]:
        definitions: dict[int, tuple] = {}
        with open(path, "rb") as handle:
            reader = make_reader(handle, validate_crcs=True) if whole else NonSeekingReader(handle)
            try:
                for schema, channel, record in reader.iter_messages(log_time_order=False):
                    definition = definitions.get(channel.id)
                    if definition is None:
                        definition = definitions[channel.id] = (
                            schema.name, schema.encoding, schema.data, channel.message_encoding,
                        )  # fmt: skip
                    yield PartMessage(channel.topic, definition, record.data, record.log_time)
            except (McapError, ValueError, EOFError, struct.error):
                if whole:
                    raise
                # the open chunk the kill cut: everything before it was read

    return messages(), whole


def decoded_part(path: str, scenario_file: str) -> tuple[Iterable[PartMessage], bool]:
    """A part's messages, each raw frame followed by its decoded message (and the event it reports),
    read and decoded by a child process (``python -m bridge.results.recording``) while this one
    writes: the two halves of the join on two cores (about half the join's time)."""
    import pickle
    import subprocess
    import sys

    child = subprocess.Popen(
        [sys.executable, "-m", "bridge.results.recording", "decode-part", path, scenario_file],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        env={**os.environ, "OPENBLAS_NUM_THREADS": "1"},
    )  # fmt: skip
    assert child.stdout is not None
    try:
        whole = bool(pickle.load(child.stdout))
    except EOFError:
        error = child.stderr.read().decode(errors="replace").strip().splitlines() if child.stderr else []
        child.wait()
        raise OSError(
            f"reading {path} failed: {error[-1] if error else f'exit {child.returncode}'}"
        ) from None

    def messages() -> Iterable[PartMessage]:
        definitions: dict[str, tuple] = {}
        try:
            while True:
                try:
                    batch = pickle.load(child.stdout)
                except EOFError:
                    break
                for topic, definition, data, log_time in batch:
                    if definition is not None:
                        definitions[topic] = definition
                    yield PartMessage(topic, definitions[topic], data, log_time)
        finally:
            child.stdout.close()
            code = child.wait()
            error = child.stderr.read().decode(errors="replace").strip() if child.stderr else ""
            if code != 0:
                raise OSError(f"reading {path} failed: {error.splitlines()[-1] if error else f'exit {code}'}")

    return messages(), whole


def _json_definition(schema: dict[str, Any]) -> tuple[str, str, bytes, str]:
    return schema["title"], "jsonschema", json.dumps(schema).encode(), "json"


def _decode_part_main(path: str, scenario_file: str) -> int:
    """The child of :func:`decoded_part`: the part's messages and the decoded frames, pickled in
    batches on stdout, after whether the part was complete."""
    import pickle

    from bridge.scenario import Scenario

    decoding = FrameDecoding(Scenario.model_validate(_read_json(scenario_file)))
    out = sys.stdout.buffer
    messages, whole = read_part(path)
    pickle.dump(whole, out)
    sent: set[str] = set()
    batch: list[tuple] = []

    def add(topic: str, definition: Any, data: bytes, log_time: int) -> None:
        """``definition``: the channel's, or a function making it (called once per channel)."""
        if topic in sent:
            batch.append((topic, None, data, log_time))
        else:
            batch.append((topic, definition() if callable(definition) else definition, data, log_time))
            sent.add(topic)

    log_definition = None
    for m in messages:
        add(m.topic, m.definition, m.data, m.log_time)
        if m.topic.startswith("/can/"):
            decoded = decoding.decode(m.data)
            if decoded is not None:
                topic, schema, data, event = decoded
                add(
                    topic,
                    functools.partial(_json_definition, schema),
                    data,
                    m.log_time,
                )
                if event is not None:
                    if log_definition is None:
                        from foxglove import messages as fg_messages

                        log_schema = fg_messages.Log.get_schema()
                        log_definition = (
                            log_schema.name,
                            log_schema.encoding,
                            bytes(log_schema.data),
                            "protobuf",
                        )
                    add(
                        "/events",
                        log_definition,
                        log_message(m.log_time, event[0], "bus", event[1]),
                        m.log_time,
                    )
        if len(batch) >= 2000:
            pickle.dump(batch, out, protocol=pickle.HIGHEST_PROTOCOL)
            batch = []
    if batch:
        pickle.dump(batch, out, protocol=pickle.HIGHEST_PROTOCOL)
    out.flush()
    return 0


def post_run_events(
    drive_report: dict[str, Any], summary: dict[str, Any], end_ns: int
) -> list[tuple[int, str, str, str]]:
    """(log time, level, name, text) of what only the end of the run knows: watchdog trips and
    over-range trips (drive.json), the verdict (summary.json)."""
    events = [
        (round(t * 1e9), "error", "drive", f"watchdog trip: no valid command for watchdog_ms (at {t:.6f} s)")
        for t in drive_report.get("watchdog_trip_times_s") or []
    ]
    for fault in drive_report.get("over_range_faults") or []:
        events.append(
            (round(float(fault.get("time_s", 0.0)) * 1e9), "error", "drive", str(fault.get("reason")))
        )
    verdict = summary.get("verdict") or {}
    if verdict:
        code = verdict.get("exit_code")
        events.append(
            (
                end_ns,
                "info" if code == 0 else "error",
                "run",
                f"verdict: exit {code}: {verdict.get('message')}",
            )
        )
    return events


def write_run_recording(out_dir: Any, parts: dict[str, str], out_file: Any = None) -> dict[str, Any]:
    """run.mcap (or ``out_file``) from the hosts' parts (host → part file) and the run folder's JSON:
    every part's frames, decoded frames and events, ``/joints`` (plant and controller records joined on
    k, as timeseries.csv), the end-of-run events, the scenario as metadata, the JSON files attached.
    Returns what it wrote (messages, per-part completeness)."""
    import heapq
    from pathlib import Path

    out_dir = Path(out_dir)
    target = Path(out_file) if out_file is not None else out_dir / RUN_MCAP
    streams: list[Iterable[PartMessage]] = []
    complete: dict[str, bool] = {}
    plant_columns: list[str] | None = None
    controller_columns: list[str] | None = None
    controller_rows: dict[int, list[str]] = {}
    plan: tuple = ()
    for host, name in parts.items():
        path = out_dir / name
        if not path.is_file():
            continue
        if host == "controller":
            messages, whole = read_part(str(path))
        else:  # read and decoded by a child process, beside this one's writing
            messages, whole = decoded_part(str(path), str(out_dir / "scenario.json"))
        complete[host] = whole
        if host == "controller":  # its rows are joined to the plant's: read them first
            rest = []
            for m in messages:
                if m.topic == "/record/controller":
                    controller_columns = controller_columns or json.loads(m.definition[2])["required"]
                    values = _values(m.data)
                    controller_rows[int(float(values[0]))] = values  # k is the first column
                else:
                    rest.append(m)
            streams.append(rest)
        else:
            streams.append(messages)
    sink = Sink(str(target))
    end_ns = 0
    joints = 0
    for m in heapq.merge(*streams, key=lambda m: m.log_time):
        end_ns = max(end_ns, m.log_time)
        if m.topic == "/record/plant":
            if plant_columns is None:
                plant_columns = json.loads(m.definition[2])["required"]
                controller_columns = controller_columns or []
                joined = joined_columns(plant_columns, controller_columns)
                sink.json_channel("/joints", record_schema("fjr.Joints", joined))
                plan = _text_join_plan(plant_columns, controller_columns)
            values = _values(m.data)
            sink.log(
                "/joints", _joined_text(plan, values, controller_rows.get(int(float(values[0])))), m.log_time
            )
            joints += 1
            continue
        if m.topic.startswith("/record/"):
            continue
        name, schema_encoding, schema, message_encoding = m.definition
        sink.channel(m.topic, name, schema, schema_encoding, message_encoding)
        sink.log(m.topic, m.data, m.log_time)
    drive_report = _read_json(out_dir / "drive.json")
    summary = _read_json(out_dir / "summary.json")
    for log_time, level, name, text in post_run_events(drive_report, summary, end_ns):
        sink.event(log_time, level, name, text)
    scenario = _read_json(out_dir / "scenario.json")
    sink.metadata("fjr-hil", {
        "format": RECORDING_FORMAT,
        "scenario": str(scenario.get("name", "")),
        "scenario_file": str(scenario.get("source", "")),
        "profile": str((scenario.get("drive") or {}).get("profile", "")),
        "transport": str((scenario.get("transport") or {}).get("kind", "")),
        "mode": str((scenario.get("timing") or {}).get("mode", "")),
        "step_s": str((scenario.get("timing") or {}).get("step_s", "")),
        "parts_complete": json.dumps(complete),
    })  # fmt: skip
    for name in ("scenario.json", "plant_check.json", "summary.json"):
        path = out_dir / name
        if path.is_file():
            sink.attach(name, "application/json", path.read_bytes())
    messages = sink.messages
    sink.close()
    return {"file": str(target), "messages": messages, "joints": joints, "parts_complete": complete}


def _read_json(path: Any) -> dict[str, Any]:
    try:
        with open(path, encoding="utf-8") as handle:
            value = json.load(handle)
        return value if isinstance(value, dict) else {}
    except (OSError, ValueError):
        return {}


def export_run_folder(run_dir: Any, out_file: Any = None) -> dict[str, Any]:
    """``fjr export RUN --mcap``: a run folder's files (plant.csv, controller.csv, bus.log, the JSON)
    as the run's recording. The parts are made from the files by the code the spools run, in a
    temporary folder, then joined as fjr run joins them."""
    import shutil
    import tempfile
    from pathlib import Path

    import can

    from bridge.results.records import read_csv
    from bridge.scenario import Scenario

    run_dir = Path(run_dir)
    scenario_data = _read_json(run_dir / "scenario.json")
    if not scenario_data:
        raise ValueError(f"{run_dir}: no scenario.json (not a run folder of fjr run)")
    scenario = Scenario.model_validate(scenario_data)
    drive_report = _read_json(run_dir / "drive.json")
    target = Path(out_file) if out_file is not None else run_dir / RUN_MCAP
    with tempfile.TemporaryDirectory(prefix="fjr-export-") as scratch:
        scratch_dir = Path(scratch)
        for name in ("scenario.json", "plant_check.json", "summary.json", "drive.json"):
            if (run_dir / name).is_file():
                shutil.copy(run_dir / name, scratch_dir / name)
        plant_csv, bus_log = run_dir / "plant.csv", run_dir / "bus.log"
        offset = drive_report.get("bus_log_clock_offset_s")
        if plant_csv.is_file():
            columns, rows = read_csv(plant_csv)
            sink = Sink(str(scratch_dir / PART_FILES["drive"]))
            host = HostRecording(sink, scenario, offset if bus_log.is_file() else None)
            host.record_open("plant", columns)
            host.rows("plant", rows.tolist())
            if bus_log.is_file() and offset is not None:
                host.frames(_bus_log_frames(can, bus_log))
            host.close()
            sink.close()
        controller_csv = run_dir / "controller.csv"
        if controller_csv.is_file():
            columns, rows = read_csv(controller_csv)
            sink = Sink(str(scratch_dir / PART_FILES["controller"]))
            host = HostRecording(sink, scenario, None)
            host.record_open("controller", columns)
            host.rows("controller", rows.tolist())
            host.close()
            sink.close()
        result = write_run_recording(scratch_dir, PART_FILES, target)
    if plant_csv.is_file() and bus_log.is_file() and offset is None:
        result["warning"] = (
            "drive.json has no bus_log_clock_offset_s (a run before it was recorded): no frames"
        )
    return result


def _bus_log_frames(can: Any, path: Any) -> Iterable[tuple[float, int, int, bytes]]:
    for message in can.LogReader(str(path)):
        flags = (
            (FLAG_RX if message.is_rx else 0)
            | (FLAG_FD if message.is_fd else 0)
            | (FLAG_EXTENDED if message.is_extended_id else 0)
            | (FLAG_REMOTE if message.is_remote_frame else 0)
        )
        yield message.timestamp, message.arbitration_id, flags, bytes(message.data or b"")


if __name__ == "__main__":  # python -m bridge.results.recording decode-part PART SCENARIO_JSON
    if sys.argv[1:2] != ["decode-part"] or len(sys.argv) != 4:
        sys.exit("usage: python -m bridge.results.recording decode-part PART.mcap SCENARIO.json")
    sys.exit(_decode_part_main(sys.argv[2], sys.argv[3]))
