"""How a host waits (``timing.wait``) and what it asks of the OS for real time.

These machines pay tens of µs to wake a blocked process (docs/performance.md): a frame or a release
time waited for in the kernel is seen that much late. ``spin`` polls the transport instead (no
wake-up, one core busy); ``hybrid`` blocks until ``spin_margin`` before the expected event, then
spins — the wake-up is paid while there is still time. Each policy gives the same lockstep result:
only *when* a frame is seen changes, never which.

The realtime section: GC frozen and off, the loop thread's timer slack 1 ns (no privilege needed);
SCHED_FIFO, CPU affinity and mlockall when the OS permits (root here), never required — each one
asked for in the scenario and reported in the host's JSON.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import gc
import os
import sys
import threading
import time
from collections.abc import Iterator
from typing import Any

from bridge.cycle.stats import WAIT, CycleBudget
from bridge.scenario import TimingSpec
from bridge.transport import Frame, Transport

#: The margin never goes below this (the wake-up itself) nor above a third of the period.
MIN_SPIN_MARGIN_S = 50e-6
#: Added to the measured p99 wake-up lateness: the transport's own return path after the wake-up.
MARGIN_SLACK_S = 50e-6
#: While a host spins, another thread of it (zenoh's callback) that wants the GIL gets it within this
#: long (CPython's default is 5 ms, which would hold a received frame back that long).
SPIN_SWITCH_INTERVAL_S = 50e-6
_MCL_CURRENT, _MCL_FUTURE = 1, 2
_PR_SET_TIMERSLACK, _PR_GET_TIMERSLACK = 29, 30
#: Linux adds up to 50 µs of "timer slack" to every timed wait of a normal thread (measured here: a
#: 1 ms sleep loop wakes p50 55 µs late with it, 5 µs with 1 ns). SCHED_FIFO threads have none.
LOOP_TIMER_SLACK_NS = 1


def resolved_policy(timing: TimingSpec, transport_kind: str) -> str:
    """``auto`` → ``callback`` over Zenoh, ``hybrid`` in realtime over python-can, else ``block``.

    Measured (docs/performance.md): over udp_multicast hybrid takes the drive's release lateness
    from ~20 µs to ~2 µs and the command latency p99 from ~500 to ~460 µs. Over Zenoh frames arrive
    on zenoh's thread: spinning costs ~90 µs of latency there (that thread must take the GIL from
    the spinning loop, and the spinning takes CPU from zenoh's threads on a 2-core machine), while
    handling them in that thread (``callback``) saves the hand-off to the waiting one.

    :raises ValueError: ``callback`` asked for on a transport without a receiving thread.
    """
    if timing.wait == "callback" and transport_kind != "zenoh":
        raise ValueError(
            f"timing.wait = 'callback' needs a transport with a receiving thread of its own (zenoh); "
            f"{transport_kind!r} reads frames in the caller's thread: use block, spin or hybrid"
        )
    if timing.wait != "auto":
        return timing.wait
    if transport_kind == "zenoh":
        return "callback"
    return "hybrid" if timing.mode == "realtime" else "block"


def wake_lateness_s(samples: int = 200, sleep_s: float = 0.0005) -> list[float]:
    """How late a short sleep returns on this machine now, sorted (seconds; ~0.1 s to measure)."""
    late = []
    monotonic, sleep = time.monotonic, time.sleep
    for _ in range(samples):
        start = monotonic()
        sleep(sleep_s)
        late.append(monotonic() - start - sleep_s)
    return sorted(late)


def spin_margin_s(timing: TimingSpec) -> tuple[float, str]:
    """The hybrid margin and where it came from (the scenario, or measured now)."""
    if timing.spin_margin_us is not None:
        return timing.spin_margin_us * 1e-6, "scenario"
    late = wake_lateness_s()
    p99 = late[min(len(late) - 1, int(0.99 * len(late)))]
    margin = min(max(MIN_SPIN_MARGIN_S, p99 + MARGIN_SLACK_S), timing.step_s / 3)
    return margin, f"measured (sleep wake-up p99 {p99 * 1e6:.0f} us + {MARGIN_SLACK_S * 1e6:.0f} us)"


class Pacer:
    """A transport's ``recv`` under a wait policy.

    :param policy: ``block``, ``spin``, ``hybrid``, or ``callback`` (the host hands its cycle to the
        transport's receiving thread; what it still waits for itself, it waits for as ``block``).
    :param margin_s: hybrid: how long before the expected event spinning starts.
    """

    def __init__(self, transport: Transport, policy: str, margin_s: float = 0.0) -> None:
        if policy not in ("block", "spin", "hybrid", "callback"):
            raise ValueError(f"wait policy must be block, spin, hybrid or callback, got {policy!r}")
        self.transport = transport
        self.policy = policy
        self._wait = "block" if policy == "callback" else policy  # how recv_until / recv_around wait
        self.margin_s = margin_s
        self.spins = 0  # polls that found nothing (the CPU the policy costs, in turns)
        #: Time in the transport's receive (waiting, polling, taking the frame) is laid to WAIT.
        self.budget: CycleBudget | None = None

    def recv_until(self, deadline: float, expected_at: float | None = None) -> Frame | None:
        """The next frame that arrives before ``deadline`` (monotonic s), else None at the deadline.

        hybrid: spins from ``margin`` before the deadline and, when a frame is expected at
        ``expected_at``, also within ``margin`` of that moment; blocks in between.
        """
        if expected_at is not None and self._wait == "hybrid":
            frame = self._recv_around(expected_at, deadline - time.monotonic(), deadline)
        else:
            frame = self._recv_until(deadline)
        if self.budget is not None:
            self.budget.lap(WAIT)
        return frame

    def recv_around(self, expected_at: float | None, timeout_s: float) -> Frame | None:
        """The next frame within ``timeout_s``; one is expected at ``expected_at`` (None: unknown).

        hybrid: blocks until ``margin`` before ``expected_at``, spins until ``margin`` after it, then
        blocks again; block (or nothing expected) simply blocks.
        """
        frame = self._recv_around(expected_at, timeout_s)
        if self.budget is not None:
            self.budget.lap(WAIT)
        return frame

    def _recv_until(self, deadline: float) -> Frame | None:
        recv, monotonic = self.transport.recv, time.monotonic
        policy, margin = self._wait, self.margin_s
        while True:
            remaining = deadline - monotonic()
            if remaining <= 0:
                return None
            if policy == "block":
                return recv(remaining)
            if policy == "hybrid" and remaining > margin:
                frame = recv(remaining - margin)
            else:
                frame = recv(0)
                if frame is None:
                    self.spins += 1
                    continue
            if frame is not None:
                return frame

    def _recv_around(
        self, expected_at: float | None, timeout_s: float, spin_before: float | None = None
    ) -> Frame | None:
        """``spin_before``: also spin from ``margin`` before this moment (a release time) on."""
        recv, monotonic = self.transport.recv, time.monotonic
        now = monotonic()
        deadline = now + timeout_s
        if timeout_s <= 0:
            return None
        if self._wait == "block" or (expected_at is None and self._wait == "hybrid"):
            return recv(timeout_s)
        if self._wait == "spin":
            spin_from, spin_to = now, deadline
        else:
            spin_from, spin_to = expected_at - self.margin_s, expected_at + self.margin_s  # type: ignore[operator]
        tail = deadline if spin_before is None else spin_before - self.margin_s  # the last spin starts
        while now < deadline:
            if now < spin_from:
                frame = recv(min(spin_from, deadline) - now)
            elif now < spin_to or now >= tail:
                frame = recv(0)
                if frame is None:
                    self.spins += 1
            else:
                frame = recv(min(tail, deadline) - now)
                if spin_before is None:
                    return frame
            if frame is not None:
                return frame
            now = monotonic()
        return None


def raise_what_the_handler_raised(transport: Transport, raised: list[BaseException]) -> None:
    """After a host's cycle ran in the transport's receiving thread: raise, in the host's thread,
    what escaped its handler (kept by the transport) or what the handler caught and kept."""
    if transport.handler_error is not None:
        raise transport.handler_error
    if raised:
        raise raised[0]


def _io_threads_fifo(priority: int) -> list[int]:
    """SCHED_FIFO ``priority`` for the process's other threads (zenoh's, python-can's); their ids."""
    me = threading.get_native_id()
    done = []
    for entry in os.listdir("/proc/self/task"):
        tid = int(entry)
        if tid == me:
            continue
        try:
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
            done.append(tid)
        except OSError:
            pass
    return done


def _io_threads_normal(tids: list[int]) -> None:
    for tid in tids:
        with contextlib.suppress(OSError):
            os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))


def _libc() -> ctypes.CDLL | None:
    name = ctypes.util.find_library("c")
    return ctypes.CDLL(name, use_errno=True) if name is not None else None


def _set_timer_slack(nanoseconds: int) -> int | None:
    """prctl(PR_SET_TIMERSLACK) for this thread (no binding in os); returns the old slack, None if
    not possible."""
    libc = _libc()
    if libc is None or not sys.platform.startswith("linux"):
        return None
    old = libc.prctl(_PR_GET_TIMERSLACK, 0, 0, 0, 0)
    if old < 0 or libc.prctl(_PR_SET_TIMERSLACK, nanoseconds, 0, 0, 0) != 0:
        return None
    return old


def _mlockall() -> str | None:
    """mlockall(MCL_CURRENT | MCL_FUTURE) through libc (Python's os has no binding); None if done."""
    name = ctypes.util.find_library("c")
    if name is None:
        return "libc not found"
    libc = ctypes.CDLL(name, use_errno=True)
    if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) != 0:
        return os.strerror(ctypes.get_errno())
    return None


def _munlockall() -> None:
    name = ctypes.util.find_library("c")
    if name is not None:
        ctypes.CDLL(name).munlockall()


@contextlib.contextmanager
def realtime_section(
    enabled: bool,
    timing: TimingSpec | None = None,
    role: str = "drive",
    fifo_priority: int | None = None,
    policy: str = "block",
    own_process: bool = True,
) -> Iterator[dict[str, Any]]:
    """For the paced loop: GC off, and as the scenario asks and the OS permits, SCHED_FIFO, one CPU
    per host and locked memory; for any loop (lockstep too) start-up's objects frozen out of the
    collector's sight. What was done (or why not) is returned for the host's report.

    ``fifo_priority`` (the hosts' ``--sched-fifo``) overrides ``timing.sched_fifo_priority``;
    ``policy`` is the host's wait policy (spinning ones get a short GIL switch interval).
    In lockstep (``enabled`` False) a host in a process of its own (``own_process``) that blocks
    while it waits takes SCHED_FIFO as well (``timing.sched_fifo_lockstep``).
    """
    info: dict[str, Any] = {"gc_disabled": enabled, "gc_frozen": True, "sched_fifo": False}
    restore: list[Any] = []
    # Also in lockstep: start-up's objects (numpy, fmpy, the DBC, zenoh) never die; frozen, the
    # collector's full collections during the loop cost microseconds instead of milliseconds.
    gc.collect()
    gc.freeze()
    # Lockstep hosts that block while they wait take SCHED_FIFO too (never one that spins: two
    # spinning FIFO loops on two cores would starve the transport's threads).
    lockstep_fifo = (
        not enabled
        and own_process
        and timing is not None
        and timing.sched_fifo_lockstep
        and policy in ("block", "callback")
    )
    if enabled or lockstep_fifo:
        if enabled:
            gc.disable()
        priority = fifo_priority
        if priority is None:
            priority = timing.sched_fifo_priority if timing is not None else 0
        if priority and hasattr(os, "sched_setscheduler"):
            try:
                old = (os.sched_getscheduler(0), os.sched_getparam(0))
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
                info["sched_fifo"] = True
                info["sched_fifo_priority"] = priority
                restore.append(lambda: os.sched_setscheduler(0, old[0], old[1]))
                if timing is None or timing.io_threads_fifo:
                    # The transport's own threads (zenoh's network and callback threads) just below
                    # the loop: measured, this took Zenoh's late commands from 0.3-0.4 % to 0.05 %.
                    io = _io_threads_fifo(max(1, priority - 1))
                    info["io_threads_fifo"] = len(io)
                    restore.append(lambda: _io_threads_normal(io))
            except OSError as exc:
                info["sched_fifo_error"] = str(exc)
    if enabled:
        old_slack = _set_timer_slack(LOOP_TIMER_SLACK_NS)
        if old_slack is not None:
            info["timer_slack_ns"] = LOOP_TIMER_SLACK_NS
            restore.append(lambda: _set_timer_slack(old_slack))
        if timing is not None and timing.cpu_affinity and hasattr(os, "sched_setaffinity"):
            cpus = sorted(os.sched_getaffinity(0))
            if len(cpus) >= 2:
                # This thread only (Linux affinity is per thread): zenoh's threads stay free to run
                # on either CPU, so a spinning loop never sits on the CPU its frames come through.
                cpu = cpus[0] if role == "drive" else cpus[-1]
                try:
                    os.sched_setaffinity(0, {cpu})
                    info["cpu"] = cpu
                    restore.append(lambda: os.sched_setaffinity(0, cpus))
                except OSError as exc:
                    info["cpu_affinity_error"] = str(exc)
        if timing is not None and timing.lock_memory:
            error = _mlockall()
            info["memory_locked"] = error is None
            if error is not None:
                info["memory_lock_error"] = error
            else:
                restore.append(_munlockall)
        if timing is not None and policy in ("spin", "hybrid"):
            old_interval = sys.getswitchinterval()
            sys.setswitchinterval(SPIN_SWITCH_INTERVAL_S)
            restore.append(lambda: sys.setswitchinterval(old_interval))
    try:
        yield info
    finally:
        for undo in reversed(restore):
            with contextlib.suppress(OSError):
                undo()
        if enabled:
            gc.enable()
        gc.unfreeze()
