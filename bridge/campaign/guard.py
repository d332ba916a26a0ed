"""The guard around each campaign point: a warm runner process that forks one process per point.

Dask has no per-task timeout, and a point that hangs inside an FMU (fmpy calls it through ctypes,
which releases the GIL) is never seen by a worker's heartbeats (../shared/notes/campaigns.md). So a
point never runs in the Dask worker itself: each worker thread keeps one :class:`PointRunner`, a
child process (``python -m bridge.campaign.guard``) that has imported the bridge once. For every
point it forks a child — its own process, with the bridge already imported (a fresh interpreter
and import cost ≈ 0.5 s; a fork a few ms) — that runs :func:`bridge.run.run_scenario` into the
point's run folder and reports its outcome on a pipe. The runner waits for the child with a
deadline (a pidfd: no polling); a child still running then is killed with its process group, and a
child that dies (a signal, ``os._exit``) is reported as what it was. The runner itself only dies
with its worker (``PR_SET_PDEATHSIG``), and so do the points (same rule, one level down): a worker
killed with SIGKILL leaves no process behind.

The point's own stdout and stderr go to ``point.log`` in its run folder.
"""

from __future__ import annotations

import contextlib
import ctypes
import gc
import os
import pickle
import select
import signal
import struct
import subprocess
import sys
import threading
import time
import traceback
from pathlib import Path
from typing import Any, BinaryIO

_PR_SET_PDEATHSIG = 1
_LENGTH = struct.Struct("<I")
#: Extra time the worker gives a runner beyond the point's own deadline before it kills the runner.
RUNNER_GRACE_S = 30.0
#: How long a runner may take to start (imports, warm-up) before the worker gives up on it.
RUNNER_START_S = 60.0
#: The warm-up run's length, in control cycles.
WARM_UP_CYCLES = 20


def die_with_parent() -> None:
    """``prctl(PR_SET_PDEATHSIG, SIGKILL)``: this process is killed when the thread that made it
    ends (so a worker killed with SIGKILL takes its runner and points with it)."""
    libc = ctypes.CDLL(None, use_errno=True)
    libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)


def send(stream: BinaryIO, message: Any) -> None:
    data = pickle.dumps(message, protocol=pickle.HIGHEST_PROTOCOL)
    stream.write(_LENGTH.pack(len(data)) + data)
    stream.flush()


def receive(stream: BinaryIO) -> Any:
    """The next message; EOFError when the other side has gone."""
    head = _read_exact(stream, _LENGTH.size)
    if head is None:
        raise EOFError("the other side closed the pipe")
    (size,) = _LENGTH.unpack(head)
    data = _read_exact(stream, size)
    if data is None:
        raise EOFError("the other side closed the pipe mid-message")
    return pickle.loads(data)


def _read_exact(stream: BinaryIO, size: int) -> bytes | None:
    """``size`` bytes from an unbuffered stream (a raw read returns what is there), None at EOF.
    Unbuffered, so that select() on the stream's fd never misses a message already read ahead."""
    parts: list[bytes] = []
    while size:
        chunk = stream.read(size)
        if not chunk:
            return None
        parts.append(chunk)
        size -= len(chunk)
    return b"".join(parts)


class RunnerLostError(Exception):
    """The runner process died or stopped answering (the point it ran is reported as crashed)."""


class PointRunner:
    """The worker's side: a runner process started on first use and again after it was lost."""

    def __init__(self) -> None:
        self._process: subprocess.Popen | None = None
        self._point_pid: int | None = None  # the point running now (it leads its process group)
        self._lock = threading.Lock()
        self.warm_up = True  # off for good once a warm-up did not finish (see run)
        self.use_zygote = True  # a runner the client forked before the engine started (embedded)

    def _start(self) -> subprocess.Popen | _Connected:
        zygote = _zygote_for_this_worker() if self.use_zygote else None
        if zygote is not None:
            try:
                return _Connected(zygote)
            except OSError:
                self.use_zygote = False  # gone: this worker starts runners of its own from now on
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        return subprocess.Popen(
            bufsize=0,
            args=[sys.executable, "-m", "bridge.campaign.guard", *([] if self.warm_up else ["--no-warm-up"])],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            start_new_session=True,  # a Ctrl-C at the user's terminal reaches the client, not the points
            preexec_fn=die_with_parent,
            env=env,
        )

    def run(self, request: dict[str, Any], timeout_s: float) -> dict[str, Any]:
        """Run one point (``request``: scenario, out_dir, timeout_s) and return its outcome."""
        with self._lock:
            fresh = self._process is None or self._process.poll() is not None
            if fresh:
                self._process = self._start()
            process = self._process
            try:
                send(process.stdin, {**request, "timeout_s": timeout_s})  # type: ignore[arg-type]
                try:
                    self._point_pid = self._answer(process, RUNNER_START_S)["started"]
                except RunnerLostError:
                    if not (fresh and self.warm_up):
                        raise
                    # The warm-up (a few cycles of this point, in the runner) did not finish: the
                    # point runs again, unwarmed, under its own deadline, and so do the next ones.
                    self.stop(kill_runner=True)
                    self.warm_up = self.use_zygote = False
                    self._process = process = self._start()
                    send(process.stdin, {**request, "timeout_s": timeout_s})  # type: ignore[arg-type]
                    self._point_pid = self._answer(process, RUNNER_START_S)["started"]
                return self._answer(process, timeout_s + RUNNER_GRACE_S)
            except (OSError, EOFError, RunnerLostError) as exc:
                self.stop(kill_runner=True)
                if isinstance(process, _Connected):
                    self.use_zygote = False
                code = process.wait()
                how = f"signal {-code} ({signal.Signals(-code).name})" if code < 0 else f"exit {code}"
                raise RunnerLostError(f"the point runner was lost ({how}): {exc}") from None
            finally:
                self._point_pid = None

    @staticmethod
    def _answer(process: subprocess.Popen, within_s: float) -> dict[str, Any]:
        ready, _, _ = select.select([process.stdout], [], [], within_s)
        if not ready:
            raise RunnerLostError(f"the point runner did not answer within {within_s:.0f} s")
        return receive(process.stdout)  # type: ignore[arg-type]

    def stop(self, kill_runner: bool = False) -> None:
        """Kill the point it is running (each point has its own process group) and the runner; a
        runner the client made (a zygote) is only let go, unless ``kill_runner``."""
        process = self._process
        if process is None or process.poll() is not None:
            return
        pid = self._point_pid
        if pid:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(pid, signal.SIGKILL)
        if isinstance(process, _Connected):
            process.close(kill=kill_runner)
            return
        with contextlib.suppress(ProcessLookupError):
            os.killpg(process.pid, signal.SIGKILL)
        process.wait()


#: Set by the client for an embedded cluster's workers: the runners it forked, one per worker.
ZYGOTES_ENV = "FJR_CAMPAIGN_RUNNERS"


def _zygote_for_this_worker() -> str | None:
    import json

    paths = json.loads(os.environ.get(ZYGOTES_ENV) or "[]")
    if not paths:
        return None
    try:
        from distributed import get_worker

        name = get_worker().name
    except (ImportError, ValueError):
        return None
    return paths[name] if isinstance(name, int) and 0 <= name < len(paths) else None


class _Connected:
    """A zygote runner reached by its socket: the shape of the Popen that PointRunner uses."""

    def __init__(self, path: str) -> None:
        import socket

        self._socket = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self._socket.connect(path)
        credentials = self._socket.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i"))
        self.pid = struct.unpack("3i", credentials)[0]
        self.stdin = self._socket.makefile("wb", buffering=0)
        self.stdout = self._socket.makefile("rb", buffering=0)
        self._closed = False
        self.returncode: int | None = None

    def poll(self) -> int | None:
        return self.returncode

    def wait(self) -> int:
        return self.returncode if self.returncode is not None else 0

    def close(self, kill: bool) -> None:
        if kill:
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.pid, signal.SIGKILL)
            self.returncode = -signal.SIGKILL
        else:
            self.returncode = 0
        for stream in (self.stdin, self.stdout, self._socket):
            with contextlib.suppress(OSError):
                stream.close()


# --- the runner process -------------------------------------------------------------------------


def _run_point(request: dict[str, Any], result_fd: int) -> None:
    """In the point's own process: run the scenario, write the outcome to ``result_fd``."""
    from bridge.run import run_scenario
    from bridge.scenario import Scenario

    out_dir = Path(request["out_dir"])
    out_dir.mkdir(parents=True, exist_ok=True)
    log = os.open(out_dir / "point.log", os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    os.dup2(log, 1)
    os.dup2(log, 2)
    os.close(log)
    try:
        scenario = Scenario.model_validate(request["scenario"])
        scenario = scenario.model_copy(update={"source": request.get("source")})
        outcome = run_scenario(scenario, out_dir, show_progress=False)
        result: dict[str, Any] = {
            "kind": "ran",
            "exit_code": outcome.exit_code,
            "message": outcome.message,
            "summary": outcome.summary,
        }
    except BaseException as exc:  # the point's own code raised: a row, never a lost task
        traceback.print_exc()
        result = {"kind": "raised", "message": f"{type(exc).__name__}: {exc}".splitlines()[0]}
    with os.fdopen(result_fd, "wb") as pipe:
        pipe.write(pickle.dumps(result, protocol=pickle.HIGHEST_PROTOCOL))


def _serve_one(request: dict[str, Any], replies: BinaryIO, watch: int | None = None) -> dict[str, Any]:
    """Fork the point's process, say its pid, wait for it up to its deadline, say how it ended.

    ``watch``: the worker's socket (a zygote): when the worker goes, so does its point."""
    read_fd, write_fd = os.pipe()
    started = time.monotonic()
    pid = os.fork()
    if pid == 0:  # the point
        code = 0
        try:
            os.close(read_fd)
            os.setsid()  # its own group: a timeout kills the point and everything it started
            die_with_parent()
            signal.signal(signal.SIGINT, signal.SIG_DFL)
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
            _run_point(request, write_fd)
        except BaseException:
            code = 70
        finally:
            os._exit(code)
    os.close(write_fd)
    send(replies, {"started": pid})
    pidfd = os.pidfd_open(pid)
    deadline = started + float(request["timeout_s"])
    chunks: list[bytes] = []
    reading, exited, timed_out = True, False, False
    while reading or not exited:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            timed_out = True
            break
        watched = ([read_fd] if reading else []) + ([pidfd] if not exited else [])
        ready, _, _ = select.select(watched + ([watch] if watch is not None else []), [], [], remaining)
        if watch is not None and watch in ready:
            timed_out = True  # the worker is gone (nothing else arrives while a point runs)
            break
        if read_fd in ready:
            chunk = os.read(read_fd, 1 << 16)
            if chunk:
                chunks.append(chunk)
            else:
                reading = False
        if pidfd in ready:
            exited = True
            if reading:  # the point has ended: what it wrote is all in the pipe
                while chunk := os.read(read_fd, 1 << 16):
                    chunks.append(chunk)
                reading = False
    if timed_out:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(pid, signal.SIGKILL)
    _, status, usage = os.wait4(pid, 0)
    os.close(read_fd)
    os.close(pidfd)
    wall_s = time.monotonic() - started
    cpu_s = usage.ru_utime + usage.ru_stime  # the point's and the processes it waited for
    if timed_out:
        return {
            "kind": "timeout",
            "wall_s": wall_s,
            "cpu_s": cpu_s,
            "message": f"still running after {request['timeout_s']:.1f} s (the point's timeout): killed",
        }
    if os.WIFSIGNALED(status):
        number = os.WTERMSIG(status)
        return {
            "kind": "crashed",
            "signal": number,
            "wall_s": wall_s,
            "cpu_s": cpu_s,
            "message": f"the point's process was killed by signal {number} ({signal.Signals(number).name})",
        }
    if chunks:
        result = pickle.loads(b"".join(chunks))
        result["wall_s"] = wall_s
        result["cpu_s"] = cpu_s
        return result
    code = os.WEXITSTATUS(status)
    return {
        "kind": "crashed",
        "wall_s": wall_s,
        "cpu_s": cpu_s,
        "message": f"the point's process exited with {code} before it reported",
    }


def main() -> int:
    """The runner: one request at a time from stdin, one outcome each on stdout."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the client stops points; a terminal's Ctrl-C does not
    requests = sys.stdin.buffer
    replies = sys.stdout.buffer
    sys.stdout = sys.stderr  # nothing may write on the reply pipe but send()
    # What every point uses, imported once here (each point is a fork of this process).
    import bridge.run
    import bridge.scenario  # noqa: F401

    serve(requests, replies, warmed="--no-warm-up" in sys.argv[1:])
    return 0


def serve(requests: BinaryIO, replies: BinaryIO, warmed: bool, watch: int | None = None) -> None:
    """Answer requests until the worker closes its end."""
    while True:
        try:
            request = receive(requests)
        except (EOFError, OSError):
            return
        if not warmed:
            warm_up(request)
            warmed = True
        try:
            send(replies, _serve_one(request, replies, watch))
        except OSError:  # the worker went while its point ran (the point was killed with it)
            return


def single_threaded() -> bool:
    """The kernel's thread count of this process is 1 (only then is a plain fork safe)."""
    with contextlib.suppress(OSError, ValueError), open("/proc/self/status", encoding="ascii") as status:
        for line in status:
            if line.startswith("Threads:"):
                return int(line.split()[1]) == 1
    return False


def start_zygotes(count: int, folder: Path, warm_request: dict[str, Any]) -> list[tuple[int, str]]:
    """Fork ``count`` runners from this (the client's, already warm) process before the engine
    starts, each warming up on ``warm_request`` while the engine starts and then serving one worker
    at a time on a Unix socket in ``folder``. Returns (pid, socket path) each; none unless this
    process is single-threaded. Saves each worker the ~1.3 s of a runner of its own (a fresh
    interpreter importing the bridge, then its warm-up) before its first point."""
    import socket

    if not single_threaded():
        return []
    folder.mkdir(parents=True, exist_ok=True)
    made = []
    for k in range(count):
        path = str(folder / f"runner-{k}.sock")
        with contextlib.suppress(FileNotFoundError):
            os.unlink(path)
        listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        listener.bind(path)
        listener.listen(1)
        sys.stdout.flush()
        sys.stderr.flush()
        pid = os.fork()
        if pid == 0:
            code = 0
            try:
                _zygote(listener, folder / f"runner-{k}.log", warm_request)
            except BaseException:
                code = 70
            finally:
                os._exit(code)
        listener.close()
        made.append((pid, path))
    return made


def _zygote(listener: Any, log_path: Path, warm_request: dict[str, Any]) -> None:
    os.setsid()
    die_with_parent()
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    null = os.open(os.devnull, os.O_RDONLY)
    log = os.open(log_path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    os.dup2(null, 0)
    os.dup2(log, 1)
    os.dup2(log, 2)
    keep = listener.fileno()
    os.closerange(3, keep)
    os.closerange(keep + 1, os.sysconf("SC_OPEN_MAX"))
    warm_up(warm_request)
    while True:
        connection, _ = listener.accept()
        with connection:
            serve(
                connection.makefile("rb", buffering=0),
                connection.makefile("wb", buffering=0),
                warmed=True,
                watch=connection.fileno(),
            )


def warm_up(request: dict[str, Any]) -> None:
    """Run the first point's scenario for a few cycles here, in the runner, before the first fork.

    Every cache a run fills is then filled once for all the points forked from here, as it is for
    runs one after another in one process: the drive protocol's DBC (cantools parses it in
    ~0.14 s), the FMU's description, compiled frame plans, lazily imported modules. Measured: a 5 s
    point forked from a runner that had only imported the bridge took 0.85 s, from a warmed one
    0.75 s, as in-process. A warm-up that raises is ignored (the point reports its own errors); one
    that hangs is the worker's to notice (:class:`PointRunner` then runs the point unwarmed).
    """
    import tempfile

    from bridge.run import run_scenario
    from bridge.scenario import Scenario

    with contextlib.suppress(Exception), tempfile.TemporaryDirectory(prefix="fjr-warm-up-") as folder:
        scenario = Scenario.model_validate(request["scenario"])
        scenario = scenario.model_copy(update={"source": request.get("source")})
        short = {"timing.duration_s": WARM_UP_CYCLES * scenario.timing.step_s, "expect": {}}
        log = os.open(Path(folder) / "warm-up.log", os.O_WRONLY | os.O_CREAT, 0o644)
        saved = os.dup(1), os.dup(2)
        os.dup2(log, 1)
        os.dup2(log, 2)
        try:
            run_scenario(scenario.with_overrides(**short), Path(folder) / "run", show_progress=False)
        finally:
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            for fd in (log, *saved):
                os.close(fd)
    gc.collect()
    gc.freeze()  # what is loaded now is never collected: a point's GC does not copy its pages


if __name__ == "__main__":
    sys.exit(main())
