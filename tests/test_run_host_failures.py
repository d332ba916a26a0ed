"""A host that fails mid-run is the run's verdict, named with how it failed (issue 21, defects 1 and 5).

Defect 1: a drive killed by SIGKILL was reported as "controller exited with 143 (terminated)", exit
143 — the host fjr run itself had stopped afterwards. Here every host × {SIGKILL, a crash (os.abort),
a clean non-zero exit} × {lockstep, realtime} runs as real processes over Zenoh on 127.0.0.1, and
the last line, summary.json's verdict and the exit code must name the host that failed first.

The failure is made inside the real host process at a chosen cycle, by a ``sitecustomize`` module
put on the children's PYTHONPATH for the test only (no test hook in the product): it wraps the
plant's step (drive) or the controller's step (controller) so that call N kills the process, aborts
it, or raises the error the product turns into its own clean exit (PlantStepError: exit 4;
FloatingPointError in the controller: exit 5).

Defect 5: a second SIGINT (or SIGINT then SIGTERM) lost summary.json and left a host running after
fjr run had exited. Tested at start-up, mid-run and during the merge.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from bridge_util import FJR, children_running

from bridge import run
from bridge.hosts.report import EXIT_CONTROLLER, EXIT_INTERNAL, EXIT_INTERRUPTED, EXIT_PLANT, EXIT_TERMINATED
from bridge.scenario import SCENARIO_DIR, load_scenario

#: The cycle at which the injected failure happens (0.3 s of simulated time).
FAIL_AT_CALL = 300

SITECUSTOMIZE = textwrap.dedent(
    """
    import os, signal, sys

    _spec = os.environ.get("FJR_TEST_FAIL", "")
    _role, _, _kind = _spec.partition(":")
    _module = {"drive": "bridge.hosts.drive_process", "controller": "bridge.hosts.controller_process"}
    if _role and _module.get(_role) in sys.orig_argv:
        _calls = [0]

        def _fail():
            if _kind == "kill":
                os.kill(os.getpid(), signal.SIGKILL)
            elif _kind == "abort":
                os.abort()  # what a segfault in an extension looks like from outside: a signal death
            elif _role == "drive":
                from bridge.cycle.plant import PlantStepError
                raise PlantStepError("injected plant failure")
            else:
                raise FloatingPointError("injected controller failure")

        def _wrap(cls, name):
            original = getattr(cls, name)

            def wrapper(self, *args, **kwargs):
                _calls[0] += 1
                if _calls[0] == FAIL_AT_CALL:
                    _fail()
                return original(self, *args, **kwargs)

            setattr(cls, name, wrapper)

        if _role == "drive":
            from bridge.cycle.plant import FmuPlant
            _wrap(FmuPlant, "step")
        else:
            from controller.core import Controller
            _wrap(Controller, "step_values")
    """
).replace("FAIL_AT_CALL", str(FAIL_AT_CALL))

HOST_LABEL = {"drive": "drive emulator", "controller": "controller"}
OTHER = {"drive": "controller", "controller": "drive emulator"}


def _run_with_failure(
    tmp_path: Path, role: str, kind: str, mode: str
) -> tuple[subprocess.CompletedProcess, dict]:
    inject = tmp_path / "inject"
    inject.mkdir()
    (inject / "sitecustomize.py").write_text(SITECUSTOMIZE)
    env = {**os.environ, "FJR_TEST_FAIL": f"{role}:{kind}", "PYTHONFAULTHANDLER": ""}
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(inject), env.get("PYTHONPATH", "")]))
    out = tmp_path / "run"
    scenario = tmp_path / "failing.toml"
    _write_toml(scenario, mode)
    result = subprocess.run(
        [*FJR, "run", str(scenario), "--out", str(out), "--no-progress"],
        capture_output=True,
        text=True,
        timeout=180,
        env=env,
        check=False,
    )
    return result, json.loads((out / "summary.json").read_text())


def _write_toml(path: Path, mode: str) -> None:
    """The paper scenario, long enough that only the failure ends it; a lost controller noticed fast."""
    text = (SCENARIO_DIR / "paper.toml").read_text()
    text = text.replace('mode = "lockstep"', f'mode = "{mode}"')
    text = text.replace("duration_s = 20.0", "duration_s = 8.0")
    text = text.replace("[timing]\n", "[timing]\nlockstep_timeout_ms = 20.0\n")
    path.write_text(text + "\n[outputs]\nplots = false\n")
    scenario = load_scenario(path)  # the edits above took
    assert (scenario.timing.mode, scenario.timing.duration_s) == (mode, 8.0)
    assert scenario.timing.lockstep_timeout_ms == 20.0 and not scenario.outputs.plots


EXPECTED = {
    "kill": (EXIT_INTERNAL, "was killed by signal 9 (SIGKILL)"),
    "abort": (EXIT_INTERNAL, "was killed by signal 6 (SIGABRT)"),
    "drive:exit": (EXIT_PLANT, "exited with 4 (plant error): "),
    "controller:exit": (EXIT_CONTROLLER, "exited with 5 (controller error): "),
}


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
@pytest.mark.parametrize("kind", ["kill", "abort", "exit"])
@pytest.mark.parametrize("role", ["drive", "controller"])
def test_the_host_that_failed_is_the_verdict(tmp_path: Path, role: str, kind: str, mode: str) -> None:
    result, summary = _run_with_failure(tmp_path, role, kind, mode)
    code, words = EXPECTED.get(kind) or EXPECTED[f"{role}:{kind}"]
    last = result.stderr.strip().splitlines()[-1]
    assert result.returncode == code, result.stderr
    assert last.startswith(f"fjr run: {HOST_LABEL[role]} {words}"), last
    assert last.endswith(f"(exit {code})")
    assert "143" not in last and "terminated" not in last, last  # never the host fjr run stopped
    verdict = summary["verdict"]
    assert verdict["exit_code"] == code
    assert verdict["message"].startswith(f"{HOST_LABEL[role]} {words}")
    processes = summary["processes"]
    name = "drive_emulator" if role == "drive" else "controller"
    assert processes["failure_order"][0] == name
    assert not processes[name].get("stopped_by_run")
    if kind == "exit":
        assert "injected" in processes[name]["reason"]
    else:
        assert processes[name]["exit_code"] == (-9 if kind == "kill" else -6)
        assert summary["files"][f"{name.split('_')[0]}.json"]["written"] is False
    if kind == "exit":
        # A clean failure flushes the host's records: the run is there up to the failure.
        rows = (tmp_path / "run" / "timeseries.csv").read_text().count("\n") - 1
        assert rows >= FAIL_AT_CALL - 5, rows
    for file, info in summary["files"].items():  # a killed host's records end at its last chunk
        assert info["written"] or info["why"], file
    assert not children_running(str(tmp_path)), "a host was left running"


# -- Defect 5: a second stop request --------------------------------------------------------------


def _interrupt(tmp_path: Path, after_s: float, second: signal.Signals) -> tuple[int, dict, float, str]:
    """``fjr run … --mode realtime --duration 3600`` in its own session; SIGINT to the session (what
    a terminal's Ctrl-C does: fjr run and its hosts all get it) after ``after_s``, then ``second``
    50 ms later (a second Ctrl-C, or a wrapper's follow-up). Returns the exit code, summary.json,
    the time fjr run took to end, stderr. (No ``timeout`` wrapper: its own exit code would race with
    the second signal, and it is fjr run's that is under test.)"""
    out = tmp_path / "run"
    process = subprocess.Popen(
        [*FJR, "run", str(SCENARIO_DIR / "paper.toml"), "--mode", "realtime",
         "--duration", "3600", "--out", str(out), "--no-progress"],
        start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    if after_s:
        time.sleep(after_s)
    else:  # start-up: the moment both host processes exist (still importing, not yet connected)
        deadline = time.monotonic() + 60
        while len(children_running(str(out))) < 2 and time.monotonic() < deadline:
            time.sleep(0.005)
    os.killpg(process.pid, signal.SIGINT)
    time.sleep(0.05)
    os.killpg(process.pid, second)
    started = time.monotonic()
    _stdout, stderr = process.communicate(timeout=120)
    took = time.monotonic() - started
    # Once fjr run has exited, no host of it may still be running (or write a file afterwards).
    assert not children_running(str(out)), "a host outlived fjr run"
    return process.returncode, json.loads((out / "summary.json").read_text()), took, stderr


@pytest.mark.slow
@pytest.mark.parametrize(
    ("after_s", "second"),
    [
        (0.0, signal.SIGINT),  # start-up: the hosts are still importing / connecting
        (0.0, signal.SIGTERM),
        (6.0, signal.SIGINT),  # mid-run
        (6.0, signal.SIGTERM),
    ],
)
def test_a_second_stop_request_still_ends_with_a_summary_and_no_host(
    tmp_path: Path, after_s: float, second: signal.Signals
) -> None:
    code, summary, took, stderr = _interrupt(tmp_path, after_s, second)
    assert code == EXIT_INTERRUPTED, stderr  # the first request's code: SIGINT
    assert took < 15, took
    assert summary["verdict"]["exit_code"] == EXIT_INTERRUPTED
    assert summary["interruption"]["signals"][0] == "SIGINT"
    assert summary["processes"]["interrupted"] == "SIGINT"
    files = summary["files"]
    assert set(files) >= {"drive.json", "controller.json", "timeseries.csv", "tracking.png"}
    for name, info in files.items():
        assert info["written"] or info["why"], name
    if after_s > 1:  # mid-run: the hosts had time to flush their records
        # (At start-up the run may be over before the second signal comes: then fjr run, already
        # exiting, ignores it; its exit code stays the interruption's, as asserted above.)
        assert summary["interruption"]["signals"][1] == second.name
        assert files["drive.json"]["written"] and files["controller.json"]["written"]
        assert files["timeseries.csv"]["written"]
        assert summary["cycles_completed"] > 1000
    last = stderr.strip().splitlines()[-1]
    assert last.startswith("fjr run: ") and last.endswith(f"(exit {EXIT_INTERRUPTED})"), last


@pytest.mark.parametrize("second", [signal.SIGINT, signal.SIGTERM])
def test_a_stop_request_during_the_merge_is_not_lost(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, second: signal.Signals
) -> None:
    """In this process (pytest's main thread, the handlers fjr run installs): two signals arrive as
    the merge begins; the merge still writes summary.json, and the exit code is the interruption's."""
    merge = run.merge_results

    def interrupted_merge(*args: object, **kwargs: object) -> dict:
        os.kill(os.getpid(), signal.SIGINT)
        os.kill(os.getpid(), second)
        return merge(*args, **kwargs)

    monkeypatch.setattr(run, "merge_results", interrupted_merge)
    scenario = load_scenario(SCENARIO_DIR / "paper.toml").with_overrides(
        **{"transport.kind": "inprocess", "timing.duration_s": 0.5}
    )
    outcome = run.run_scenario(scenario, tmp_path, show_progress=False)
    assert outcome.exit_code == EXIT_INTERRUPTED, outcome.message
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["verdict"] == {"exit_code": EXIT_INTERRUPTED, "message": outcome.message}
    assert summary["interruption"] == {"signals": ["SIGINT", second.name], "hurried": True}
    assert "during the merge" in outcome.message
    # The hosts had completed: their records are whole; the plots were what the hurry skipped.
    assert summary["cycles_completed"] == 500
    assert summary["files"]["timeseries.csv"]["written"]
    assert summary["files"]["tracking.png"] == {
        "written": False,
        "why": "skipped: a second stop request (SIGINT/SIGTERM) hurried the end",
    }


def test_sigterm_alone_keeps_its_own_code(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    merge = run.merge_results

    def terminated_merge(*args: object, **kwargs: object) -> dict:
        os.kill(os.getpid(), signal.SIGTERM)
        return merge(*args, **kwargs)

    monkeypatch.setattr(run, "merge_results", terminated_merge)
    scenario = load_scenario(SCENARIO_DIR / "paper.toml").with_overrides(
        **{"transport.kind": "inprocess", "timing.duration_s": 0.2}
    )
    outcome = run.run_scenario(scenario, tmp_path, show_progress=False)
    assert outcome.exit_code == EXIT_TERMINATED
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["files"]["tracking.png"]["written"]  # one request: nothing hurried


if __name__ == "__main__":  # pragma: no cover
    sys.exit(pytest.main([__file__, "-v"]))
