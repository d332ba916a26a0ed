"""Faults on purpose with the real drive protocols (issue 13: "the fault tests of the fault issue run on
every profile"), in lockstep.

ODrive CANSimple and CANopen PDOs carry no counter and no CRC, so only what a receiver can still
detect is injected: commands lost, in bursts or duplicated (the drive knows per cycle which command
came, and how many), and a controller stall. The judges: the drive's own per-cycle command slots
against the injector's counts; the watchdog's trip time against the recorded burst (each profile's
own watchdog: ODrive's axis watchdog, CiA 402's RPDO timeout); the same run over Zenoh bit for bit.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from bridge_util import STATE_COLUMNS, paper, plant_columns, run_fjr

from bridge.run import run_scenario
from bridge.scenario import ScenarioError

PROFILES = ["odrive", "cia402"]
#: How each profile says "no command for watchdog_ms": ODrive's WATCHDOG_TIMER_EXPIRED axis error,
#: CiA 301's RPDO-timeout EMCY (both from the drive's summary).
SAFE_OFF = {
    "odrive": ("axis_errors", {"1": 0x01000000, "2": 0x01000000}),
    "cia402": ("emcy", {"1": [0x8250], "2": [0x8250]}),
}


def _run(
    tmp_path: Path,
    name: str,
    profile: str,
    duration_s: float,
    faults: dict,
    kind: str = "inprocess",
    **overrides: object,
) -> dict:
    scenario = paper(
        duration_s,
        **{
            "drive.profile": profile,
            "transport.kind": kind,
            "outputs.plots": False,
            "outputs.bus_log": False,
            "faults": faults,
            **overrides,
        },
    )
    outcome = run_scenario(scenario, tmp_path / name, show_progress=False)
    summary = dict(outcome.summary)
    summary["_exit"] = outcome.exit_code
    summary["_drive"] = json.loads((tmp_path / name / "drive.json").read_text())
    return summary


@pytest.mark.parametrize("profile", PROFILES)
@pytest.mark.slow
def test_lost_and_duplicated_commands_are_detected_exactly(tmp_path: Path, profile: str) -> None:
    summary = _run(
        tmp_path, "run", profile, 2.0, {"seed": 3, "rule": [{"stream": "command", "loss": 3, "duplicate": 2}]}
    )
    injected, command = summary["faults"]["command"]["injected"], summary["frames"]["command"]
    assert injected["loss"] > 0 and injected["duplicate"] > 0
    assert command["lost"] == injected["loss"]
    assert command["duplicated"] == injected["duplicate"]
    assert command["received"] == command["sent"] - injected["loss"] + injected["duplicate"]
    missing = summary["_drive"]["missing_command_cycles"]
    assert sum(b - a + 1 for node in ("1", "2") for a, b in missing[node]) == injected["loss"]
    assert summary["_exit"] == 0 and summary["watchdog_trips"] == 0  # no burst as long as 20 ms


@pytest.mark.parametrize("profile", PROFILES)
@pytest.mark.slow
def test_a_burst_longer_than_the_watchdog_trips_it_at_the_exact_cycle_in_the_profiles_terms(
    tmp_path: Path, profile: str
) -> None:
    # Bursts of lost commands to node 1 with a mean of 50 cycles (r = 2 %), none lost outside them.
    summary = _run(
        tmp_path, "run", profile, 3.0, {"rule": [{"stream": "command", "node": 1, "gemodel": [1, 2, 100, 0]}]}
    )
    drive = summary["_drive"]
    ranges = drive["missing_command_cycles"]["1"]
    first_long = next(a for a, b in ranges if b - a + 1 >= 20)  # watchdog_ms = 20 at dt = 1 ms
    # The last command came for cycle first_long - 1; 20 ms later node 1's drive trips, node 2 runs on.
    assert drive["watchdog_trip_times_s"] == pytest.approx([(first_long - 1 + 20) * 1e-3], abs=1e-9)
    key, both = SAFE_OFF[profile]
    assert drive[key]["1"] == both["1"]
    assert summary["_exit"] == 7


def _stalled(tmp_path: Path, profile: str, duration_ms: float, **overrides: object) -> dict:
    """The paper scenario for 1.5 s with the controller stalled from t = 1 s for ``duration_ms``."""
    stall = {"kind": "controller_stall", "at_s": 1.0, "duration_ms": duration_ms}
    return _run(tmp_path, "run", profile, 1.5, {"event": [stall]}, **overrides)


@pytest.mark.parametrize("profile", PROFILES)
@pytest.mark.slow
def test_a_controller_stall_shorter_than_the_watchdog_costs_its_cycles_and_nothing_else(
    tmp_path: Path, profile: str
) -> None:
    summary = _stalled(tmp_path, profile, 10.0)
    assert summary["_exit"] == 0 and summary["watchdog_trips"] == 0
    # Cycles 1000..1009 get no command; at cycle 1010 the stalled controller's backlog of ten answers
    # arrives with that cycle's own: the drive takes the last, the other ten per drive are repeats.
    assert summary["_drive"]["missing_command_cycles"] == {"1": [[1000, 1009]], "2": [[1000, 1009]]}
    command = summary["frames"]["command"]
    assert (command["lost"], command["duplicated"], command["sent"]) == (20, 20, 3000)


@pytest.mark.parametrize("profile", PROFILES)
def test_a_controller_stall_longer_than_the_watchdog_gives_safe_torque_off_in_the_profiles_terms(
    tmp_path: Path, profile: str
) -> None:
    summary = _stalled(tmp_path, profile, 50.0)
    drive = summary["_drive"]
    # The last command before the stall answered cycle 999: both watchdogs trip 20 ms later.
    assert drive["watchdog_trip_times_s"] == pytest.approx([1.019, 1.019], abs=1e-9)
    key, expected = SAFE_OFF[profile]
    assert drive[key] == expected
    assert summary["_exit"] == 7  # torque off from then on (neither profile resets by itself)


@pytest.mark.parametrize("profile", PROFILES)
@pytest.mark.slow
def test_profile_faults_over_zenoh_equal_the_in_process_loop_bit_for_bit(
    tmp_path: Path, profile: str
) -> None:
    faults = {
        "seed": 5,
        "rule": [
            {"stream": "command", "loss": 2, "duplicate": 1},
            {"stream": "command", "node": 2, "gemodel": [1, 20, 50, 0]},
        ],
        "event": [{"kind": "controller_stall", "at_s": 0.6, "duration_ms": 12.0}],
    }
    reference = _run(tmp_path, "ip", profile, 1.0, faults)
    zenoh = _run(tmp_path, "zenoh", profile, 1.0, faults, kind="zenoh")
    assert reference["_exit"] == zenoh["_exit"] == 0
    a, b = plant_columns(tmp_path / "ip" / "plant.csv"), plant_columns(tmp_path / "zenoh" / "plant.csv")
    for name in STATE_COLUMNS:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    assert zenoh["faults"] == reference["faults"]
    assert zenoh["frames"]["command"] == reference["frames"]["command"]
    # Nothing was waited for in wall time: the drive's side knew what the faults took.
    assert zenoh["timing"]["lockstep_timeouts"] == 0


@pytest.mark.parametrize(
    ("profile", "faults", "mode", "says"),
    [
        (
            "odrive",
            {"rule": [{"stream": "feedback", "loss": 1}]},
            "lockstep",
            "'feedback' cannot be injected",
        ),
        ("cia402", {"rule": [{"stream": "sync", "loss": 1}]}, "lockstep", "'sync' cannot be injected"),
        ("cia402", {"rule": [{"stream": "command", "corrupt": 1}]}, "lockstep", "carry no CRC"),
        ("odrive", {"rule": [{"stream": "command", "delay_ms": 2}]}, "lockstep", "delay, jitter and reorder"),
        (
            "cia402",
            {"event": [{"kind": "link_down", "at_s": 0.1, "duration_ms": 5}]},
            "lockstep",
            "'link_down'",
        ),
        (
            "odrive",
            {"event": [{"kind": "drive_reboot", "at_s": 0.1, "duration_ms": 5}]},
            "lockstep",
            "not modelled",
        ),
        ("cia402", {"rule": [{"stream": "command", "loss": 1}]}, "realtime", "lockstep only"),
    ],
)
def test_faults_a_profile_could_not_detect_are_refused_in_one_line(
    profile: str, faults: dict, mode: str, says: str
) -> None:
    with pytest.raises(ScenarioError) as error:
        paper(
            0.1,
            **{"drive.profile": profile, "timing.mode": mode, "transport.kind": "zenoh", "faults": faults},
        )
    assert says in str(error.value) and f"drive.profile {profile!r}" in str(error.value)


@pytest.mark.slow
def test_profile_faults_on_the_command_line(tmp_path: Path) -> None:
    out = tmp_path / "run"
    result = run_fjr("run", "paper", "--transport", "inprocess", "--profile", "cia402", "--duration", "0.5",
                     "--no-progress", "--fault", "command:loss=5", "--fault-seed", "4",
                     "--out", str(out))  # fmt: skip
    assert result.returncode == 0, result.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"]["command"]["lost"] == summary["faults"]["command"]["injected"]["loss"] > 0
    refused = run_fjr("run", "paper", "--transport", "inprocess", "--profile", "odrive", "--duration", "0.1",
                      "--no-progress", "--fault", "feedback:loss=5",
                      "--out", str(tmp_path / "refused"))  # fmt: skip
    assert refused.returncode == 2
    assert len(refused.stderr.strip().splitlines()) == 1 and "cannot be injected" in refused.stderr


@pytest.mark.slow
def test_a_stall_longer_than_the_heartbeat_consumer_time_faults_cia402_drives_with_emcy_0x8130(
    tmp_path: Path,
) -> None:
    # The master configures each drive to watch its heartbeat (0x1016: node 0x7F, 300 ms) and sends
    # one every 100 answers. With the RPDO timeout out of the way (1 s), a 400 ms stall at t = 1 s
    # leaves the heartbeat of answer 900 (t = 0.9 s) the last: both drives fault at t = 1.2 s.
    summary = _stalled(tmp_path, "cia402", 400.0, **{"drive.watchdog_ms": 1000.0})
    drive = summary["_drive"]
    assert drive["emcy"] == {"1": [0x8130], "2": [0x8130]}  # CiA 301: heartbeat error
    assert drive["watchdog_trip_times_s"] == []  # not the RPDO timeout
    torque_off = [drive["drive_health"][n]["torque_off_cycles"] for n in ("1", "2")]
    assert torque_off == [300, 300]  # from 1.2 s to the end
    assert summary["_exit"] == 7


def test_a_cia402_drive_with_a_sync_window_faults_when_sync_stops(tmp_path: Path) -> None:
    # drive.sync_window_us = 500: the master writes 0x1007, and a drive expects each SYNC within the
    # 1 ms cycle period + 0.5 ms. The last SYNC before a 10 ms stall at t = 1 s came with the answer
    # of cycle 999 (t = 0.999 s): at t = 1.001 s, 2 ms later, both drives fault with EMCY 0x8100 -
    # long before the 20 ms RPDO timeout, which the same stall without a window never reaches.
    summary = _stalled(tmp_path, "cia402", 10.0, **{"drive.sync_window_us": 500.0})
    drive = summary["_drive"]
    assert drive["emcy"] == {"1": [0x8100], "2": [0x8100]}
    torque_off = [drive["drive_health"][n]["torque_off_cycles"] for n in ("1", "2")]
    assert torque_off == [499, 499]  # from 1.001 s on
    assert summary["_exit"] == 7
    with pytest.raises(ScenarioError, match="sync_window_us: a CANopen object"):
        paper(0.1, **{"drive.profile": "odrive", "drive.sync_window_us": 500.0})
