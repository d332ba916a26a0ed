"""Wait policies (bridge.hosts.pacing): every policy gives the same lockstep result as the in-process
loop (only when a frame is seen changes, never which), the pacer's waits end on time with a real
transport, and the realtime section reports what it was and was not allowed to do."""

from __future__ import annotations

import ctypes
import ctypes.util
import math
import os
import time
from pathlib import Path

import pytest
from bridge_util import assert_equals_in_process, paper

from bridge.hosts.pacing import Pacer, realtime_section, resolved_policy, spin_margin_s
from bridge.run import run_scenario
from bridge.transport import Frame, open_transport


@pytest.mark.parametrize("wait", ["block", "spin", "hybrid", "callback"])
@pytest.mark.slow
def test_each_wait_policy_gives_the_in_process_result_over_zenoh_processes(wait: str, tmp_path: Path) -> None:
    scenario = paper(0.5, **{"timing.wait": wait, "timing.spin_margin_us": 200.0})
    outcome = run_scenario(scenario, tmp_path, show_progress=False)
    assert outcome.exit_code == 0, outcome.message
    assert_equals_in_process(tmp_path, scenario)
    assert outcome.summary["timing"]["wait"] == wait
    assert outcome.summary["controller_timing"]["wait"] == wait


@pytest.mark.slow
def test_hybrid_over_a_virtual_bus_in_threads_equals_the_in_process_loop(tmp_path: Path) -> None:
    overrides = {"transport.kind": "virtual", "timing.wait": "hybrid", "timing.spin_margin_us": 100.0}
    scenario = paper(0.3, **overrides)
    outcome = run_scenario(scenario, tmp_path, show_progress=False)
    assert outcome.exit_code == 0, outcome.message
    assert_equals_in_process(tmp_path, scenario)


def test_auto_is_callback_over_zenoh_block_in_lockstep_and_hybrid_in_realtime_over_can() -> None:
    lockstep = paper(1.0).timing
    realtime = paper(1.0, **{"timing.mode": "realtime"}).timing
    assert resolved_policy(lockstep, "udp_multicast") == "block"
    assert resolved_policy(lockstep, "zenoh") == "callback"
    assert resolved_policy(realtime, "zenoh") == "callback"
    assert resolved_policy(realtime, "udp_multicast") == "hybrid"
    assert resolved_policy(paper(1.0, **{"timing.wait": "spin"}).timing, "zenoh") == "spin"
    with pytest.raises(ValueError, match="needs a transport with a receiving thread of its own"):
        resolved_policy(paper(1.0, **{"timing.wait": "callback"}).timing, "udp_multicast")


def test_the_callback_policy_on_a_can_bus_is_refused_in_one_line(tmp_path: Path) -> None:
    scenario = paper(0.05, **{"transport.kind": "virtual", "timing.wait": "callback"})
    outcome = run_scenario(scenario, tmp_path, show_progress=False)
    assert outcome.exit_code == 2
    assert "timing.wait = 'callback' needs a transport with a receiving thread" in outcome.message


@pytest.mark.slow
def test_the_realtime_drive_blocks_and_its_controller_answers_in_zenohs_thread(tmp_path: Path) -> None:
    scenario = paper(0.3, **{"timing.mode": "realtime"})
    outcome = run_scenario(scenario, tmp_path, show_progress=False)
    assert outcome.exit_code == 0, outcome.message
    assert outcome.summary["timing"]["wait"] == "block"
    assert outcome.summary["controller_timing"]["wait"] == "callback"


def test_the_margin_is_measured_and_bounded_by_a_third_of_the_period() -> None:
    margin, source = spin_margin_s(paper(1.0).timing)
    assert 50e-6 <= margin <= 0.001 / 3
    assert source.startswith("measured")
    given = paper(1.0, **{"timing.spin_margin_us": 120.0}).timing
    assert spin_margin_s(given) == (pytest.approx(120e-6), "scenario")


@pytest.mark.parametrize("policy", ["block", "spin", "hybrid"])
def test_recv_until_returns_the_frame_or_none_at_the_deadline(policy: str) -> None:
    with open_transport("virtual", f"pace-{policy}") as a, open_transport("virtual", f"pace-{policy}") as b:
        pacer = Pacer(b, policy, margin_s=0.002)
        start = time.monotonic()
        assert pacer.recv_until(start + 0.02) is None
        waited = time.monotonic() - start
        assert 0.02 <= waited < 0.5  # bounded; never early
        a.send(Frame(0x101, b"\x01"))
        assert pacer.recv_until(time.monotonic() + 1.0) == Frame(0x101, b"\x01")
        assert pacer.recv_around(time.monotonic() + 0.005, 0.03) is None
        a.send(Frame(0x102, b"\x02"))
        assert pacer.recv_around(time.monotonic(), 1.0) == Frame(0x102, b"\x02")
    if policy == "block":
        assert pacer.spins == 0
    else:
        assert pacer.spins > 0


def test_pacer_refuses_an_unknown_policy() -> None:
    bus = open_transport("virtual", "pace-bad")
    try:
        with pytest.raises(ValueError, match="block, spin, hybrid or callback"):
            Pacer(bus, "busy")
    finally:
        bus.close()


def test_realtime_section_reports_what_it_did_and_restores_the_thread() -> None:
    timing = paper(1.0, **{"timing.mode": "realtime", "timing.sched_fifo_priority": 10}).timing
    before_affinity = os.sched_getaffinity(0)
    before_policy = os.sched_getscheduler(0)
    slack_before = _timer_slack_ns()
    with realtime_section(True, timing, "controller") as info:
        assert info["gc_disabled"] is True
        assert info["timer_slack_ns"] == 1  # no privilege needed
        assert _timer_slack_ns() <= 1  # the kernel reports 0 for a SCHED_FIFO thread
        if os.geteuid() == 0:
            assert info["sched_fifo"] is True and info["sched_fifo_priority"] == 10
            assert os.sched_getscheduler(0) == os.SCHED_FIFO
        else:  # not permitted: said, never required
            assert info["sched_fifo"] is False and "sched_fifo_error" in info
        if len(before_affinity) >= 2:
            assert os.sched_getaffinity(0) == {max(before_affinity)} == {info["cpu"]}
    assert os.sched_getaffinity(0) == before_affinity
    assert os.sched_getscheduler(0) == before_policy
    assert _timer_slack_ns() == slack_before


def _timer_slack_ns() -> int:
    """PR_GET_TIMERSLACK of this thread, asked of the kernel through libc (the judge here)."""
    libc = ctypes.CDLL(ctypes.util.find_library("c"))
    return libc.prctl(30, 0, 0, 0, 0)


@pytest.mark.parametrize("kind", ["zenoh", "inprocess"])
@pytest.mark.slow
def test_the_cycle_budget_is_in_summary_json_and_its_parts_add_up(kind: str, tmp_path: Path) -> None:
    outcome = run_scenario(paper(0.5, **{"transport.kind": kind}), tmp_path, show_progress=False)
    assert outcome.exit_code == 0, outcome.message
    hosts = ["drive", "controller"] if kind == "zenoh" else ["drive"]
    for host in hosts:
        budget = outcome.summary["cycle_budget"][host]
        assert budget["stride"] == 7
        assert 66 <= budget["cycles_sampled"] <= 72  # every 7th of 500 cycles
        parts = budget["parts_us"]
        assert set(parts) == {"physics", "codec", "transport", "bookkeeping", "recording", "wait"}
        # Parts are slices of each cycle's own wall time: they never exceed it.
        assert budget["unattributed_us"]["min"] >= -1e-6
        total = math.fsum(part["mean"] for part in parts.values()) + budget["unattributed_us"]["mean"]
        assert total == pytest.approx(budget["wall_us"]["mean"], rel=1e-9)
        cpu = budget["cpu_us"]["mean"]
        assert cpu == pytest.approx(math.fsum(p["mean"] for n, p in parts.items() if n != "wait"), rel=1e-9)
        assert parts["physics"]["p50"] > 0 and parts["codec"]["p50"] > 0
    if kind == "zenoh":  # two processes wait for each other; one process never waits
        assert outcome.summary["cycle_budget"]["drive"]["parts_us"]["wait"]["p50"] > 0
    else:
        assert outcome.summary["cycle_budget"]["drive"]["parts_us"]["wait"]["p50"] == 0
        assert outcome.summary["cycle_budget"]["controller"] is None


def test_lock_memory_is_done_when_asked_and_permitted_and_reported() -> None:
    timing = paper(1.0, **{"timing.mode": "realtime", "timing.lock_memory": True}).timing
    with realtime_section(True, timing, "drive") as info:
        if os.geteuid() == 0:
            assert info["memory_locked"] is True
            with open("/proc/self/status") as status:
                locked_kb = next(int(line.split()[1]) for line in status if line.startswith("VmLck:"))
            assert locked_kb > 0  # the kernel says pages are locked
        else:
            assert info["memory_locked"] is False and info["memory_lock_error"]
    with open("/proc/self/status") as status:
        assert next(int(line.split()[1]) for line in status if line.startswith("VmLck:")) == 0
    default = paper(1.0, **{"timing.mode": "realtime"}).timing
    with realtime_section(True, default, "drive") as info:
        assert "memory_locked" not in info  # off unless asked (it trips the watchdogs here)


def test_without_sched_fifo_the_loop_thread_still_gets_a_1_ns_timer_slack() -> None:
    timing = paper(1.0, **{"timing.mode": "realtime", "timing.sched_fifo_priority": 0}).timing
    before = _timer_slack_ns()
    with realtime_section(True, timing, "drive") as info:
        assert info["sched_fifo"] is False
        assert _timer_slack_ns() == 1  # Linux's default 50 µs would make every timed wait that late
    assert _timer_slack_ns() == before
