"""Runs with ``drive.profile = "odrive"`` and ``"cia402"``: the paper scenario end to end in ODrive
CANSimple and CANopen frames. Lockstep over Zenoh and python-can equals the in-process loop bit for
bit; the results are compared with the exact (unquantized) loop; the bus load is what the frames add
up to; what a profile cannot do yet is refused in one line.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from bridge_util import STATE_COLUMNS, paper, plant_columns

from bridge.cycle.loop import run_closed_loop
from bridge.protocol.busload import classic_frame_bits
from bridge.run import run_scenario
from bridge.scenario import ScenarioError

ODRIVE = {"drive.profile": "odrive"}


EDS_MAPPING = {"drive.cia402.pdo_mapping": "eds"}


@pytest.mark.parametrize(
    ("profile", "transport", "feedback_frames", "options"),
    [
        ("odrive", "zenoh", 4, {}),
        ("odrive", "virtual", 4, {}),
        ("cia402", "zenoh", 4.212, {}),
        ("cia402", "virtual", 4.212, {}),
        ("cia402", "virtual", 6, EDS_MAPPING),
    ],
)
@pytest.mark.slow
def test_lockstep_over_a_transport_equals_the_in_process_run_bit_for_bit(
    tmp_path: Path, profile: str, transport: str, feedback_frames: float, options: dict
) -> None:
    # Feedback frames per cycle: odrive a motor and a link node per joint; cia402 with its default
    # ('cst') mapping two TPDOs a drive every SYNC and the status TPDO every 10 ms, sooner on each
    # change of state: 4 + 49 in 500 cycles (the first, 3 in the walk, then cycles 13, 23 … 493);
    # with the EDS's mapping three TPDOs a drive every SYNC.
    chosen = {"drive.profile": profile, **options}
    one = run_scenario(
        paper(0.5, **chosen, **{"transport.kind": "inprocess"}), tmp_path / "one", show_progress=False
    )
    two = run_scenario(
        paper(0.5, **chosen, **{"transport.kind": transport}), tmp_path / "two", show_progress=False
    )
    assert one.exit_code == two.exit_code == 0, (one.message, two.message)
    a, b = plant_columns(tmp_path / "one" / "plant.csv"), plant_columns(tmp_path / "two" / "plant.csv")
    for name in (*STATE_COLUMNS, "tau_cmd[1]", "tau_cmd[2]"):
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    frames = two.summary["frames"]
    assert frames["command"]["sent"] == frames["command"]["received"] == 1000
    assert frames["feedback"]["sent"] == frames["feedback"]["received"] == round(500 * feedback_frames)
    assert two.summary["tracking"] == one.summary["tracking"]


@pytest.mark.slow
def test_odrive_run_is_closer_to_the_exact_loop_than_the_fixed_point_wire(tmp_path: Path) -> None:
    # Independent of the profile's code: the loop with no wire at all (quantize=False). CANSimple
    # carries float32 turns and N·m, far finer than the fjr protocol's fixed point (compact layout):
    # the odrive run must differ from the exact loop (the wire is there), by much less than fjr's.
    outcome = run_scenario(
        paper(2.0, **ODRIVE, **{"transport.kind": "inprocess"}), tmp_path, show_progress=False
    )
    assert outcome.exit_code == 0, outcome.message
    odrive = plant_columns(tmp_path / "plant.csv")
    exact = run_closed_loop(paper(2.0), quantize=False).drive_record
    fixed_point = run_closed_loop(paper(2.0), quantize=True).drive_record
    for name in ("q[1]", "q[2]", "qm[1]", "qm[2]", "tau_applied[1]", "tau_applied[2]"):
        off_odrive = np.max(np.abs(odrive[name] - exact.column(name)))
        off_fjr = np.max(np.abs(fixed_point.column(name) - exact.column(name)))
        assert 0 < off_odrive < off_fjr / 50, (name, off_odrive, off_fjr)  # measured: 1/110 .. 1/400


def test_cia402_bus_load_is_its_pdos_and_sync(tmp_path: Path) -> None:
    outcome = run_scenario(
        paper(0.1, **{"drive.profile": "cia402", "transport.kind": "inprocess"}),
        tmp_path,
        show_progress=False,
    )
    # The default ('cst') mapping, per cycle and drive: TPDO1 4 bytes every 10th SYNC, TPDO2 8,
    # TPDO3 8, RPDO1 4; one SYNC of 0 bytes. Frame lengths by hand from can-utils' worst case.
    bits = 2 * (95 / 10 + 135 + 135 + 95) + 55
    assert bits == 2 * (classic_frame_bits(4) / 10 + sum(classic_frame_bits(n) for n in (8, 8, 4))) + 55
    assert outcome.summary["bus_load_percent"] == pytest.approx(100.0 * bits / 1e6 * 1000, rel=1e-12)
    assert outcome.summary["bus_load_percent"] == pytest.approx(80.4)
    nominal = 2 * (79 / 10 + 111 + 111 + 79) + 47  # 47 + 8n bits a frame without stuffing
    assert outcome.summary["bus_load"]["percent_without_stuffing"] == pytest.approx(nominal / 10)
    # The EDS's mapping: TPDO1 7 bytes, TPDO2 6, TPDO3 8 every SYNC.
    eds = run_scenario(
        paper(0.1, **{"drive.profile": "cia402", "transport.kind": "inprocess"}, **EDS_MAPPING),
        tmp_path / "eds",
        show_progress=False,
    )
    bits = 2 * (125 + 115 + 135 + 95) + 55
    assert eds.summary["bus_load_percent"] == pytest.approx(100.0 * bits / 1e6 * 1000, rel=1e-12)


@pytest.mark.slow
def test_odrive_bus_load_is_the_frames_of_a_cycle(tmp_path: Path) -> None:
    outcome = run_scenario(
        paper(0.2, **ODRIVE, **{"transport.kind": "inprocess"}), tmp_path, show_progress=False
    )
    # Per cycle at 1 kHz: 4 encoder estimates + 2 torques + 2/100 heartbeats, 8 bytes each, classic CAN.
    bits = classic_frame_bits(8)
    assert bits == 135  # 47 + 64 + 24 worst-case stuff bits
    expected = 100.0 * (6 + 0.02) * bits / 1e6 * 1000
    assert outcome.summary["bus_load_percent"] == pytest.approx(expected, rel=1e-12)
    assert outcome.summary["bus_load"]["profile"] == "odrive"


@pytest.mark.slow
def test_cia402_walks_the_state_machine_then_torques_and_tracks_like_fjr(tmp_path: Path) -> None:
    outcome = run_scenario(
        paper(1.0, **{"drive.profile": "cia402", "transport.kind": "inprocess"}),
        tmp_path,
        show_progress=False,
    )
    assert outcome.exit_code == 0, outcome.message
    plant = plant_columns(tmp_path / "plant.csv")
    # The master's walk: SWITCH ON DISABLED -> READY -> SWITCHED ON -> OPERATION ENABLED by the
    # RPDOs of cycles 0, 1, 2, each acted on at the next SYNC; torque from the step at SYNC 3 on.
    # Each step on a statusword read: the default mapping's TPDO1 goes out on a change of state.
    assert plant["drive_state[1]"][:4].tolist() == [0.0, 0.0, 1.0, 1.0]
    assert plant["tau_applied[1]"][:2].tolist() == [0.0, 0.0] and plant["tau_applied[1]"][2] != 0.0
    exact = run_closed_loop(paper(1.0), quantize=False).drive_record
    # The torque travels in per mille of the limit (0.05 N·m steps for 50 N·m): within that of
    # the exact loop's, once both run (a step of the plant later).
    assert np.max(np.abs(plant["q[1]"] - exact.column("q[1]"))) < 0.01


def test_undetectable_faults_and_clashing_link_nodes_are_refused_with_odrive() -> None:
    with pytest.raises(ScenarioError, match=r"'status' cannot be injected with drive\.profile 'odrive'"):
        paper(0.1, **ODRIVE, faults={"seed": 1, "rule": [{"stream": "status", "loss": 1.0}]})
    with pytest.raises(ScenarioError, match="link_encoder_node_ids"):
        paper(0.1, **ODRIVE, **{"drive.link_encoder_node_ids": [2, 3]})
