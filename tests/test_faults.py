"""Faults on purpose (issue 12): seeded injection with exact accounting, in the in-process loop.

The judges: the receivers' own detection (alive-counter gaps, CRC, the drive's per-cycle command
slots) against the injector's counts; the Gilbert–Elliott chain against its stationary solution;
the watchdog's trip cycle against the recorded burst.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from bridge_util import STATE_COLUMNS, paper, plant_columns, run_fjr

from bridge.cycle.faults import FaultInjector
from bridge.protocol import layout
from bridge.run import run_scenario
from bridge.scenario import FaultsSpec, ScenarioError
from bridge.transport import Frame

COMMAND_ID = layout.TORQUE_COMMAND.arbitration_id(1)


def frames(n: int, arbitration_id: int = COMMAND_ID) -> list[Frame]:
    return [Frame(arbitration_id, bytes([i % 256, 1, 2, 3, 4, 5, 6, 7])) for i in range(n)]


def injector(*rules: dict, seed: int = 1) -> FaultInjector:
    return FaultInjector(FaultsSpec.model_validate({"seed": seed, "rule": list(rules)}))


def test_the_command_id_is_a_command() -> None:
    from bridge.cycle.stats import stream_of_id

    assert stream_of_id(COMMAND_ID) == "command"


# ---- the injector on its own ----------------------------------------------------------------------
def test_same_seed_same_pattern_and_another_rule_does_not_change_it() -> None:
    def kept(inj: FaultInjector) -> list[int]:
        numbered = [Frame(COMMAND_ID, i.to_bytes(4, "little")) for i in range(2000)]
        out = _without_duplicates(inj.apply(numbered))
        return [int.from_bytes(frame.data, "little") for frame in out]

    one = kept(injector({"stream": "command", "loss": 5}))
    assert len(one) < 2000
    assert one == kept(injector({"stream": "command", "loss": 5}))
    assert one != kept(injector({"stream": "command", "loss": 5}, seed=2))
    # A second fault (duplication) on the same stream: the same frames are lost as before.
    assert one == kept(injector({"stream": "command", "loss": 5}, {"stream": "command", "duplicate": 10}))


@pytest.mark.parametrize("percent", [0.1, 1.0, 20.0])
def test_bernoulli_loss_rate_within_four_sigma(percent: float) -> None:
    n = 100_000
    inj = injector({"stream": "command", "loss": percent})
    kept = len(inj.apply(frames(n)))
    p = percent / 100
    assert abs((n - kept) - n * p) < 4 * math.sqrt(n * p * (1 - p)) + 1
    assert inj.injected["command"]["loss"] == n - kept


@pytest.mark.slow
def test_gilbert_elliott_loss_rate_and_bursts_match_the_chain() -> None:
    p, r, one_minus_h, one_minus_k = 0.02, 0.25, 1.0, 0.0
    n = 200_000
    inj = injector({"stream": "command", "gemodel": [100 * p, 100 * r, 100 * one_minus_h, 100 * one_minus_k]})
    kept = {frame.data for frame in inj.apply(Frame(COMMAND_ID, i.to_bytes(4, "little")) for i in range(n))}
    lost = [Frame(COMMAND_ID, i.to_bytes(4, "little")).data not in kept for i in range(n)]
    bad = p / (p + r)  # stationary probability of the bad state
    rate = sum(lost) / n
    assert rate == pytest.approx(bad * one_minus_h + (1 - bad) * one_minus_k, rel=0.05)
    bursts, run = [], 0
    for flag in lost:
        if flag:
            run += 1
        elif run:
            bursts.append(run)
            run = 0
    # With 1-h = 1 a burst is a stay in the bad state: geometric with mean 1/r.
    assert sum(bursts) / len(bursts) == pytest.approx(1 / r, rel=0.05)


def test_corruption_flips_exactly_one_bit_and_duplicates_are_the_same_frame() -> None:
    source = frames(5000)
    inj = injector({"stream": "command", "corrupt": 10}, {"stream": "command", "duplicate": 10})
    out = inj.apply(source)
    assert len(out) == 5000 + inj.injected["command"]["duplicate"]
    flips = [
        bin(int.from_bytes(a.data, "little") ^ int.from_bytes(b.data, "little")).count("1")
        for a, b in zip(source, _without_duplicates(out), strict=True)
    ]
    assert set(flips) == {0, 1}
    corrupted = inj.injected["command"]
    assert sum(flips) == corrupted["corrupt"] - corrupted["duplicate_of_corrupted"] > 0


def _without_duplicates(out: list[Frame]) -> list[Frame]:
    kept: list[Frame] = []
    for frame in out:
        if kept and kept[-1] is frame:
            continue  # a duplicate is the very same frame object, right after the original
        kept.append(frame)
    return kept


def test_other_streams_and_nodes_are_left_alone() -> None:
    inj = injector({"stream": "command", "node": 2, "loss": 100})
    assert len(inj.apply(frames(100))) == 100  # node 1
    assert len(inj.apply(frames(100, layout.TORQUE_COMMAND.arbitration_id(2)))) == 0


# ---- runs: detected == injected --------------------------------------------------------------------
def _run(tmp_path: Path, name: str, seconds: float, *rules: dict, seed: int = 11) -> dict:
    scenario = paper(
        seconds,
        **{
            "transport.kind": "inprocess",
            "outputs.plots": False,
            "faults": {"seed": seed, "rule": list(rules)},
        },
    )
    outcome = run_scenario(scenario, tmp_path / name, show_progress=False)
    summary = json.loads((tmp_path / name / "summary.json").read_text())
    summary["_exit"] = outcome.exit_code
    return summary


@pytest.mark.parametrize("percent", [0.1, 1.0, 20.0])
@pytest.mark.parametrize("stream", ["command", "feedback"])
def test_seeded_loss_is_detected_exactly(tmp_path: Path, stream: str, percent: float) -> None:
    summary = _run(tmp_path, "run", 2.0, {"stream": stream, "loss": percent})
    injected = summary["faults"][stream]["injected"]["loss"]
    frames_ = summary["frames"][stream]
    assert injected > 0
    if stream == "command":  # the drive knows per cycle which command did not come
        assert (frames_["lost"], frames_["in_flight"]) == (injected, 0)
    else:
        # The controller sees a loss as a gap in a node's alive counter: the frames lost after the
        # last one that arrived leave no gap and stay "in flight" (docs/faults.md).
        assert frames_["lost"] + frames_["in_flight"] == injected
        assert 0 <= frames_["in_flight"] <= 4


@pytest.mark.slow
def test_a_faulty_run_is_reproducible_and_the_seed_matters(tmp_path: Path) -> None:
    rule = {"stream": "feedback", "gemodel": [1, 20, 50, 0]}
    _run(tmp_path, "a", 1.0, rule)
    _run(tmp_path, "b", 1.0, rule)
    _run(tmp_path, "c", 1.0, rule, seed=12)
    plant = {name: (tmp_path / name / "plant.csv").read_bytes() for name in "abc"}

    def without_wall(data: bytes) -> list[list[bytes]]:
        rows = [line.split(b",") for line in data.splitlines()]
        wall = rows[0].index(b"wall_s")
        return [row[:wall] + row[wall + 1 :] for row in rows]

    assert without_wall(plant["a"]) == without_wall(plant["b"])
    assert without_wall(plant["a"]) != without_wall(plant["c"])


def test_corrupted_and_duplicated_commands_are_caught_and_never_applied(tmp_path: Path) -> None:
    summary = _run(tmp_path, "run", 2.0, {"stream": "command", "corrupt": 2, "duplicate": 2})
    injected, command = summary["faults"]["command"]["injected"], summary["frames"]["command"]
    assert injected["corrupt"] > 0 and injected["duplicate"] > 0
    assert command["corrupted"] == injected["corrupt"]
    # A duplicate of a corrupted frame fails the CRC first: seen as corrupted, not as a duplicate.
    assert command["duplicated"] == injected["duplicate"] - injected["duplicate_of_corrupted"]
    drive = json.loads((tmp_path / "run" / "drive.json").read_text())
    assert drive["commands_rejected"] == command["corrupted"] + command["duplicated"]
    originals_corrupted = injected["corrupt"] - injected["duplicate_of_corrupted"]
    assert drive["commands_applied"] == command["sent"] - originals_corrupted


def test_corruption_where_no_crc_could_catch_it_is_refused(tmp_path: Path) -> None:
    summary = _run(tmp_path, "run", 0.1, {"stream": "feedback", "corrupt": 1})  # compact feedback: no CRC
    assert summary["_exit"] == 2
    drive = json.loads((tmp_path / "run" / "drive.json").read_text())
    assert "carry no CRC" in drive["reason"]


def test_a_burst_longer_than_the_watchdog_trips_it_at_the_exact_cycle(tmp_path: Path) -> None:
    # Bursts of lost commands to node 1 with a mean of 50 cycles (r = 2 %), none lost outside them.
    summary = _run(tmp_path, "run", 3.0, {"stream": "command", "node": 1, "gemodel": [1, 2, 100, 0]})
    drive = json.loads((tmp_path / "run" / "drive.json").read_text())
    ranges = drive["missing_command_cycles"]["1"]
    first_long = next(a for a, b in ranges if b - a + 1 >= 20)  # watchdog_ms = 20 at dt = 1 ms
    # The last valid command was for cycle first_long - 1; 20 ms later the drive trips.
    assert drive["watchdog_trip_times_s"][0] == pytest.approx((first_long - 1 + 20) * 1e-3, abs=1e-9)
    assert summary["_exit"] == 7  # the arm was torque-off afterwards: a drive fault


# ---- the command line -----------------------------------------------------------------------------
@pytest.mark.slow
def test_fault_options_on_the_command_line(tmp_path: Path) -> None:
    out = tmp_path / "run"
    result = run_fjr("run", "paper", "--transport", "inprocess", "--duration", "0.5", "--no-progress",
                     "--fault", "command:loss=5", "--fault-seed", "4", "--out", str(out),
                     "--expect", "commands_lost_max=1000")  # fmt: skip
    assert result.returncode == 0, result.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["faults"]["seed"] == 4
    assert summary["frames"]["command"]["lost"] == summary["faults"]["command"]["injected"]["loss"] > 0
    bad = run_fjr("run", "paper", "--transport", "inprocess", "--fault", "command:loss", "--out", str(out))
    assert bad.returncode == 2 and "--fault: expected numbers as in command:loss=1" in bad.stderr


@pytest.mark.slow
def test_realtime_faults_are_counted_exactly_as_in_lockstep(tmp_path: Path) -> None:
    rules = [{"stream": "command", "loss": 5.0, "duplicate": 2.0, "corrupt": 1.0}]
    common = {"transport.kind": "zenoh", "timing.mode": "realtime", "outputs.plots": False}
    scenario = paper(2.0, **common, faults={"seed": 4, "rule": rules})
    outcome = run_scenario(scenario, tmp_path / "rt", show_progress=False)
    # Wall-clock pacing on a shared machine: a stall of the host may trip a watchdog (exit 7); the
    # accounting below is exact either way.
    assert outcome.exit_code in (0, 7), outcome.message
    injected = outcome.summary["faults"]["command"]["injected"]
    command = outcome.summary["frames"]["command"]
    assert injected["loss"] > 100 and injected["duplicate"] > 40 and injected["corrupt"] > 20
    assert command["corrupted"] == injected["corrupt"]
    assert command["duplicated"] == injected["duplicate"] - injected["duplicate_of_corrupted"]
    assert command["lost"] + command["in_flight"] == injected["loss"]
    assert command["lost"] >= injected["loss"] - 2  # at most the last cycle's still on their way


@pytest.mark.slow
def test_a_realtime_delay_is_wall_time(tmp_path: Path) -> None:
    common = {"transport.kind": "zenoh", "timing.mode": "realtime", "outputs.plots": False}
    rules = [{"stream": "command", "delay_ms": 0.6}]
    outcome = run_scenario(paper(1.0, **common, faults={"rule": rules}), tmp_path / "d", show_progress=False)
    assert outcome.exit_code in (0, 7), outcome.message  # as above: wall-clock pacing
    injected = outcome.summary["faults"]["command"]["injected"]
    assert injected["delay"] >= 1990  # every command (but those sent after the drive stopped)
    # The round trip the drive measures (Sync sent -> command handed over) holds the 0.6 ms.
    assert outcome.summary["latency_us"]["p50"] >= 600


@pytest.mark.parametrize("kind", ["virtual", "zenoh"])
@pytest.mark.slow
def test_faults_over_a_transport_equal_the_in_process_loop_bit_for_bit(tmp_path: Path, kind: str) -> None:
    rules = [
        {"stream": "command", "loss": 2, "duplicate": 1},
        {"stream": "feedback", "node": 2, "gemodel": [1, 20, 50, 0]},
        {"stream": "sync", "loss": 0.5},
    ]
    faults = {"seed": 5, "rule": rules}
    common = {"outputs.plots": False, "outputs.bus_log": False, "faults": faults}
    reference = run_scenario(paper(1.5, **common, **{"transport.kind": "inprocess"}), tmp_path / "ip", False)
    transported = run_scenario(paper(1.5, **common, **{"transport.kind": kind}), tmp_path / kind, False)
    assert reference.exit_code == transported.exit_code == 0, transported.message
    a, b = plant_columns(tmp_path / "ip" / "plant.csv"), plant_columns(tmp_path / kind / "plant.csv")
    for name in STATE_COLUMNS:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    assert transported.summary["faults"] == reference.summary["faults"]
    for stream in ("command", "feedback", "sync"):
        for field in ("sent", "received", "lost", "duplicated", "corrupted"):
            assert transported.summary["frames"][stream][field] == reference.summary["frames"][stream][field]
    # Nothing was waited for in wall time: what the faults took was known to the drive's side.
    assert transported.summary["timing"]["lockstep_timeouts"] == 0


def _link_down(tmp_path: Path, name: str, duration_ms: float, kind: str = "inprocess") -> dict:
    scenario = paper(
        1.5,
        **{
            "transport.kind": kind,
            "outputs.plots": False,
            "outputs.bus_log": False,
            "faults": {"event": [{"kind": "link_down", "at_s": 1.0, "duration_ms": duration_ms}]},
        },
    )
    outcome = run_scenario(scenario, tmp_path / name, show_progress=False)
    summary = dict(outcome.summary)
    summary["_exit"] = outcome.exit_code
    summary["_drive"] = json.loads((tmp_path / name / "drive.json").read_text())
    return summary


def test_a_link_down_shorter_than_the_watchdog_loses_its_cycles_and_nothing_else(tmp_path: Path) -> None:
    summary = _link_down(tmp_path, "short", 10.0)  # cycles 1000..1009, both ways
    assert summary["_exit"] == 0 and summary["watchdog_trips"] == 0
    injected = summary["faults"]
    assert injected["sync"]["injected"]["link_down"] == 10
    assert injected["feedback"]["injected"]["link_down"] == 2 * 10
    # The controller saw nothing to answer, so sent nothing: no command lost. Cycle 1010 is not
    # answered either: its feedback's alive counter jumps by 11, which the controller's E2E check
    # (MaxDeltaCounter 1) refuses once; so 11 cycles without commands, 22 commands not in time.
    assert (summary["frames"]["command"]["lost"], summary["frames"]["command"]["not_in_time"]) == (0, 22)
    assert summary["_drive"]["missing_command_cycles"]["1"] == [[1000, 1010]]


@pytest.mark.slow
def test_a_link_down_longer_than_the_watchdog_trips_it_exactly_and_over_zenoh_alike(tmp_path: Path) -> None:
    summary = _link_down(tmp_path, "long", 30.0)
    assert summary["_exit"] == 7  # torque off from the trip on (a latched fault)
    # The last command came for cycle 999 (t = 0.999 s): the 20 ms watchdog trips at t = 1.019 s.
    assert summary["_drive"]["watchdog_trip_times_s"] == pytest.approx([1.019, 1.019], abs=1e-9)
    zenoh = _link_down(tmp_path, "zenoh", 30.0, kind="zenoh")
    assert zenoh["_exit"] == 7 and zenoh["timing"]["lockstep_timeouts"] == 0
    a, b = plant_columns(tmp_path / "long" / "plant.csv"), plant_columns(tmp_path / "zenoh" / "plant.csv")
    for name in STATE_COLUMNS:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    assert zenoh["faults"] == summary["faults"]


@pytest.mark.slow
def test_a_controller_stall_longer_than_the_watchdog_gives_safe_torque_off_then_recovery(
    tmp_path: Path,
) -> None:
    def stalled(kind: str) -> dict:
        scenario = paper(
            1.5,
            **{
                "transport.kind": kind,
                "outputs.plots": False,
                "outputs.bus_log": False,
                "drive.reset_faults": True,
                "faults": {"event": [{"kind": "controller_stall", "at_s": 1.0, "duration_ms": 50.0}]},
            },
        )
        outcome = run_scenario(scenario, tmp_path / kind, show_progress=False)
        summary = dict(outcome.summary)
        summary["_exit"] = outcome.exit_code
        summary["_drive"] = json.loads((tmp_path / kind / "drive.json").read_text())
        return summary

    summary = stalled("inprocess")
    drive = summary["_drive"]
    # The last command before the stall answered cycle 999: the watchdog trips 20 ms later.
    assert drive["watchdog_trip_times_s"] == pytest.approx([1.019, 1.019], abs=1e-9)
    # The stall ends at cycle 1050: the backlog (late answers, never applied) arrives first; the
    # status of cycle 1060 still says FAULT, the controller acknowledges (enable 0), and at cycle
    # 1061 its enable 1 brings both drives back: torque off for cycles 1019..1060.
    assert drive["final_state"] == ["ENABLED", "ENABLED"]
    assert [drive["drive_health"][n]["torque_off_cycles"] for n in ("1", "2")] == [42, 42]
    assert summary["frames"]["command"]["late"] > 0  # the stalled controller's backlog of answers
    assert summary["_exit"] == 7  # it was torque-off for some cycles: a drive fault, said so
    assert summary["faults"]["sync"]["injected"]["stall_held"] == 50
    zenoh = stalled("zenoh")
    assert zenoh["_drive"]["watchdog_trip_times_s"] == drive["watchdog_trip_times_s"]
    assert zenoh["_drive"]["drive_health"] == drive["drive_health"]
    assert zenoh["timing"]["lockstep_timeouts"] == 0


# ---- delay, jitter, reorder (simulated time) ---------------------------------------------------
def _cycles(inj: FaultInjector, sent: dict[int, list[Frame]], n_cycles: int, dt_s: float = 0.001) -> dict:
    """Cycle k hands ``sent[k]`` to the injector at k·dt; returns what arrives in each cycle."""
    return {k: inj.apply(sent.get(k, []), k * dt_s, "drive") for k in range(n_cycles)}


@pytest.mark.parametrize(
    ("delay_ms", "arrives_in"),
    [(0.0, 3), (0.001, 4), (0.999, 4), (1.0, 4), (2.5, 6), (3.0, 6), (3.001, 7)],
)
def test_a_delayed_frame_arrives_in_cycle_k_plus_the_delay_in_cycles_rounded_up(
    delay_ms: float, arrives_in: int
) -> None:
    inj = injector({"stream": "command", "delay_ms": delay_ms}) if delay_ms else injector()
    marked = Frame(COMMAND_ID, b"\x2a" * 8)
    arrived = _cycles(inj, {3: [marked]}, 10)
    assert [k for k, got in arrived.items() if got] == [arrives_in]
    assert inj.report().get("command", {}).get("injected", {}).get("delay", 0) == (1 if delay_ms else 0)


def test_delayed_frames_arrive_before_the_cycles_own_in_order_of_arrival_then_of_sending() -> None:
    inj = injector({"stream": "command", "node": 1, "delay_ms": 2.0})
    late_a, late_b = Frame(COMMAND_ID, b"\x01"), Frame(COMMAND_ID, b"\x02")
    own = Frame(layout.TORQUE_COMMAND.arbitration_id(2), b"\x03")  # node 2: not delayed
    arrived = _cycles(inj, {0: [late_a, late_b], 2: [own]}, 4)
    assert arrived[2] == [late_a, late_b, own]
    assert arrived[0] == arrived[1] == arrived[3] == []


def test_jitter_reorders_as_netem_does_and_every_overtaken_frame_is_counted() -> None:
    inj = injector({"stream": "command", "delay_ms": 3.0, "jitter_ms": 2.0}, seed=4)
    sent = {k: [Frame(COMMAND_ID, k.to_bytes(2, "little"))] for k in range(400)}
    arrived = _cycles(inj, sent, 410)
    order = [int.from_bytes(frame.data, "little") for k in range(410) for frame in arrived[k]]
    assert sorted(order) == list(range(400))  # nothing lost, nothing twice
    overtaken = sum(1 for i, value in enumerate(order) if value < max(order[: i + 1]))
    assert overtaken > 20  # ±2 ms around 3 ms reorders often
    counts = inj.report()["command"]["injected"]
    assert counts["overtaken"] == overtaken
    assert counts["delay"] == 400  # uniform in [1, 5] ms: never 0


def test_normal_jitter_never_goes_below_zero_and_its_spread_is_sigma() -> None:
    rule = {"stream": "command", "delay_ms": 2.0, "jitter_ms": 1.0, "distribution": "normal"}
    inj = injector(rule, seed=9)
    delays = [inj._rules[0].delay()[0] for _ in range(20000)]  # white box: the draws themselves
    assert min(delays) >= 0
    assert np.mean(delays) == pytest.approx(2000.0, abs=30.0)  # truncation at 0 is 2 sigma away
    assert np.std(delays) == pytest.approx(1000.0, rel=0.05)


def test_reorder_sends_that_share_at_once_and_needs_a_delay() -> None:
    inj = injector({"stream": "command", "delay_ms": 1.0, "reorder": 25.0}, seed=2)
    arrived = _cycles(inj, {k: [Frame(COMMAND_ID, k.to_bytes(2, "little"))] for k in range(2000)}, 2002)
    counts = inj.report()["command"]["injected"]
    at_once = sum(1 for k in range(2000) if Frame(COMMAND_ID, k.to_bytes(2, "little")) in arrived[k])
    assert counts["reorder"] == at_once
    assert counts["reorder"] + counts["delay"] == 2000
    assert abs(counts["reorder"] - 500) < 4 * math.sqrt(2000 * 0.25 * 0.75)
    with pytest.raises(ValueError, match="reorder: expected delay_ms > 0"):
        FaultsSpec.model_validate({"rule": [{"stream": "command", "reorder": 10}]})


def test_a_delay_rule_does_not_change_another_rules_losses() -> None:
    loss = {"stream": "command", "loss": 10.0}
    alone = injector(loss, seed=8)
    with_delay = injector(loss, {"stream": "command", "delay_ms": 1.0, "jitter_ms": 1.0}, seed=8)
    sent = {k: [Frame(COMMAND_ID, k.to_bytes(2, "little"))] for k in range(500)}
    got_alone = {f.data for frames_ in _cycles(alone, sent, 505).values() for f in frames_}
    got_delayed = {f.data for frames_ in _cycles(with_delay, sent, 505).values() for f in frames_}
    assert got_alone == got_delayed


@pytest.mark.parametrize("kind", ["inprocess", "zenoh"])
@pytest.mark.slow
def test_delayed_commands_arrive_late_overtaken_ones_count_as_reordered_none_is_applied(
    tmp_path: Path, kind: str
) -> None:
    rules = [{"stream": "command", "delay_ms": 1.0, "jitter_ms": 1.0, "reorder": 95.0}]
    scenario = paper(
        1.0,
        **{"transport.kind": kind, "outputs.plots": False, "faults": {"seed": 21, "rule": rules}},
    )
    outcome = run_scenario(scenario, tmp_path / kind, show_progress=False)
    assert outcome.exit_code == 0, outcome.message
    injected = outcome.summary["faults"]["command"]["injected"]
    command = outcome.summary["frames"]["command"]
    assert injected["delay"] > 0 and injected["overtaken"] > 0
    # The controller answers every cycle on time: every late command is one the faults delayed.
    assert command["late"] == injected["delay"] - injected["delayed_at_end"]
    assert command["reordered"] == injected["overtaken"]
    assert command["lost"] == 0
    assert command["sent"] == command["received"] + command["in_flight"]
    assert command["not_in_time"] == injected["delay"]  # each delayed command left its cycle without one
    drive = json.loads((tmp_path / kind / "drive.json").read_text())
    assert drive["commands_rejected"] == command["late"]  # never applied


def test_delayed_and_jittered_feedback_and_sync_are_told_from_losses(tmp_path: Path) -> None:
    rules = [
        {"stream": "feedback", "delay_ms": 0.5, "jitter_ms": 1.5, "reorder": 80.0, "loss": 1.0},
        {"stream": "sync", "delay_ms": 2.0, "reorder": 95.0, "loss": 0.5},
    ]
    summary = _run(tmp_path, "fb", 2.0, *rules, seed=3)
    assert summary["_exit"] == 0
    for stream in ("feedback", "sync"):
        injected = summary["faults"][stream]["injected"]
        frames_ = summary["frames"][stream]
        assert injected["overtaken"] > 10, stream
        assert frames_["reordered"] == injected["overtaken"], stream
        # Every loss found by a gap (or still in flight: after the last frame that came, or delayed
        # past the end), and none of the overtaken ones mistaken for one.
        missing = injected["loss"] + injected["delayed_at_end"]
        assert frames_["lost"] + frames_["in_flight"] == missing, stream
        assert frames_["lost"] >= injected["loss"] - 2, stream
        assert frames_["sent"] == frames_["received"] + frames_["lost"] + frames_["in_flight"], stream


@pytest.mark.slow
def test_delay_and_reorder_from_the_command_line(tmp_path: Path) -> None:
    run = run_fjr(
        "run", "paper", "--transport", "inprocess", "--duration", "0.3", "--no-progress",
        "--out", str(tmp_path / "cli"),
        "--fault", "feedback:delay_ms=0.5,jitter_ms=0.5,distribution=normal,reorder=50",
    )  # fmt: skip
    assert run.returncode == 0, run.stderr
    summary = json.loads((tmp_path / "cli" / "summary.json").read_text())
    rule = json.loads((tmp_path / "cli" / "scenario.json").read_text())["faults"]["rule"][0]
    chosen = (rule["delay_ms"], rule["jitter_ms"], rule["distribution"], rule["reorder"])
    assert chosen == (0.5, 0.5, "normal", 50.0)
    assert summary["faults"]["feedback"]["injected"]["delay"] > 0


# ---- drive reboot ------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["inprocess", "zenoh"])
@pytest.mark.slow
def test_a_drive_reboot_mid_run_loses_its_state_and_re_handshakes(tmp_path: Path, kind: str) -> None:
    event = {"kind": "drive_reboot", "node": 1, "at_s": 1.0, "duration_ms": 10.0}
    common = {"outputs.plots": False, "faults": {"seed": 1, "event": [event]}}
    outcome = run_scenario(paper(1.5, **common, **{"transport.kind": kind}), tmp_path / kind, False)
    # Node 1 was torque-off from its power loss until it was configured and enabled again: the
    # run is not clean (exit 7), and it says why.
    assert outcome.exit_code == 7, outcome.message
    assert "node 1 was torque-off for 20 cycles from t=1.000 s (NOT_CONFIGURED" in outcome.message
    plant = plant_columns(tmp_path / kind / "plant.csv")
    state = plant["drive_state[1]"]
    assert set(state[:1000]) == {1.0} and set(state[1020:]) == {1.0}  # ENABLED before and after
    assert set(state[1000:1020]) == {3.0}  # NOT_CONFIGURED from the power loss to the re-configuration
    assert set(plant["tau_applied[1]"][1000:1020]) == {0.0}
    assert set(plant["drive_state[2]"]) == {1.0}  # 10 ms without commands: under the 20 ms watchdog
    drive = json.loads((tmp_path / kind / "drive.json").read_text())
    controller = json.loads((tmp_path / kind / "controller.json").read_text())
    assert drive["reboots"] == {"1": 1}
    # The re-handshake: its status at cycle 1020 said NOT_CONFIGURED, the controller configured it
    # again (one TorqueLimitConfig, one ack), and the commands in between were refused.
    assert controller["reconfigurations"] == 1
    config = outcome.summary["frames"]["config"]
    assert config["sent"] == config["received"] == 3  # start-up's two, and the one re-configuration
    assert controller["streams"]["config"]["received"] == 3  # and an ack for each
    injected = outcome.summary["faults"]
    assert injected["feedback"]["injected"]["drive_off"] == 10  # compact feedback: one frame a cycle
    assert injected["status"]["injected"]["drive_off"] == 2  # the status and counters of cycle 1000
    # Back at cycle 1010: its first feedback after the gap fails the alive-counter check, so the
    # controller answers cycles 1011..1019, whose commands node 1 refuses (not configured).
    assert outcome.summary["frames"]["command"]["refused"] == 9
    assert drive["commands_rejected"] == 9


@pytest.mark.slow
def test_the_reboot_in_process_and_over_zenoh_are_the_same_run(tmp_path: Path) -> None:
    event = {"kind": "drive_reboot", "at_s": 0.5, "duration_ms": 5.0}  # every drive
    common = {"outputs.plots": False, "outputs.bus_log": False, "faults": {"seed": 2, "event": [event]}}
    ip = run_scenario(paper(1.0, **common, **{"transport.kind": "inprocess"}), tmp_path / "ip", False)
    zn = run_scenario(paper(1.0, **common, **{"transport.kind": "zenoh"}), tmp_path / "zn", False)
    assert ip.exit_code == zn.exit_code == 7
    a, b = plant_columns(tmp_path / "ip" / "plant.csv"), plant_columns(tmp_path / "zn" / "plant.csv")
    for name in (*STATE_COLUMNS, "drive_state[1]", "drive_state[2]"):
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    assert ip.summary["faults"] == zn.summary["faults"]
    assert ip.summary["frames"] == zn.summary["frames"]
    assert zn.summary["timing"]["lockstep_timeouts"] == 0


def test_only_a_reboot_names_a_drive_and_it_must_be_one_of_the_scenarios() -> None:
    with pytest.raises(ValueError, match="node: only a drive_reboot names a drive"):
        FaultsSpec.model_validate({"event": [{"kind": "link_down", "node": 1, "at_s": 1, "duration_ms": 5}]})
    with pytest.raises(ScenarioError, match=r"faults.event\[0\].node: 7 is not one of drive.node_ids"):
        reboot = {"kind": "drive_reboot", "node": 7, "at_s": 1, "duration_ms": 5}
        paper(1.0, **{"faults": {"event": [reboot]}})


@pytest.mark.parametrize("kind", ["inprocess", "zenoh"])
@pytest.mark.slow
def test_a_lost_reconfiguration_is_sent_again_at_the_next_status(tmp_path: Path, kind: str) -> None:
    # The first configuration after the reboot is lost: the drive stays NOT_CONFIGURED, says so in
    # its next status (20 cycles on), and the second one brings it back.
    event = {"kind": "drive_reboot", "node": 1, "at_s": 1.0, "duration_ms": 5.0}
    # Lose every other config frame of node 1, the first one first (in the good state 1-k = 100 %).
    rule = {"stream": "config", "node": 1, "gemodel": [100, 100, 0, 100]}
    faults = {"seed": 1, "event": [event], "rule": [rule]}
    outcome = run_scenario(paper(1.3, **{"transport.kind": kind, "outputs.plots": False, "faults": faults}),
                           tmp_path / kind, show_progress=False)  # fmt: skip
    assert outcome.exit_code == 7, outcome.message
    state = plant_columns(tmp_path / kind / "plant.csv")["drive_state[1]"]
    assert set(state[1000:1040]) == {3.0} and state[1040] == 1.0
    controller = json.loads((tmp_path / kind / "controller.json").read_text())
    assert controller["reconfigurations"] == 2
    injected = outcome.summary["faults"]["config"]["injected"]
    # Lost: the configuration of cycle 1020, and the ack of the one of cycle 1040 (so the drive is
    # configured, while the controller still waits for its ack: it commands it all the same).
    assert injected["loss"] == 2
    assert controller["streams"]["config"]["received"] == 2  # start-up's acks only


def test_must_trip_within_x_ms_of_a_stall_is_an_expectation(tmp_path: Path) -> None:
    stall = {"kind": "controller_stall", "at_s": 1.0, "duration_ms": 50.0}
    common = {"transport.kind": "inprocess", "outputs.plots": False, "faults": {"seed": 1, "event": [stall]}}
    expect = {"watchdog_trip_after_event_ms_max": 20.0, "exit_code": 7}
    outcome = run_scenario(paper(1.3, **common, expect=expect), tmp_path / "ok", show_progress=False)
    assert outcome.exit_code == 0, outcome.message  # tripped as expected: the verdict passes
    assert outcome.summary["watchdog_trip_after_event_ms"] == pytest.approx(19.0, abs=1e-6)
    strict = {"watchdog_trip_after_event_ms_max": 18.0, "exit_code": 7}
    failed = run_scenario(paper(1.3, **common, expect=strict), tmp_path / "strict", show_progress=False)
    assert failed.exit_code == 9


def test_a_rule_can_take_one_direction_of_the_config_stream(tmp_path: Path) -> None:
    event = {"kind": "drive_reboot", "node": 1, "at_s": 1.0, "duration_ms": 5.0}
    acks_lost = {"stream": "config", "direction": "to_controller", "loss": 100.0}
    faults = {"seed": 1, "event": [event], "rule": [acks_lost]}
    scenario = paper(1.1, **{"transport.kind": "inprocess", "outputs.plots": False, "faults": faults})
    outcome = run_scenario(scenario, tmp_path / "acks", show_progress=False)
    state = plant_columns(tmp_path / "acks" / "plant.csv")["drive_state[1]"]
    assert state[1020] == 1.0  # the configuration itself got through: the drive is back at once
    controller = json.loads((tmp_path / "acks" / "controller.json").read_text())
    assert controller["streams"]["config"]["received"] == 2  # only start-up's acks: this one was lost
    assert outcome.summary["faults"]["config"]["injected"]["loss"] == 1
