"""The hosts started by hand, as the README's route to real drives says (issue 8, defects 2 and 7).

* ``fjr drive S`` and ``fjr controller S`` in two terminals on the default Zenoh meet without any
  endpoint in the scenario or on the command line (the drive says where it listens).
* The controller starts from the scenario alone: ``plant.fmu`` names a file that does not exist,
  no C compiler is on PATH and the FMU cache is empty, against drives emulated by another process;
  its folder alone then replays (``fjr replay``, issue 26), still without FMU or compiler.
Both lockstep runs must equal the in-process loop bit for bit.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from bridge_util import assert_equals_in_process, paper

from bridge.hosts.wiring import DEFAULT_ZENOH_ENDPOINT
from bridge.scenario import SCENARIO_DIR
from bridge.transport import free_tcp_port

FJR = [sys.executable, "-m", "bridge.cli"]
DURATION_S = "0.5"


def _port_free(port: int) -> bool:
    with socket.socket() as probe:
        try:
            probe.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def _run_pair(drive_cmd: list[str], controller_cmd: list[str], controller_env: dict[str, str] | None = None):
    # The controller first, as a user might: it must wait for the drives, not fail.
    controller = subprocess.Popen(
        controller_cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=controller_env
    )
    drive = subprocess.Popen(drive_cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        drive_out = drive.communicate(timeout=180)
        controller_out = controller.communicate(timeout=60)
    finally:
        for process in (drive, controller):
            if process.poll() is None:
                process.kill()
    return (drive.returncode, *drive_out), (controller.returncode, *controller_out)


@pytest.mark.slow
def test_drive_and_controller_started_by_hand_meet_on_the_default(tmp_path: Path) -> None:
    port = int(DEFAULT_ZENOH_ENDPOINT.rsplit(":", 1)[1])
    if not _port_free(port):
        pytest.skip(f"port {port} of the default endpoint is taken on this machine")
    scenario = str(SCENARIO_DIR / "paper.toml")
    drive, controller = _run_pair(
        [*FJR, "drive", scenario, "--out", str(tmp_path / "drive"), "--duration", DURATION_S],
        [*FJR, "controller", scenario, "--out", str(tmp_path / "controller"), "--duration", DURATION_S],
    )
    assert drive[0] == 0, drive[2]
    assert controller[0] == 0, controller[2]
    assert f"listening on {DEFAULT_ZENOH_ENDPOINT}" in drive[2]
    assert f"connecting to {DEFAULT_ZENOH_ENDPOINT}" in controller[2]
    assert_equals_in_process(tmp_path / "drive", paper(float(DURATION_S)))


@pytest.mark.slow
def test_controller_needs_neither_the_fmu_nor_a_compiler(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    controller_scenario = tmp_path / "controller.toml"
    text = (
        (SCENARIO_DIR / "paper.toml").read_text().replace('fmu = "builtin"', 'fmu = "/nonexistent/plant.fmu"')
    )
    assert "/nonexistent/plant.fmu" in text
    controller_scenario.write_text(text)
    empty = tmp_path / "empty"
    empty.mkdir()
    # No cc on PATH, no $CC, an empty FMU cache: any attempt to read or build an FMU fails.
    env = {k: v for k, v in os.environ.items() if k not in ("CC", "FJR_HIL_BUILD_DIR")}
    env.update(PATH=str(empty), XDG_CACHE_HOME=str(empty), HOME=str(empty))
    drive, controller = _run_pair(
        [
            *FJR,
            "drive",
            str(SCENARIO_DIR / "paper.toml"),
            "--out",
            str(tmp_path / "drive"),
            "--duration",
            DURATION_S,
            "--listen",
            endpoint,
        ],
        [
            *FJR,
            "controller",
            str(controller_scenario),
            "--out",
            str(tmp_path / "controller"),
            "--duration",
            DURATION_S,
            "--connect",
            endpoint,
        ],
        controller_env=env,
    )
    assert controller[0] == 0, controller[2]
    assert drive[0] == 0, drive[2]
    report = json.loads((tmp_path / "controller" / "controller.json").read_text())
    assert report["exit_code"] == 0 and report["cycles"] == 500
    assert not list(empty.iterdir()), "the controller wrote into the FMU cache"
    assert_equals_in_process(tmp_path / "drive", paper(float(DURATION_S)))
    # The real-drives path replayed from the controller's folder alone (moved away from the
    # drive's), again with no FMU and no compiler: its scenario.json and controller_bus.log suffice.
    alone = tmp_path / "elsewhere" / "controller"
    shutil.move(tmp_path / "controller", alone)
    shutil.rmtree(tmp_path / "drive")
    replay = subprocess.run(
        [*FJR, "replay", str(alone)], capture_output=True, text=True, timeout=120, env=env, check=False
    )
    assert replay.returncode == 0, replay.stderr
    replayed = json.loads((alone / "replay" / "replay.json").read_text())
    assert replayed["cycles"] == 500 and replayed["commands_compared"] == replayed["commands_equal"] == 1000
    assert json.loads((alone / "scenario.json").read_text())["plant"]["fmu"] == "/nonexistent/plant.fmu"


@pytest.mark.parametrize(
    ("role", "option", "words"),
    [
        (
            "controller",
            "--connect",
            "start-up: no drive reachable within 1 s (Zenoh peer session fjr/controller connecting to",
        ),
        (
            "drive",
            "--listen",
            "start-up: no controller reachable within 1 s (Zenoh peer session fjr/drive listening on",
        ),
    ],
)
def test_a_host_alone_says_nobody_was_reachable_and_where_it_looked(
    tmp_path: Path, role: str, option: str, words: str
) -> None:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    scenario = tmp_path / "alone.toml"
    scenario.write_text(
        (SCENARIO_DIR / "paper.toml").read_text().replace("[timing]\n", "[timing]\nstartup_timeout_s = 1.0\n")
    )
    result = subprocess.run(
        [*FJR, role, str(scenario), "--out", str(tmp_path / role), option, endpoint],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert result.returncode == 3, result.stderr
    last = result.stderr.strip().splitlines()[-1]
    assert words in last and endpoint in last and last.endswith("(exit 3)"), last
    report = json.loads((tmp_path / role / f"{role}.json").read_text())
    assert report["exit_code"] == 3 and report["reason"].startswith("start-up: ")
