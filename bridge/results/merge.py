"""One run folder from the two hosts' files: summary.json, timeseries.csv and plots.

Each host writes its own report (drive.json, controller.json) and record (plant.csv,
controller.csv); :func:`merge_results` joins them on the cycle number k (docs/results.md).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from bridge.protocol.busload import warn_threshold_percent
from bridge.protocol.profiles import get_profile
from bridge.results.jsonio import read_json, write_json
from bridge.results.metrics import join_on_cycle, merged_tracking, percentiles
from bridge.results.plots import plot_torque, plot_tracking
from bridge.results.records import ColumnRecorder, load_record
from bridge.scenario import Scenario

SUMMARY_FORMAT = "fjr-hil/summary/1"

#: Each stream is counted where it is sent and where it is received (lost/corrupted/late).
STREAM_DIRECTION = {
    "command": ("controller", "drive"),
    "config": ("controller", "drive"),
    "feedback": ("drive", "controller"),
    "status": ("drive", "controller"),
    "sync": ("drive", "controller"),
}


def bus_load_summary(scenario: Scenario) -> dict[str, Any]:
    """What the scenario's traffic needs on one CAN bus (on Zenoh: what a gateway's bus would carry),
    as its drive profile configures it."""
    load = get_profile(scenario.drive.profile).bus_load(scenario)
    return {
        "percent": load.percent,  # worst-case bit stuffing
        "percent_without_stuffing": load.percent_without_stuffing,
        "ceiling_percent": warn_threshold_percent,  # the design ceiling: over it, the warning
        "fastest_rate_hz": load.fastest_rate_hz,  # the rate at which these frames fill the bus
        "bitrate": load.bitrate,
        "fd": load.fd,
        "warning": load.warning,
        "profile": scenario.drive.profile,
        "breakdown": {item.name: item.percent for item in load.breakdown},
    }


def command_accounting(
    scenario: Scenario, drive: dict[str, Any], ctrl_record: ColumnRecorder | None, sent: int, received: int
) -> tuple[int, int]:
    """(lost, in flight) commands, so that sent = received + lost + in flight.

    The controller sent one command per joint for every cycle in its record. Those answering a
    cycle after the last one a command of that joint arrived for (in lockstep: after the last cycle
    the drive stepped) were still on their way when the drive stopped (or sent after it stopped);
    every other command that never arrived was lost.
    """
    if ctrl_record is None or not ctrl_record.rows:
        return max(0, sent - received), 0
    answered = np.unique(ctrl_record.column("k").astype(np.int64))
    last = drive.get("last_command_cycle", {})
    # Lockstep: the drive waited for the commands of every cycle it stepped, the last one too; one
    # that did not come by then was lost (or came too late), never still on its way.
    stepped = int(drive.get("cycles", 0)) - 1 if scenario.timing.mode == "lockstep" else -1
    in_flight = sum(
        int(np.count_nonzero(answered > max(stepped, int(last.get(str(node), -1)))))
        for node in scenario.drive.node_ids
    )
    return max(0, sent - received - in_flight), in_flight


def trip_after_first_event_ms(scenario: Scenario, trip_times_s: list[float]) -> float | None:
    """How long after the first fault event on the timeline (its start) a watchdog first tripped,
    in ms of simulated time; None without an event, or without a trip at or after it."""
    starts = sorted(event.at_s for event in scenario.faults.event)
    if not starts:
        return None
    after = sorted(t for t in trip_times_s if t >= starts[0] - 1e-9)
    return (after[0] - starts[0]) * 1000.0 if after else None


def merge_results(
    scenario: Scenario,
    out_dir: Path,
    processes: dict[str, Any],
    wall_s: float,
    skip_plots: Callable[[], str | None] | None = None,
) -> dict[str, Any]:
    """Join both hosts' files on the cycle number and write summary.json, timeseries.csv, plots.

    ``skip_plots`` says why the plots are not to be drawn (a second stop request), or None.
    summary.json's ``files`` says which of the run's files were written and which were not.
    """
    reports = {
        "drive": read_json(out_dir / "drive.json"),
        "controller": read_json(out_dir / "controller.json"),
    }
    drive, ctrl = reports["drive"], reports["controller"]
    drive_record = load_record(out_dir / "plant.csv")
    ctrl_record = load_record(out_dir / "controller.csv")
    tracking: dict[str, Any] = {}
    not_written: dict[str, str] = {}
    if drive_record is not None and ctrl_record is not None and drive_record.rows and ctrl_record.rows:
        tracking = merged_tracking(drive_record, ctrl_record)
        write_timeseries(out_dir / "timeseries.csv", drive_record, ctrl_record)
        skipped = skip_plots() if skip_plots is not None and scenario.outputs.plots else None
        if skipped:
            not_written.update({name: f"skipped: {skipped}" for name in PLOT_FILES})
        elif scenario.outputs.plots:
            write_plots(scenario, out_dir, drive_record, ctrl_record)
    else:
        why = "no cycle recorded by both hosts"
        not_written.update({name: why for name in ("timeseries.csv", *PLOT_FILES)})
    streams: dict[str, Any] = {}
    for name, (sender, receiver) in STREAM_DIRECTION.items():
        sent = reports[sender].get("streams", {}).get(name, {})
        got = reports[receiver].get("streams", {}).get(name, {})
        stream = {
            "sent": sent.get("sent", 0),
            "received": got.get("received", 0),
            "lost": got.get("lost", 0),
            "in_flight": 0,
            "corrupted": got.get("corrupted", 0),
            "late": got.get("late", 0),
            "stale": got.get("stale", 0),
            "duplicated": got.get("duplicated", 0),
            "reordered": got.get("reordered", 0),
            "refused": got.get("refused", 0),
        }
        if name == "command":
            # The drive's own count: cycles whose command was not there when it was needed.
            stream["not_in_time"] = stream["lost"]
            stream["lost"], stream["in_flight"] = command_accounting(
                scenario,
                drive,
                ctrl_record,
                stream["sent"],
                stream["received"] - stream["duplicated"] + stream["corrupted"],
            )
            # Injected delay: commands still on their way (held by the fault injector) at the end.
            held = drive.get("faults", {}).get("command", {}).get("injected", {}).get("delayed_at_end", 0)
            held = min(held, stream["lost"])
            stream["lost"] -= held
            stream["in_flight"] += held
        else:
            # Receiver-detected losses (alive-counter and Sync gaps); the rest was on its way. A
            # duplicate was received but never sent as such.
            arrived = stream["received"] - stream["duplicated"]
            stream["in_flight"] = stream["sent"] - arrived - stream["corrupted"] - stream["lost"]
        streams[name] = stream
    timing = drive.get("timing", {})
    processes = {name: dict(info) if isinstance(info, dict) else info for name, info in processes.items()}
    for name, report in (("drive_emulator", drive), ("controller", ctrl)):
        processes.setdefault(name, {})
        processes[name]["reason"] = report.get("reason", "no report written")
    summary: dict[str, Any] = {
        "format": SUMMARY_FORMAT,
        "scenario": scenario.name,
        "scenario_file": scenario.source,
        "transport": scenario.transport.kind,
        "channel": scenario.transport.channel,
        "mode": scenario.timing.mode,
        "step_s": scenario.timing.step_s,
        "duration_s": scenario.timing.duration_s,
        "cycles_planned": scenario.timing.n_steps,
        "cycles_completed": drive.get("cycles", 0),
        "controller": scenario.controller.approximator,
        "tracking": tracking,
        "frames": streams,
        "latency_us": drive.get("latency_us", percentiles([])),
        "release_to_command_us": drive.get("release_to_command_us", percentiles([])),
        "feedback_age_us": ctrl.get("feedback_age_us", percentiles([])),
        "deadline_misses": timing.get("deadline_misses", 0),
        "timing": timing,
        "controller_timing": ctrl.get("timing", {}),
        # Where each host's cycle goes (bridge.cycle.stats.CycleBudget; docs/performance.md).
        "cycle_budget": {"drive": drive.get("cycle_budget"), "controller": ctrl.get("cycle_budget")},
        "real_time_factor": timing.get("real_time_factor"),
        "bus_load_percent": None,
        "bus_load": None,
        "drive_problems": drive.get("drive_problems", []),
        # What was injected on purpose ([faults]), per stream and kind, beside frames.* (what was detected).
        "faults": drive.get("faults"),
        # The longest run of consecutive cycles for which no command of some joint arrived.
        "commands_missing_longest_cycles": max(
            (b - a + 1 for ranges in (drive.get("missing_command_cycles") or {}).values() for a, b in ranges),
            default=0,
        ),
        "drive_health": drive.get("drive_health", {}),
        "watchdog_trips": drive.get("watchdog_trips", 0),
        # Drives that tripped on a measured value beyond what their frame carries (or their limit
        # allows): how many, and each with its reason and its profile's report on the wire.
        "over_range_trips": len(drive.get("over_range_faults") or []),
        "over_range_faults": drive.get("over_range_faults") or [],
        "watchdog_trip_times_s": drive.get("watchdog_trip_times_s", []),
        "watchdog_trip_after_event_ms": trip_after_first_event_ms(
            scenario, drive.get("watchdog_trip_times_s", [])
        ),
        "commands_rejected": drive.get("commands_rejected", 0),
        "stale_feedback_cycles": ctrl.get("stale_feedback_cycles", 0),
        "clipped_commands": ctrl.get("clipped_commands", 0),
        "drive_final_state": drive.get("final_state"),
        "processes": processes,
        "wall_s": wall_s,
        # The plant check the run started with (bridge.cycle.plant_check): roles, conversions, warnings.
        "plant_check": (
            read_json(out_dir / "plant_check.json") if (out_dir / "plant_check.json").is_file() else None
        ),
    }
    try:
        load = bus_load_summary(scenario)
        summary["bus_load_percent"] = load["percent"]
        summary["bus_load"] = load
    except ValueError as exc:  # a layout/bitrate combination the bus cannot carry at all
        summary["bus_load"] = {"error": str(exc)}
    summary["files"] = run_files(scenario, out_dir, not_written, processes)
    write_json(out_dir / "summary.json", summary)
    return summary


#: The plots of a run folder (bridge.results.plots), by file name.
PLOT_FILES = ("tracking.png", "torque.png")


#: Which host writes which file of the run folder (the rest are the merge's).
_WRITER = {
    "drive.json": "drive_emulator",
    "plant.csv": "drive_emulator",
    "bus.log": "drive_emulator",
    "bus.blf": "drive_emulator",
    "controller.json": "controller",
    "controller.csv": "controller",
    "controller_bus.log": "controller",
}


def _why_missing(name: str, processes: dict[str, Any]) -> str:
    host = _WRITER.get(name)
    info = processes.get(host) if host else None
    if not isinstance(info, dict):
        return "not written"
    label, code = host.replace("_", " "), info.get("exit_code")  # type: ignore[union-attr]
    if isinstance(code, int) and code < 0:
        return f"the {label} was killed by signal {-code} before writing it"
    return f"the {label} did not write it (exit {code})"


def run_files(
    scenario: Scenario, out_dir: Path, not_written: dict[str, str], processes: dict[str, Any]
) -> dict[str, Any]:
    """Each file a run of ``scenario`` should leave: its size in bytes, or why it is not there."""
    expected = ["drive.json", "controller.json", "plant.csv", "controller.csv", "timeseries.csv"]
    if scenario.outputs.bus_log and scenario.transport.kind != "inprocess":
        expected += ["bus.log", "bus.blf", "controller_bus.log"]
    if scenario.outputs.plots:
        expected += list(PLOT_FILES)
    files: dict[str, Any] = {}
    for name in expected:
        path = out_dir / name
        if path.is_file():
            files[name] = {"written": True, "bytes": path.stat().st_size}
        else:
            files[name] = {"written": False, "why": not_written.get(name) or _why_missing(name, processes)}
    return files


def write_timeseries(path: Path, drive_record: ColumnRecorder, ctrl_record: ColumnRecorder) -> Path:
    """Every drive row with the controller's columns of the same k (NaN where it has none)."""
    position = {int(k): i for i, k in enumerate(ctrl_record.column("k"))}
    extra = [c for c in ctrl_record.columns if c not in ("k", "t", "wall_s")]
    columns = [*drive_record.columns, *(f"ctrl_{c}" if c in drive_record.columns else c for c in extra)]
    merged = ColumnRecorder(columns, capacity=max(1, drive_record.rows))
    ctrl_data = ctrl_record.data
    extra_index = [ctrl_record.columns.index(c) for c in extra]
    nan_row = [float("nan")] * len(extra)
    for i, k in enumerate(drive_record.column("k")):
        j = position.get(int(k))
        tail = nan_row if j is None else ctrl_data[j, extra_index].tolist()
        merged.append([*drive_record.data[i].tolist(), *tail])
    return merged.write_csv(path)


def write_plots(
    scenario: Scenario, out_dir: Path, drive_record: ColumnRecorder, ctrl_record: ColumnRecorder
) -> list[Path]:
    """tracking.png (q against q_d on the cycles both hosts recorded) and torque.png (applied)."""
    i_drive, i_ctrl = join_on_cycle(drive_record, ctrl_record)
    title = (
        f"{scenario.name}: {scenario.controller.approximator}, {scenario.transport.kind}, "
        f"{scenario.timing.mode}"
    )
    return [
        plot_tracking(
            out_dir / "tracking.png",
            drive_record.column("t")[i_drive],
            drive_record.columns_matching("q")[i_drive],
            ctrl_record.columns_matching("q_d")[i_ctrl],
            title,
        ),
        plot_torque(
            out_dir / "torque.png",
            drive_record.column("t"),
            drive_record.columns_matching("tau_applied"),
            scenario.drive.torque_limit_nm,
            title + " (applied torque)",
        ),
    ]
