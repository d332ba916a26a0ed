"""A host's records written by a process of their own, so the 1 kHz loop never pays for the writing.

Formatting CSV rows and candump/BLF records is Python work; done by a thread of the host it holds
the interpreter lock the cycle loop needs (measured: a realtime drive's release lateness p99 went
from ~0.4 ms to 2–8 ms with writer threads in the same process). A :class:`Spool` is a child process
(``python -m bridge.results.spool``) fed through a pipe: the host's side only hands over raw float
blocks (``ndarray.tobytes``) and lists of frame tuples, pickled, and the pipe write releases the lock.

The spool writes every CSV block as whole lines in one write, and bus frames in time order (frames
are held for :data:`REORDER_HORIZON_S` before they are written, since a received frame is stamped on
arrival); it flushes what it got at least every :data:`FLUSH_S`. When its host dies, even by
kill -9, the spool sees the pipe close and writes everything it has before it exits.
"""

from __future__ import annotations

import contextlib
import fcntl
import heapq
import io
import itertools
import os
import pickle
import struct
import subprocess
import sys
import threading
from collections import deque
from typing import TYPE_CHECKING, Any, BinaryIO

import numpy as np

if TYPE_CHECKING:
    from bridge.transport import Frame, Transport

#: Bus frames younger than this (relative to the newest seen) wait, so that late-observed frames
#: still land in time order; older ones are written.
REORDER_HORIZON_S = 0.25
#: The spool writes and flushes what it holds at least this often.
FLUSH_S = 0.25

#: One frame as the host hands it over, packed (a struct per frame costs the cycle loop ~0.3 µs and
#: hands over as one bytes object): timestamp s, arbitration id, flags, data length, data.
FRAME_RECORD = struct.Struct("<dIBB64s")
FLAG_RX, FLAG_FD, FLAG_EXTENDED, FLAG_REMOTE = 1, 2, 4, 8
#: The bus log hands its frames to the spool this often (a short hand-over keeps the lock short).
BUS_HAND_OVER_S = 0.1


F_SETPIPE_SZ = 1031  # Linux fcntl: set a pipe's capacity


#: The spool does no linear algebra: OpenBLAS's thread pool would only cost its start-up (~0.08 s CPU).
_SINGLE_THREAD_BLAS = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def _may_fork() -> bool:
    """Whether the spool can be a fork of this process: only when the kernel says it has one thread
    (a fork with other threads could copy a lock one of them holds). ``FJR_SPOOL_FORK=0`` never.

    A fork starts in a few ms; a fresh interpreter importing numpy and python-can costs ~0.2 s of
    CPU per host, which was a fifth of a 5 s in-process run and kept a campaign's two workers off
    two cores' worth of points (docs/campaigns.md)."""
    if os.environ.get("FJR_SPOOL_FORK", "1") == "0":
        return False
    try:
        with open("/proc/self/status", encoding="ascii") as status:
            for line in status:
                if line.startswith("Threads:"):
                    return int(line.split()[1]) == 1
    except (OSError, ValueError):
        pass
    return False


class _ForkedSpool:
    """The spool as a fork of its host: the shape of the ``subprocess.Popen`` it replaces."""

    def __init__(self, idle: bool) -> None:
        import traceback

        read_fd, write_fd = os.pipe()
        error_read, error_write = os.pipe()
        self.args = ["fork", "bridge.results.spool", *(["--idle"] if idle else [])]
        pid = os.fork()
        if pid == 0:  # the spool: the host's pipe on stdin, errors on the error pipe, nothing else open
            code = 1
            try:
                os.dup2(read_fd, 0)
                devnull = os.open(os.devnull, os.O_WRONLY)
                os.dup2(devnull, 1)
                os.dup2(error_write, 2)
                os.closerange(3, os.sysconf("SC_OPEN_MAX"))  # the write end too: EOF when the host dies
                code = main(idle)
            except BaseException:
                with contextlib.suppress(Exception):
                    os.write(2, traceback.format_exc().encode())
            finally:
                os._exit(code)
        os.close(read_fd)
        os.close(error_write)
        self.pid = pid
        self.stdin: BinaryIO = os.fdopen(write_fd, "wb")
        self.stderr: BinaryIO = os.fdopen(error_read, "rb")
        self.returncode: int | None = None

    def poll(self) -> int | None:
        if self.returncode is None:
            done, status = os.waitpid(self.pid, os.WNOHANG)
            if done:
                self.returncode = os.waitstatus_to_exitcode(status)
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        if self.returncode is None:
            if timeout is not None:
                import select

                pidfd = os.pidfd_open(self.pid)
                try:
                    if not select.select([pidfd], [], [], timeout)[0]:
                        raise subprocess.TimeoutExpired(self.args, timeout)
                finally:
                    os.close(pidfd)
            _, status = os.waitpid(self.pid, 0)
            self.returncode = os.waitstatus_to_exitcode(status)
        return self.returncode

    def kill(self) -> None:
        if self.returncode is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.pid, 9)


class SpoolError(OSError):
    """The spool process failed (it could not write a file, or it died)."""


class Spool:
    """The writing process of one host. Thread-safe: each message is one locked pickle write."""

    def __init__(self, idle: bool = False) -> None:
        """``idle``: run the writer under SCHED_IDLE (for a realtime host; see :func:`main`)."""
        self._process: subprocess.Popen | _ForkedSpool
        if _may_fork():
            self._process = _ForkedSpool(idle)
        else:
            self._process = subprocess.Popen(
                [sys.executable, "-m", "bridge.results.spool", *(["--idle"] if idle else [])],
                stdin=subprocess.PIPE,
                stdout=subprocess.DEVNULL,  # never the host's stdout (fjr run reads progress from it)
                stderr=subprocess.PIPE,
                # The spool ignores SIGINT/SIGTERM itself: it ends when its host closes the pipe.
                env={**os.environ, "PYTHONUNBUFFERED": "1", **_SINGLE_THREAD_BLAS},
            )
        self._pipe: BinaryIO = self._process.stdin  # type: ignore[assignment]
        with contextlib.suppress(OSError):  # a 1 MiB pipe: a second of records never waits on it
            fcntl.fcntl(self._pipe.fileno(), F_SETPIPE_SZ, 1 << 20)
        self._lock = threading.Lock()
        self._keys = itertools.count()
        self._closed = False

    def new_key(self) -> int:
        return next(self._keys)

    def send(self, message: tuple[Any, ...], payload: bytes | memoryview = b"") -> None:
        """One message: a small pickled tuple, then ``payload`` raw (written without a copy)."""
        data = pickle.dumps(message, protocol=pickle.HIGHEST_PROTOCOL)
        with self._lock:
            if self._closed:
                raise SpoolError("the spool is closed")
            try:
                self._pipe.write(len(data).to_bytes(4, "little") + data + len(payload).to_bytes(4, "little"))
                if len(payload):
                    self._pipe.write(payload)
                self._pipe.flush()
            except (BrokenPipeError, ValueError) as exc:
                raise SpoolError(f"the record writer process is gone: {self._error()}") from exc

    def _error(self) -> str:
        try:
            self._process.wait(timeout=5)
            return self._process.stderr.read().decode(errors="replace").strip().splitlines()[-1]
        except Exception:  # the best account there is; the caller raises anyway
            return f"exit {self._process.returncode}"

    def close(self, timeout: float = 300.0) -> None:
        """Let the spool write everything, and wait for it; raises if it failed."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            # The loop is over and the host waits for its spool: a SCHED_IDLE spool gets the CPU now,
            # so a host that failed reports before its peer's watchdog reacts (a realtime peer still
            # running beside it could starve the spool; seen once in four full test runs).
            with contextlib.suppress(OSError, AttributeError):
                os.sched_setscheduler(self._process.pid, os.SCHED_OTHER, os.sched_param(0))
            with contextlib.suppress(BrokenPipeError):
                self._pipe.close()
        try:
            code = _wait(self._process, timeout)
        except subprocess.TimeoutExpired:
            self._process.kill()
            raise SpoolError(f"the record writer did not finish within {timeout:g} s") from None
        if code != 0:
            raise SpoolError(f"the record writer failed: {self._error()}")


def _wait(process: subprocess.Popen | _ForkedSpool, timeout: float) -> int:
    """``process.wait(timeout)`` without its polling (sleeps of up to 50 ms: ~0.1 s a run, idle):
    a pidfd wakes the moment the process ends."""
    try:
        pidfd = os.pidfd_open(process.pid)
    except (AttributeError, OSError):  # no pidfd (old kernel) or already reaped
        return process.wait(timeout=timeout)
    try:
        import select

        if not select.select([pidfd], [], [], timeout)[0]:
            raise subprocess.TimeoutExpired(process.args, timeout)
    finally:
        os.close(pidfd)
    return process.wait()


class SpooledBusLog:
    """bus.log (candump) and bus.blf of every frame a transport sends and receives, via a spool.

    The observing thread (the cycle loop) only appends a tuple to a deque; a thread of this object
    hands the frames to the spool every :data:`FLUSH_S`.
    """

    def __init__(self, spool: Spool, log_path: str, blf_path: str | None, channel: str = "fjr0") -> None:
        import time

        self.spool = spool
        self.key = spool.new_key()
        spool.send(("bus_open", self.key, log_path, blf_path, channel))
        # Monotonic stamps shifted onto the wall clock once: candump/BLF viewers expect epoch seconds.
        self.offset = time.time() - time.monotonic()
        self._pending: deque[bytes] = deque()
        self._pack = FRAME_RECORD.pack
        self._transports: list[Transport] = []
        self._stop = threading.Event()
        self.recorded = 0
        self._thread = threading.Thread(target=self._hand_over_loop, name="bus-log", daemon=True)
        self._thread.start()

    def attach(self, transport: Transport) -> SpooledBusLog:
        transport.add_observer(self._observe)
        self._transports.append(transport)
        return self

    def _observe(self, frame: Frame, is_rx: bool) -> None:
        self.record(frame, is_rx, frame.timestamp)

    def record(self, frame: Frame, is_rx: bool, stamp: float) -> None:
        """One frame at ``stamp`` (time.monotonic). The file is written in stamp order (frames of one
        stamp in the order recorded), so a host that records frames itself with nondecreasing stamps
        gets them in the order it handled them (:class:`HandledFrames`)."""
        flags = (
            (FLAG_RX if is_rx else 0)
            | (FLAG_FD if frame.is_fd else 0)
            | (FLAG_EXTENDED if frame.is_extended_id else 0)
            | (FLAG_REMOTE if frame.is_remote else 0)
        )
        data = frame.data
        self._pending.append(self._pack(stamp + self.offset, frame.arbitration_id, flags, len(data), data))

    def _hand_over(self) -> None:
        pending = self._pending
        count = len(pending)
        if count:
            records = b"".join([pending.popleft() for _ in range(count)])
            self.spool.send(("bus_frames", self.key), records)
            self.recorded += count

    def _hand_over_loop(self) -> None:
        while not self._stop.wait(BUS_HAND_OVER_S):
            try:
                self._hand_over()
            except SpoolError:
                return  # stop() reports it

    def stop(self) -> None:
        """Detach, hand over the rest and close both files (the spool itself is closed by its owner)."""
        for transport in self._transports:
            transport.remove_observer(self._observe)
        self._transports.clear()
        self._stop.set()
        self._thread.join()
        self._hand_over()
        self.spool.send(("bus_close", self.key))


#: The controller host's own record of the bus (:class:`HandledFrames`): what ``fjr replay`` reads.
CONTROLLER_BUS_LOG = "controller_bus.log"


class HandledFrames:
    """A host's own record of the bus: every frame it handled, in the order it handled them.

    Not the transport's view (bus.log: every frame as it passed, stamped where the transport stamps
    it) but the host's: a received frame when the host took it, the frames it sent when it sent
    them. The stamps never go backwards (a frame stamped earlier than the one before it takes that
    one's stamp), so the file's order is the handling order — what ``fjr replay`` feeds back.
    """

    def __init__(self, bus_log: SpooledBusLog) -> None:
        self.bus_log = bus_log
        self._last = -float("inf")
        self._record = bus_log.record

    def received(self, frame: Frame, stamp: float) -> None:
        self._last = stamp = stamp if stamp > self._last else self._last
        self._record(frame, True, stamp)

    def sent(self, frames: list[Frame], stamp: float) -> None:
        self._last = stamp = stamp if stamp > self._last else self._last
        record = self._record
        for frame in frames:
            record(frame, False, stamp)

    def stop(self) -> None:
        self.bus_log.stop()


# ---- the spool process ------------------------------------------------------------------------
class _CsvFile:
    def __init__(self, path: str, columns: list[str]) -> None:
        self.fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        self.column_names = list(columns)
        self.columns = len(columns)
        self.recordings: list[tuple[Any, str]] = []  # (recording, record name) that get the rows too
        _write_all(self.fd, (",".join(columns) + "\r\n").encode())

    def rows(self, raw: bytes) -> None:
        values = np.frombuffer(raw, dtype=np.float64).reshape(-1, self.columns).tolist()
        # repr: the shortest text that reads back to the same float, so the CSV is bit-exact.
        lines = [",".join(map(repr, row)) for row in values]
        _write_all(self.fd, ("\r\n".join(lines) + "\r\n").encode() if lines else b"")
        for recording, name in self.recordings:
            recording.rows(name, values, lines)

    def close(self) -> None:
        os.close(self.fd)


class _BusLog:
    def __init__(self, log_path: str, blf_path: str | None, channel: str) -> None:
        import can

        self._can = can
        # python-can's candump writer formats into memory; _WholeLineFile puts the lines on disk.
        self._log_text = io.StringIO()
        self._log_file = _WholeLineFile(log_path)
        # The channel is each writer's default, resolved once, and the messages carry none: a
        # message's channel string costs BLFWriter a regular expression per frame (channel2int, 3 µs
        # of the ~7.5 µs a frame cost here). Both files are the same as with the channel on every
        # message (tested): candump prints the name, BLF numbers it from 1 (python-can's rule).
        self.writers = [can.CanutilsLogWriter(self._log_text, channel=channel)]
        if blf_path:
            number = can.util.channel2int(channel)
            self.writers.append(can.BLFWriter(blf_path, channel=1 if number is None else number + 1))
        self.heap: list[tuple[float, int, int, int, int, bytes]] = []
        self.sequence = itertools.count()
        #: Recordings (run.mcap parts) that get every frame as it is written, in the same order.
        self.recordings: list[Any] = []
        self.newest = -float("inf")

    def frames(self, records: bytes) -> None:
        for stamp, arbitration_id, flags, length, data in FRAME_RECORD.iter_unpack(records):
            heapq.heappush(self.heap, (stamp, next(self.sequence), arbitration_id, flags, length, data))
            self.newest = max(self.newest, stamp)

    def write(self, final: bool) -> None:
        horizon = self.newest - REORDER_HORIZON_S
        message = self._can.Message
        written: list[tuple[float, int, int, bytes]] = []
        while self.heap and (final or self.heap[0][0] <= horizon):
            stamp, _seq, arbitration_id, flags, length, data = heapq.heappop(self.heap)
            record = message(
                timestamp=stamp, arbitration_id=arbitration_id, is_extended_id=bool(flags & FLAG_EXTENDED),
                is_fd=bool(flags & FLAG_FD), data=data[:length], is_rx=bool(flags & FLAG_RX),
                is_remote_frame=bool(flags & FLAG_REMOTE), channel=None, check=False,
            )  # fmt: skip
            for writer in self.writers:
                writer.on_message_received(record)
            if self.recordings:
                written.append((stamp, arbitration_id, flags, data[:length]))
        for recording in self.recordings:
            recording.frames(written)
        self._log_file.append(self._log_text.getvalue().encode())
        self._log_text.seek(0)
        self._log_text.truncate()
        for writer in self.writers[1:]:
            writer.file.flush()

    def close(self) -> None:
        self.write(final=True)
        self._log_file.close()
        for writer in self.writers:
            writer.stop()


class _WholeLineFile:
    """A text file that a kill -9 at any moment leaves as whole lines.

    Linux copies a write into the page cache page by page and, when a fatal signal is pending,
    stops between pages with a short write; a spool killed (with its host) inside a write left a
    torn last line, which python-can's LogReader refuses (seen in CI). So no write here crosses a
    page boundary, and a line that would straddle one is moved past it: the gap is filled with
    spaces and a newline, a blank line that python-can's LogReader and can-utils' canplayer skip.
    """

    PAGE = 4096

    def __init__(self, path: str) -> None:
        self.fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        self.size = 0

    def append(self, text: bytes) -> None:
        page = self.PAGE
        chunk = bytearray()
        start = 0
        while start < len(text):
            end = text.index(b"\n", start) + 1
            line = text[start:end]
            room = page - (self.size + len(chunk)) % page
            if len(line) > room and len(line) <= page:  # it would straddle: pad to the boundary
                chunk += b" " * (room - 1) + b"\n"
            chunk += line
            start = end
        self.size = _write_in_pages(self.fd, self.size, bytes(chunk), page)

    def close(self) -> None:
        os.close(self.fd)


def _write_in_pages(fd: int, size: int, data: bytes, page: int) -> int:
    """Write ``data`` at the end of a file of ``size`` bytes, no write crossing a page boundary."""
    view = memoryview(data)
    while view:
        written = os.write(fd, view[: page - size % page])
        size += written
        view = view[written:]
    return size


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view) :]


def _read_exact(fd: int, size: int) -> bytes | None:
    chunks = []
    while size:
        chunk = os.read(fd, size)
        if not chunk:
            return None  # the host closed the pipe (or died)
        chunks.append(chunk)
        size -= len(chunk)
    return b"".join(chunks)


def _read_message(fd: int) -> tuple[tuple[Any, ...], bytes] | None:
    header = _read_exact(fd, 4)
    if header is None:
        return None
    data = _read_exact(fd, int.from_bytes(header, "little"))
    size = _read_exact(fd, 4)
    if data is None or size is None:
        return None
    payload = _read_exact(fd, int.from_bytes(size, "little")) if int.from_bytes(size, "little") else b""
    return None if payload is None else (pickle.loads(data), payload)


def serve(fd: int) -> None:
    """Write what the host sends until it closes the pipe (or dies), then close every file."""
    import select
    import time

    csv_files: dict[int, _CsvFile] = {}
    bus_logs: dict[int, _BusLog] = {}
    recordings: dict[int, Any] = {}
    last_flush = time.monotonic()
    try:
        while True:
            # Wake at least every FLUSH_S, so held frames are written even when the host is quiet.
            ready, _, _ = select.select([fd], [], [], FLUSH_S)
            if ready:
                message = _read_message(fd)
                if message is None:
                    break
                (kind, key, *rest), payload = message
                if kind == "csv_open":
                    csv_files[key] = _CsvFile(*rest)
                elif kind == "csv_rows":
                    csv_files[key].rows(payload)
                elif kind == "csv_close":
                    csv_files.pop(key).close()
                elif kind == "bus_open":
                    bus_logs[key] = _BusLog(*rest)
                elif kind == "bus_frames":
                    bus_logs[key].frames(payload)
                elif kind == "bus_close":
                    bus_logs.pop(key).close()
                elif kind == "mcap_open":
                    recordings[key] = _open_recording(*rest)
                elif kind == "mcap_record":  # a CSV's rows go to the recording too
                    csv_key, name = rest
                    recordings[key].record_open(name, csv_files[csv_key].column_names)
                    csv_files[csv_key].recordings.append((recordings[key], name))
                elif kind == "mcap_bus":  # a bus log's frames go to the recording too
                    bus_logs[rest[0]].recordings.append(recordings[key])
                elif kind == "mcap_close":
                    _close_recording(recordings.pop(key))
            if time.monotonic() - last_flush >= FLUSH_S:
                for log in bus_logs.values():
                    log.write(final=False)
                for recording in recordings.values():
                    recording.flush_if_due()
                last_flush = time.monotonic()
    finally:
        for log in bus_logs.values():
            log.close()
        for csv_file in csv_files.values():
            csv_file.close()
        for recording in recordings.values():
            _close_recording(recording)


def _open_recording(
    path: str, scenario: dict[str, Any], clock_offset_s: float | None, live: str | None
) -> Any:
    """A host's part of run.mcap (bridge.results.recording), fed by the CSVs and bus logs linked to it."""
    from bridge.results.live import LiveForwarder
    from bridge.results.recording import SpooledRecording
    from bridge.scenario import Scenario

    forward = LiveForwarder(live) if live else None
    return SpooledRecording(path, Scenario.model_validate(scenario), clock_offset_s, forward)


def _close_recording(recording: Any) -> None:
    recording.close()


def main(idle: bool | None = None) -> int:
    """The spool process: ``python -m bridge.results.spool [--idle]``, or a fork of its host."""
    import signal

    # Ctrl-C reaches the whole process group; the spool must outlive its host's last writes.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    # The writing must wait for the hosts, not they for it. For a realtime host (--idle) SCHED_IDLE
    # runs the spool only on a CPU nothing else wants and lets a waking host preempt it at once
    # (nice 19 alone still cost a realtime drive 1-2 ms of wake-up lateness at p99 on 2 cores);
    # a lockstep host keeps the CPU busy, so there nice 19 alone keeps the spool from starving.
    # The pipe holds seconds of records; the spool catches up in the gaps.
    with contextlib.suppress(OSError):
        os.nice(19)
    if idle if idle is not None else "--idle" in sys.argv[1:]:
        with contextlib.suppress(OSError, AttributeError):
            os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
    serve(sys.stdin.fileno())
    return 0


if __name__ == "__main__":
    sys.exit(main())
