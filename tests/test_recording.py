"""run.mcap: the recording of a run, read back with the ``mcap`` reader and judged by libraries nobody
here wrote (issue 25): python-can reads bus.log, cantools the DBC, canopen the EDS, jsonschema the
schemas, a WebSocket client written here (the Foxglove protocol, ``foxglove.sdk.v1``) the live view.

One lockstep run per profile (real frames on python-can's ``virtual`` bus, real spools), one realtime
run with a live client; every check reads what those runs wrote.
"""

from __future__ import annotations

import asyncio
import csv
import itertools
import json
import math
import os
import signal
import subprocess
import time
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

import can
import cantools
import jsonschema
import pytest
from bridge_util import FJR, paper
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from bridge import run
from bridge.protocol.dbc import dbc_path


def _messages(path: Path) -> list[tuple[str, Any, Any, Any]]:
    """(topic, schema, channel, message) in log-time order, CRCs checked."""
    with path.open("rb") as handle:
        reader = make_reader(handle, validate_crcs=True)
        return [(c.topic, s, c, m) for s, c, m in reader.iter_messages(log_time_order=True)]


@pytest.fixture(scope="module")
def fjr_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("fjr-run")
    outcome = run.run_scenario(paper(1.0, **{"transport.kind": "virtual"}), out, show_progress=False)
    assert outcome.exit_code == 0, outcome.message
    return out


def _frames_of(messages: list) -> list[dict[str, Any]]:
    frames = []
    for topic, _schema, _channel, message in messages:
        if topic.startswith("/can/"):
            frames.append({**json.loads(message.data), "log_time": message.log_time, "topic": topic})
    return frames


def test_every_frame_of_bus_log_is_in_the_recording_once_in_time_order(fjr_run: Path) -> None:
    frames = _frames_of(_messages(fjr_run / "run.mcap"))
    logged = list(can.LogReader(str(fjr_run / "bus.log")))
    assert len(logged) > 4000
    key = lambda f: (f["wall_s"], f["id"], tuple(f["data"]), f["direction"])  # noqa: E731
    expected = Counter(
        (m.timestamp, m.arbitration_id, tuple(m.data), "rx" if m.is_rx else "tx") for m in logged
    )
    assert Counter(key(f) for f in frames) == expected  # each once: same multiset
    # Time order: log time never goes back while the wall clock goes forward (and vice versa).
    pairs = [(f["log_time"], f["wall_s"]) for f in frames]
    assert all(a[0] <= b[0] and a[1] <= b[1] for a, b in itertools.pairwise(pairs))
    for f in frames:
        assert f["dlc"] == len(f["data"]) and f["remote"] is False
    assert {f["topic"] for f in frames} >= {"/can/sync", "/can/torque_command", "/can/feedback_compact"}


def test_decoded_channels_equal_cantools_decoding_of_the_same_bytes(fjr_run: Path) -> None:
    database = cantools.database.load_file(str(dbc_path()))
    messages = _messages(fjr_run / "run.mcap")
    raw: dict[tuple[int, int, str], list[bytes]] = defaultdict(list)
    for topic, _s, _c, message in messages:
        if topic.startswith("/can/"):
            frame = json.loads(message.data)
            raw[(message.log_time, frame["id"], frame["direction"])].append(bytes(frame["data"]))
    checked = 0
    for topic, _s, _c, message in messages:
        if not topic.startswith("/decoded/"):
            continue
        decoded = json.loads(message.data)
        data = raw[(message.log_time, decoded["id"], decoded["direction"])][0]
        expected = database.decode_message(decoded["id"], data, decode_choices=False)
        assert topic == f"/decoded/{database.get_message_by_frame_id(decoded['id']).name}"
        for name, value in expected.items():
            assert decoded[name] == pytest.approx(value, abs=0, rel=1e-12), (topic, name)
        checked += 1
    assert checked > 4000


def test_joints_equal_timeseries_csv(fjr_run: Path) -> None:
    with (fjr_run / "timeseries.csv").open(newline="") as handle:
        rows = list(csv.DictReader(handle))
    joints = [json.loads(m.data) for t, _s, _c, m in _messages(fjr_run / "run.mcap") if t == "/joints"]
    assert len(joints) == len(rows) == 1000
    for row, message in zip(rows, joints, strict=True):
        for column, text in row.items():
            value = float(text)
            if math.isnan(value):
                assert message[column] is None, column
            else:
                assert message[column] == value, column  # repr: bit for bit
        assert message["q"] == [message["q[1]"], message["q[2]"]]


def test_every_schema_is_valid_json_schema_and_its_messages_follow_it(fjr_run: Path) -> None:
    first: dict[str, tuple[Any, Any]] = {}
    for topic, schema, _c, message in _messages(fjr_run / "run.mcap"):
        first.setdefault(topic, (schema, message))
    assert "/events" in first and first["/events"][0].name == "foxglove.Log"
    for _topic, (schema, message) in first.items():
        if schema.encoding != "jsonschema":
            continue
        document = json.loads(schema.data)
        jsonschema.Draft202012Validator.check_schema(document)
        jsonschema.validate(json.loads(message.data), document)


def test_events_metadata_and_attachments(fjr_run: Path) -> None:
    with (fjr_run / "run.mcap").open("rb") as handle:
        reader = make_reader(handle, validate_crcs=True, decoder_factories=[DecoderFactory()])
        logs = [decoded for _s, channel, _m, decoded in reader.iter_decoded_messages(topics=["/events"])]
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
        attachments = {a.name: a.data for a in reader.iter_attachments()}
        statistics = reader.get_summary().statistics
    texts = [log.message for log in logs]
    assert "joint 1: drive ENABLED (cycle 0)" in texts
    assert texts[-1].startswith("verdict: exit 0")
    assert metadata["fjr-hil"]["profile"] == "fjr" and metadata["fjr-hil"]["mode"] == "lockstep"
    assert (
        json.loads(attachments["scenario.json"])["name"]
        == json.loads((fjr_run / "scenario.json").read_text())["name"]
    )
    assert set(attachments) == {"scenario.json", "plant_check.json", "summary.json"}
    # The statistics record counts what is in the file (the mcap package has no validator of its own).
    counted = Counter(c.id for _s, c, _m in make_reader((fjr_run / "run.mcap").open("rb")).iter_messages())
    assert dict(counted) == statistics.channel_message_counts
    summary = json.loads((fjr_run / "summary.json").read_text())
    assert summary["files"]["run.mcap"]["written"] is True
    assert not (fjr_run / "drive.mcap").exists(), "a complete part is removed once joined"


def test_fjr_export_equals_the_runs_own_recording_message_for_message(fjr_run: Path, tmp_path: Path) -> None:
    result = subprocess.run(
        [*FJR, "export", str(fjr_run), "--mcap", "--out", str(tmp_path / "exported.mcap")],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    own = sorted((t, m.log_time, m.data) for t, _s, _c, m in _messages(fjr_run / "run.mcap"))
    exported = sorted((t, m.log_time, m.data) for t, _s, _c, m in _messages(tmp_path / "exported.mcap"))
    assert len(own) > 10000
    assert own == exported


def test_fjr_export_of_a_folder_that_is_no_run_is_one_line_and_exit_2(tmp_path: Path) -> None:
    result = subprocess.run([*FJR, "export", str(tmp_path), "--mcap"], capture_output=True, text=True)
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == [
        f"fjr export: error: {tmp_path}: no scenario.json (not a run folder of fjr run)"
    ]


def test_cia402_frames_decode_as_canopen_reads_them(tmp_path: Path) -> None:
    import canopen

    from bridge.profiles.cia402.objects import eds_path

    outcome = run.run_scenario(
        paper(0.3, **{"transport.kind": "virtual", "drive.profile": "cia402"}), tmp_path, show_progress=False
    )
    assert outcome.exit_code == 0, outcome.message
    od = canopen.import_od(str(eds_path()))
    messages = _messages(tmp_path / "run.mcap")
    raw = {}
    for topic, _s, _c, message in messages:
        if topic.startswith("/can/"):
            frame = json.loads(message.data)
            raw[(message.log_time, frame["id"])] = bytes(frame["data"])
    tpdo2 = [json.loads(m.data) | {"t": m.log_time} for t, _s, _c, m in messages if t == "/decoded/TPDO2"]
    assert len(tpdo2) >= 2 * 290
    position = od[0x6064]
    for message in tpdo2:
        data = raw[(message["t"], message["id"])]
        counts = position.decode_raw(data[0:4])  # canopen's INTEGER32, as the cst mapping puts it first
        assert message["position_actual_value"] == pytest.approx(counts * 2 * math.pi / 65536, rel=1e-12)
    states = [json.loads(m.data)["state"] for t, _s, _c, m in messages if t == "/decoded/TPDO1"]
    assert "OPERATION ENABLED" in states


def test_a_live_client_gets_the_recorded_values_and_a_stalled_one_slows_nothing(tmp_path: Path) -> None:
    websockets = pytest.importorskip("websockets")
    out = tmp_path / "live"
    process = subprocess.Popen(
        [*FJR, "run", "paper", "--mode", "realtime", "--duration", "9", "--out", str(out), "--no-progress",
         "--live", "127.0.0.1:0"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
    )  # fmt: skip
    try:
        line = process.stdout.readline()
        assert "live view at ws://127.0.0.1:" in line, line + process.stderr.read()
        url = line.split(" at ")[1].split()[0]
        received = asyncio.run(
            _live_client(websockets, url, ["/joints", "/can/torque_command", "/decoded/FeedbackCompact_N1"])
        )
        _stdout, stderr = process.communicate(timeout=120)
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
    assert process.returncode == 0, stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["cycles_completed"] == summary["cycles_planned"] == 9000
    live = summary["live"]
    assert live["senders"] == 2 and live["sent"] + live["dropped"] > 50_000
    assert received["advertised"] >= {
        "/joints",
        "/can/torque_command",
        "/decoded/FeedbackCompact_N1",
        "/events",
    }
    recorded = {
        json.loads(m.data)["k"]: m.data for t, _s, _c, m in _messages(out / "run.mcap") if t == "/joints"
    }
    assert len(received["/joints"]) > 500
    for data in received["/joints"]:
        message = json.loads(data)
        assert data == recorded[message["k"]]  # the same bytes as the recording has
    recorded_all = defaultdict(set)
    for topic, _s, _c, m in _messages(out / "run.mcap"):
        recorded_all[topic].add(m.data)
    for topic in ("/can/torque_command", "/decoded/FeedbackCompact_N1"):
        assert len(received[topic]) > 500, topic
        assert set(received[topic]) <= recorded_all[topic], topic


async def _live_client(websockets: Any, url: str, topics: list[str]) -> dict[str, Any]:
    """The Foxglove WebSocket protocol as its spec says: subscribe by channel id, binary 0x01 frames
    carry subscription id, log time and the payload. Reads 2 s, stops reading for 5 s, reads again."""
    import struct

    got: dict[str, Any] = {topic: [] for topic in topics}
    got["advertised"] = set()
    by_subscription: dict[int, str] = {}
    async with websockets.connect(url, subprotocols=["foxglove.sdk.v1"], max_size=None) as socket:
        subscribed: set[str] = set()

        async def read_for(seconds: float) -> None:
            deadline = time.monotonic() + seconds
            while time.monotonic() < deadline:
                try:
                    frame = await asyncio.wait_for(
                        socket.recv(), timeout=max(0.01, deadline - time.monotonic())
                    )
                except (TimeoutError, websockets.ConnectionClosed):
                    return
                if isinstance(frame, str):
                    message = json.loads(frame)
                    if message.get("op") == "advertise":
                        wanted = []
                        for channel in message["channels"]:
                            got["advertised"].add(channel["topic"])
                            if channel["topic"] in topics and channel["topic"] not in subscribed:
                                subscribed.add(channel["topic"])
                                by_subscription[channel["id"]] = channel["topic"]
                                wanted.append({"id": channel["id"], "channelId": channel["id"]})
                        if wanted:
                            await socket.send(json.dumps({"op": "subscribe", "subscriptions": wanted}))
                elif frame[0] == 0x01:
                    subscription, _log_time = struct.unpack_from("<IQ", frame, 1)
                    got[by_subscription[subscription]].append(bytes(frame[13:]))

        await read_for(3.0)
        await asyncio.sleep(5.0)  # a viewer that stops reading
        await read_for(30.0)
    return got


def test_the_shipped_foxglove_layout_points_at_what_a_run_records(fjr_run: Path) -> None:
    layout = json.loads((Path(__file__).parents[1] / "docs" / "foxglove" / "fjr-layout.json").read_text())
    first: dict[str, dict[str, Any]] = {}
    for topic, _s, _c, message in _messages(fjr_run / "run.mcap"):
        if topic not in first and not topic.startswith("/events"):
            first[topic] = json.loads(message.data)
    paths = []
    for panel in layout["configById"].values():
        paths += [series["value"] for series in panel.get("paths", [])]
        paths += [panel[key] for key in ("topicPath", "topicToRender") if key in panel]
    assert len(paths) > 10
    for path in paths:
        topic, _, field = path.partition(".")
        assert topic in first or topic == "/events", path
        if field:
            name, _, index = field.partition("[")
            value = first[topic][name]
            if index:
                assert isinstance(value, list) and int(index.rstrip("]")) < len(value), path


def test_the_joined_text_is_what_json_dumps_gives_of_the_joined_row() -> None:
    # run.mcap's /joints is made from the parts' text (a dict and json.dumps cost 60 µs a cycle);
    # the judge here is the standard library's json, on rows with NaN, -0.0, tiny and huge values,
    # a column both records have (x: ctrl_x, as timeseries.csv names it) and cycles without a
    # controller row.
    import random

    from bridge.results.recording import _joined_text, _text_join_plan, _values

    plant = ["k", "t", "wall_s", "q[1]", "q[2]", "tau[1]", "tau[2]", "x"]
    controller = ["k", "t", "wall_s", "q_d[1]", "q_d[2]", "x", "u[1]", "u[2]"]
    plan = _text_join_plan(plant, controller)
    rng = random.Random(1)

    def text(columns: list[str], values: list[float]) -> bytes:
        return json.dumps(dict(zip(columns, [None if v != v else v for v in values], strict=True)),
                          separators=(",", ":")).encode()  # fmt: skip

    for trial in range(300):
        choices = (rng.gauss(0, 1e3), float("nan"), 1e-300, -0.0, 1.5e300)
        plant_row = [float(trial), trial * 1e-3, rng.random() * 1e5] + [
            rng.choice(choices) for _ in plant[3:]
        ]
        ctrl_row = [float(trial), trial * 1e-3, rng.random()] + [rng.choice(choices) for _ in controller[3:]]
        with_controller = trial % 3 != 0
        joined = json.loads(text(plant, plant_row))
        extra = json.loads(text(controller, ctrl_row)) if with_controller else {}
        for name in controller[3:]:
            joined["ctrl_x" if name == "x" else name] = extra.get(name)
        for prefix in ("q", "tau", "q_d", "u"):
            joined[prefix] = [joined[f"{prefix}[1]"], joined[f"{prefix}[2]"]]
        made = _joined_text(plan, _values(text(plant, plant_row)),
                            _values(text(controller, ctrl_row)) if with_controller else None)  # fmt: skip
        assert json.loads(made) == joined
        assert made == json.dumps(joined, separators=(",", ":")).encode()
