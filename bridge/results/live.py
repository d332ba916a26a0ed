"""The live view of a run (``fjr run --live``): a Foxglove WebSocket server in a process of its own.

The hosts' spools, which write the recording anyway, hand every message of it to this process in
batches over a Unix stream socket (:class:`LiveForwarder`), never waiting: what the socket does not
take at once waits in the forwarder's own buffer, and a batch that would grow that buffer beyond
:data:`BACKLOG_BYTES` is dropped and counted instead, so a slow or stalled viewer (or this process)
never slows a spool, let alone a cycle loop. (Not datagrams: Linux queues at most
``net.unix.max_dgram_qlen`` = 10 of them, which a second of rows overflows.) The server is foxglove-sdk's
(subprotocol ``foxglove.sdk.v1``); it sends each client only the channels it subscribed to, and the
simulated time (``Capability.Time``). ``/record/plant`` and ``/record/controller`` are joined on
``k`` into ``/joints`` here, as run.mcap has them.

Measured (docs/results.md): a client subscribed to a server inside a 1 kHz loop's process cost the
loop 45–166 µs a cycle (p99 up to 1.5 ms) on 2 cores; in this process, under SCHED_IDLE in a realtime
run, the loop does not see it.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import socket
import struct
import sys
import time
from collections import OrderedDict, deque
from typing import Any

#: A batch holds messages up to this many bytes.
BATCH_BYTES = 64_000
#: What a forwarder holds beyond the socket's own buffer before it drops: seconds of a run.
BACKLOG_BYTES = 16 << 20
_LEN = struct.Struct("<H")
_BATCH = struct.Struct("<I")
_MESSAGE = struct.Struct("<QI")
KIND_CHANNEL, KIND_MESSAGE, KIND_END = b"C", b"M", b"E"


def _text(value: str) -> bytes:
    data = value.encode()
    return _LEN.pack(len(data)) + data


class LiveForwarder:
    """The spool's end: messages batched, sent without ever waiting, dropped (counted) beyond a bound."""

    def __init__(self, path: str) -> None:
        self.path = path
        self.socket = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.broken = False
        try:
            self.socket.connect(path)
        except OSError:  # no view (it failed, or ended): the recording goes on, every message dropped
            self.broken = True
        self.socket.setblocking(False)
        self._batch: list[bytes] = []
        self._batch_bytes = 0
        self._batch_messages = 0
        self._batch_topics: list[str] = []  # channels first advertised in this batch
        self._out: deque[list[Any]] = deque()  # [unsent bytes, messages] of the batches not taken yet
        self._out_bytes = 0
        self.advertised: set[str] = set()
        self.sent = 0
        self.dropped = 0

    def send(self, topic: str, definition: tuple, data: bytes, log_time_ns: int) -> None:
        if topic not in self.advertised:
            name, schema_encoding, schema, message_encoding = definition
            self._add(
                KIND_CHANNEL + _text(topic) + _text(name) + _text(schema_encoding) + _text(message_encoding)
                + struct.pack("<I", len(schema)) + schema, 0,
            )  # fmt: skip
            self.advertised.add(topic)
            self._batch_topics.append(topic)
        self._add(KIND_MESSAGE + _text(topic) + _MESSAGE.pack(log_time_ns, len(data)) + data, 1)

    def _add(self, record: bytes, messages: int) -> None:
        if self._batch_bytes + len(record) > BATCH_BYTES:
            self.flush()
        self._batch.append(record)
        self._batch_bytes += len(record)
        self._batch_messages += messages

    def flush(self) -> None:
        """Hand the batch over (or drop it), then give the socket what it takes now."""
        if self._batch:
            if self.broken or self._out_bytes + self._batch_bytes > BACKLOG_BYTES:
                self.dropped += self._batch_messages  # the viewer is behind (or gone)
                self.advertised.difference_update(self._batch_topics)  # advertise them again
            else:
                frame = _BATCH.pack(self._batch_bytes) + b"".join(self._batch)
                self._out.append([memoryview(frame), self._batch_messages])
                self._out_bytes += len(frame)
                self.sent += self._batch_messages
            self._batch, self._batch_bytes, self._batch_messages, self._batch_topics = [], 0, 0, []
        self._drain()

    def _drain(self) -> None:
        while self._out and not self.broken:
            head = self._out[0]
            try:
                taken = self.socket.send(head[0])
            except BlockingIOError:
                return
            except OSError:  # the view ended: what it did not get is dropped
                self._give_up()
                return
            head[0] = head[0][taken:]
            self._out_bytes -= taken
            if not head[0]:
                self._out.popleft()

    def _give_up(self) -> None:
        self.broken = True
        lost = sum(messages for _data, messages in self._out)
        self.sent -= lost
        self.dropped += lost
        self._out.clear()
        self._out_bytes = 0

    def close(self) -> None:
        """The rest (the view gets the CPU once the loops are done; at most 30 s), then this sender's
        account: what it sent, and what it dropped, the batches the view never took included."""
        self.flush()
        deadline = time.monotonic() + 30.0
        while self._out and not self.broken and time.monotonic() < deadline:
            time.sleep(0.005)
            self._drain()
        self.socket.setblocking(True)
        self.socket.settimeout(2.0)
        if self._out and not self.broken:
            started = self._out[0][0].nbytes < len(self._out[0][0].obj)  # a batch half sent: finish it
            keep = [self._out.popleft()] if started else []
            lost = sum(messages for _data, messages in self._out)
            self.sent -= lost
            self.dropped += lost
            self._out.clear()
            try:
                for data, _messages in keep:
                    self.socket.sendall(data)
            except OSError:
                self._out.extend(keep)
                self._give_up()
        account = json.dumps({"pid": os.getpid(), "sent": self.sent, "dropped": self.dropped}).encode()
        end = KIND_END + account
        with contextlib.suppress(OSError):
            if not self.broken:
                self.socket.sendall(_BATCH.pack(len(end)) + end)
        self.socket.close()


def parse_batch(data: bytes) -> list[tuple]:
    """The records of one batch: ('C', topic, name, schema_encoding, message_encoding, schema),
    ('M', topic, log_time, data), ('E', account)."""
    records: list[tuple] = []
    view = memoryview(data)
    at = 0

    def text() -> str:
        nonlocal at
        (size,) = _LEN.unpack_from(view, at)
        at += 2 + size
        return bytes(view[at - size : at]).decode()

    while at < len(view):
        kind = bytes(view[at : at + 1])
        at += 1
        if kind == KIND_END:
            records.append(("E", json.loads(bytes(view[at:]))))
            break
        topic = text()
        if kind == KIND_CHANNEL:
            name, schema_encoding, message_encoding = text(), text(), text()
            (size,) = struct.unpack_from("<I", view, at)
            at += 4 + size
            records.append(("C", topic, name, schema_encoding, message_encoding, bytes(view[at - size : at])))
        else:
            log_time, size = _MESSAGE.unpack_from(view, at)
            at += _MESSAGE.size + size
            records.append(("M", topic, log_time, bytes(view[at - size : at])))
    return records


class LiveJoin:
    """``/record/plant`` + ``/record/controller`` → ``/joints`` rows, as soon as both halves of a
    cycle are there, or the controller's record has gone past the cycle (it has no row for it: the
    row goes with nulls, as in run.mcap); a plant row whose controller half has not come within
    ``wait_s`` (a stalled controller) goes alone."""

    def __init__(self, wait_s: float = 10.0, keep: int = 20_000) -> None:
        self.wait_s = wait_s
        self.keep = keep
        self.plant: OrderedDict[int, tuple[float, dict[str, Any], int]] = OrderedDict()
        self.controller: OrderedDict[int, dict[str, Any]] = OrderedDict()
        self.plant_columns: list[str] | None = None
        self.controller_columns: list[str] | None = None
        self.controller_newest = -1

    def columns(self, name: str, schema: bytes) -> None:
        columns = [c for c in json.loads(schema)["required"]]
        if name == "/record/plant":
            self.plant_columns = columns
        else:
            self.controller_columns = columns

    def add(self, topic: str, data: bytes, log_time: int) -> list[tuple[dict[str, Any], int]]:
        message = json.loads(data)
        k = int(message["k"])
        if topic == "/record/plant":
            self.plant[k] = (time.monotonic(), message, log_time)
        else:
            self.controller[k] = message
            self.controller_newest = max(self.controller_newest, k)
            while len(self.controller) > self.keep:
                self.controller.popitem(last=False)
        return self.ready()

    def ready(self, final: bool = False) -> list[tuple[dict[str, Any], int]]:
        from bridge.results.recording import joined_message

        out = []
        now = time.monotonic()
        for k in list(self.plant):
            arrived, message, log_time = self.plant[k]
            other = self.controller.pop(k, None)
            if other is None and not final and k >= self.controller_newest and now - arrived < self.wait_s:
                continue
            del self.plant[k]
            if self.plant_columns is not None and self.controller_columns is not None:
                out.append(
                    (joined_message(self.plant_columns, self.controller_columns, message, other), log_time)
                )
        return out


class LiveView:
    """The live view process as ``fjr run`` starts and stops it."""

    def __init__(self, process: Any, url: str, socket_path: str, stats_path: str, folder: str) -> None:
        self.process, self.url, self.socket_path, self.stats_path, self._folder = (
            process, url, socket_path, stats_path, folder,
        )  # fmt: skip

    @classmethod
    def start(cls, address: str, out_dir: Any, idle: bool) -> LiveView:
        """Serve on ``HOST:PORT`` (port 0: any free one); raises ValueError/OSError with one line."""
        import subprocess
        import tempfile

        host, _, port_text = address.rpartition(":")
        if not host or not port_text.isdigit() or not 0 <= int(port_text) <= 65535:
            raise ValueError("expected HOST:PORT, e.g. 127.0.0.1:8765")
        folder = tempfile.mkdtemp(prefix="fjr-live-")  # 0700: only this user's processes send to it
        socket_path = os.path.join(folder, "live.sock")
        stats_path = os.path.join(str(out_dir), "live.json")
        process = subprocess.Popen(
            [sys.executable, "-m", "bridge.results.live", "--host", host, "--port", port_text,
             "--socket", socket_path, "--stats", stats_path, *(["--idle"] if idle else []),
             "--scenario", os.path.join(str(out_dir), "scenario.json")],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
            env={**os.environ, "OPENBLAS_NUM_THREADS": "1"},
        )  # fmt: skip
        line = process.stdout.readline().strip() if process.stdout is not None else ""
        if not line.startswith("ws://"):
            process.wait(timeout=10)
            error = (process.stderr.read() if process.stderr is not None else "").strip().splitlines()
            raise OSError(
                error[-1].removeprefix("error: ") if error else f"the live view exited {process.returncode}"
            )
        return cls(process, line, socket_path, stats_path, folder)

    def stop(self) -> dict[str, Any]:
        """End the view (after the hosts: their spools have sent everything); its counts."""
        import shutil
        import subprocess

        self.process.terminate()
        try:
            self.process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()
        shutil.rmtree(self._folder, ignore_errors=True)
        try:
            with open(self.stats_path, encoding="utf-8") as handle:
                return dict(json.load(handle))
        except (OSError, ValueError):
            return {
                "url": self.url,
                "error": f"the live view exited {self.process.returncode} without its counts",
            }


def serve(
    host: str,
    port: int,
    socket_path: str,
    stats_path: str | None,
    idle: bool,
    scenario_path: str | None = None,
) -> int:
    import foxglove
    from foxglove import Capability, Channel, Context, Schema

    from bridge.results.recording import joined_columns, record_schema

    with contextlib.suppress(OSError):
        os.nice(19)
    if idle:  # realtime run: only CPU the loops do not want (the server's threads inherit it)
        with contextlib.suppress(OSError, AttributeError):
            os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    listener.bind(socket_path)
    listener.listen(16)
    context = Context()
    try:
        server = foxglove.start_server(
            name="fjr-hil", host=host, port=port, capabilities=[Capability.Time], context=context
        )
    except Exception as exc:
        print(f"error: live view on {host}:{port}: {exc}", file=sys.stderr, flush=True)
        return 2
    print(f"ws://{host}:{server.port}", flush=True)
    stopping = False

    def stop(_signum: int, _frame: Any) -> None:
        nonlocal stopping
        stopping = True

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is fjr run's: it ends this process
    channels: dict[str, Any] = {}
    join = LiveJoin()
    decoding = None
    if scenario_path:  # the frames read by the profile, as run.mcap has them
        from bridge.results.recording import FrameDecoding
        from bridge.scenario import Scenario

        with open(scenario_path, encoding="utf-8") as handle:
            decoding = FrameDecoding(Scenario.model_validate(json.load(handle)))
    received = 0
    accounts: list[dict[str, Any]] = []
    newest = 0
    last_time = 0.0
    import selectors

    selector = selectors.DefaultSelector()
    selector.register(listener, selectors.EVENT_READ, None)
    buffers: dict[socket.socket, bytearray] = {}

    def publish(topic: str, data: bytes, log_time: int) -> None:
        channels[topic].log(data, log_time=log_time)

    def publish_joined(rows: list[tuple[dict[str, Any], int]]) -> None:
        from bridge.results.recording import dumps

        if not rows:
            return
        if "/joints" not in channels:
            columns = joined_columns(join.plant_columns or [], join.controller_columns or [])
            schema = record_schema("fjr.Joints", columns)
            data = json.dumps(schema).encode()
            channels["/joints"] = Channel(
                "/joints", schema=Schema(name="fjr.Joints", encoding="jsonschema", data=data),
                message_encoding="json", context=context,
            )  # fmt: skip
        for message, log_time in rows:
            publish("/joints", dumps(message), log_time)

    def publish_decoded(decoded: Any, log_time: int) -> None:
        if decoded is None:
            return
        topic, schema, data, event = decoded
        if topic not in channels:
            text = json.dumps(schema).encode()
            channels[topic] = Channel(
                topic, schema=Schema(name=schema["title"], encoding="jsonschema", data=text),
                message_encoding="json", context=context,
            )  # fmt: skip
        publish(topic, data, log_time)
        if event is not None and "/events" in channels:
            from bridge.results.recording import log_message

            publish("/events", log_message(log_time, event[0], "bus", event[1]), log_time)

    def handle(data: bytes) -> None:
        nonlocal received, newest
        for record in parse_batch(data):
            if record[0] == "C":
                _, topic, name, schema_encoding, message_encoding, schema = record
                if topic.startswith("/record/"):
                    join.columns(topic, schema)
                if topic not in channels:
                    channels[topic] = Channel(
                        topic, schema=Schema(name=name, encoding=schema_encoding, data=schema),
                        message_encoding=message_encoding, context=context,
                    )  # fmt: skip
            elif record[0] == "M":
                _, topic, log_time, payload = record
                received += 1
                if topic in channels:
                    publish(topic, payload, log_time)
                if topic.startswith("/record/"):
                    publish_joined(join.add(topic, payload, log_time))
                elif decoding is not None and topic.startswith("/can/"):
                    publish_decoded(decoding.decode(payload), log_time)
                newest = max(newest, log_time)
            else:
                accounts.append(record[1])

    def read(connection: socket.socket) -> bool:
        """Take what the connection has; handle every whole batch; False once it closed."""
        try:
            chunk = connection.recv(1 << 20)
        except BlockingIOError:
            return True
        except OSError:
            chunk = b""
        buffer = buffers[connection]
        buffer += chunk
        while len(buffer) >= _BATCH.size:
            (size,) = _BATCH.unpack_from(buffer)
            if len(buffer) < _BATCH.size + size:
                break
            handle(bytes(buffer[_BATCH.size : _BATCH.size + size]))
            del buffer[: _BATCH.size + size]
        if not chunk:
            selector.unregister(connection)
            del buffers[connection]
            connection.close()
            return False
        return True

    while not stopping:
        try:
            events = selector.select(timeout=0.1)
        except InterruptedError:
            continue
        for key, _mask in events:
            if key.fileobj is listener:
                connection, _ = listener.accept()
                connection.setblocking(False)
                buffers[connection] = bytearray()
                selector.register(connection, selectors.EVENT_READ, None)
            else:
                read(key.fileobj)  # type: ignore[arg-type]
        if not events:
            publish_joined(join.ready())
        if time.monotonic() - last_time > 0.05:
            server.broadcast_time(newest)
            last_time = time.monotonic()
    for connection in list(buffers):  # what the spools sent before they ended, to its end
        connection.settimeout(1.0)
        while read(connection):
            pass
    publish_joined(join.ready(final=True))
    if stats_path:
        stats = {
            "url": f"ws://{host}:{server.port}",
            "received": received,
            "sent": sum(a["sent"] for a in accounts),
            "dropped": sum(a["dropped"] for a in accounts),
            "senders": len(accounts),
        }
        with open(stats_path, "w", encoding="utf-8") as handle:
            json.dump(stats, handle)
    server.stop()
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m bridge.results.live", description=__doc__.splitlines()[0]
    )
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=8765)
    parser.add_argument("--socket", required=True, help="the Unix socket the spools send to")
    parser.add_argument("--stats", help="write the counts here at the end (JSON)")
    parser.add_argument("--idle", action="store_true", help="run under SCHED_IDLE (realtime runs)")
    parser.add_argument("--scenario", help="the run's scenario.json: frames are decoded by its profile")
    args = parser.parse_args(argv)
    return serve(args.host, args.port, args.socket, args.stats, args.idle, args.scenario)


if __name__ == "__main__":
    sys.exit(main())
