"""A run's verdict for CI: the scenario's ``[expect]`` bounds checked against its summary.json.

Each key of ``[expect]`` is named after the summary figure it bounds (the table :data:`CHECKS`, the
one place that says which figure, and whether the bound is a maximum, a minimum or an exact
value); per-joint figures must hold for every joint. The result is one line per expectation
(value, bound, pass or fail), ``summary.json`` → ``expectations``, and JUnit XML for CI systems
(:func:`junit_xml`: one test case per expectation). Pure: dicts in, dicts and text out.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any
from xml.etree import ElementTree

MAX, MIN, EQUAL = "<=", ">=", "=="


def _tracking(name: str) -> Callable[[Mapping[str, Any]], Any]:
    return lambda summary: (summary.get("tracking") or {}).get(name)


def _frames(field: str) -> Callable[[Mapping[str, Any]], Any]:
    return lambda summary: sum(stream.get(field, 0) for stream in (summary.get("frames") or {}).values())


def _stream(stream: str, field: str) -> Callable[[Mapping[str, Any]], Any]:
    return lambda summary: ((summary.get("frames") or {}).get(stream) or {}).get(field)


@dataclass(frozen=True)
class Check:
    """One supported ``[expect]`` key: the summary figure it reads and how the bound applies."""

    key: str
    relation: str  # MAX, MIN or EQUAL
    figure: str  # where in summary.json (for the docs and the failure message)
    read: Callable[[Mapping[str, Any]], Any]


CHECKS: tuple[Check, ...] = (
    Check(
        "max_error_after_5s_rad", MAX, "tracking.max_error_after_5s_rad", _tracking("max_error_after_5s_rad")
    ),
    Check("rms_error_rad", MAX, "tracking.rms_error_rad", _tracking("rms_error_rad")),
    Check("max_error_0_5s_rad", MAX, "tracking.max_error_0_5s_rad", _tracking("max_error_0_5s_rad")),
    Check(
        "max_abs_torque_after_1s_nm",
        MAX,
        "tracking.max_abs_torque_after_1s_nm",
        _tracking("max_abs_torque_after_1s_nm"),
    ),
    Check("saturated_fraction_max", MAX, "tracking.saturated_fraction", _tracking("saturated_fraction")),
    Check("frames_lost_max", MAX, "frames.*.lost (all streams)", _frames("lost")),
    Check("frames_corrupted_max", MAX, "frames.*.corrupted (all streams)", _frames("corrupted")),
    Check("commands_lost_max", MAX, "frames.command.lost", _stream("command", "lost")),
    Check("feedback_lost_max", MAX, "frames.feedback.lost", _stream("feedback", "lost")),
    Check("late_commands_max", MAX, "frames.command.late", _stream("command", "late")),
    Check(
        "consecutive_commands_missing_max",
        MAX,
        "commands_missing_longest_cycles",
        lambda summary: summary.get("commands_missing_longest_cycles"),
    ),
    Check("deadline_misses_max", MAX, "deadline_misses", lambda summary: summary.get("deadline_misses")),
    Check(
        "latency_p99_us_max",
        MAX,
        "latency_us.p99",
        lambda summary: (summary.get("latency_us") or {}).get("p99"),
    ),
    Check("watchdog_trips_max", MAX, "watchdog_trips", lambda summary: summary.get("watchdog_trips")),
    Check("watchdog_trips_min", MIN, "watchdog_trips", lambda summary: summary.get("watchdog_trips")),
    Check(
        "watchdog_trip_after_event_ms_max",
        MAX,
        "watchdog_trip_after_event_ms",
        lambda summary: summary.get("watchdog_trip_after_event_ms"),
    ),
    Check("real_time_factor_min", MIN, "real_time_factor", lambda summary: summary.get("real_time_factor")),
    Check(
        "exit_code",
        EQUAL,
        "the run's exit code before expectations",
        lambda summary: summary.get("run_exit_code"),
    ),
)
CHECK_BY_KEY: dict[str, Check] = {check.key: check for check in CHECKS}


@dataclass(frozen=True)
class Outcome:
    name: str
    value: Any
    bound: float
    relation: str
    passed: bool

    def line(self) -> str:
        verdict = "pass" if self.passed else "FAIL"
        return f"expect {self.name}: {_show(self.value)} {self.relation} {_show(self.bound)}  {verdict}"

    def as_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "value": self.value,
            "bound": self.bound,
            "relation": self.relation,
            "passed": self.passed,
        }


def _show(value: Any) -> str:
    if isinstance(value, list):
        return "[" + ", ".join(_show(v) for v in value) + "]"
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)


def _holds(value: Any, relation: str, bound: float) -> bool:
    values = value if isinstance(value, list) else [value]
    if not values:
        return False
    for item in values:
        if not isinstance(item, (int, float)) or isinstance(item, bool) or not math.isfinite(item):
            return False  # a figure the run did not produce (NaN: too short a run) never passes
        if relation == MAX and not item <= bound:
            return False
        if relation == MIN and not item >= bound:
            return False
        if relation == EQUAL and item != bound:
            return False
    return True


def evaluate(expect: Mapping[str, float], summary: Mapping[str, Any]) -> list[Outcome]:
    """Every expectation of ``expect`` against ``summary``, in the order given."""
    outcomes = []
    for key, bound in expect.items():
        check = CHECK_BY_KEY[key]  # the scenario schema admits only these keys
        value = check.read(summary)
        outcomes.append(Outcome(key, value, bound, check.relation, _holds(value, check.relation, bound)))
    return outcomes


def junit_xml(suite: str, outcomes: list[Outcome], wall_s: float = 0.0) -> bytes:
    """JUnit XML: one ``<testcase>`` per expectation, a ``<failure>`` for each that failed."""
    failures = sum(1 for outcome in outcomes if not outcome.passed)
    suites = ElementTree.Element(
        "testsuites", {"name": "fjr", "tests": str(len(outcomes)), "failures": str(failures)}
    )
    element = ElementTree.SubElement(
        suites,
        "testsuite",
        {
            "name": suite,
            "tests": str(len(outcomes)),
            "failures": str(failures),
            "errors": "0",
            "skipped": "0",
            "time": f"{wall_s:.3f}",
        },
    )
    for outcome in outcomes:
        case = ElementTree.SubElement(
            element, "testcase", {"classname": f"fjr.{suite}", "name": outcome.name, "time": "0"}
        )
        if not outcome.passed:
            failure = ElementTree.SubElement(
                case, "failure", {"message": outcome.line(), "type": "ExpectationFailed"}
            )
            figure = CHECK_BY_KEY[outcome.name].figure
            failure.text = (
                f"{figure} = {_show(outcome.value)}, expected {outcome.relation} {_show(outcome.bound)}"
            )
    return ElementTree.tostring(suites, encoding="utf-8", xml_declaration=True)


def expectations_markdown() -> str:
    """The supported ``[expect]`` keys as the Markdown table of docs/expectations.md."""
    meaning = {MAX: "at most", MIN: "at least", EQUAL: "exactly"}
    lines = ["| `[expect]` key | the run passes when | summary.json figure |", "|---|---|---|"]
    for check in CHECKS:
        lines.append(f"| `{check.key}` | {meaning[check.relation]} the bound | `{check.figure}` |")
    return "\n".join(lines) + "\n"
