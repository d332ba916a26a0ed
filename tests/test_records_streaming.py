"""Records go to disk while the run runs, in bounded memory, and survive a kill -9 (issue 9).

The end-to-end case kills every process of a real ``fjr run`` with SIGKILL mid-run and reads each
file back with an independent reader: our CSV reader, python-can's ``LogReader`` (candump) and
``BLFReader`` (Vector BLF).
"""

from __future__ import annotations

import itertools
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import numpy as np
import psutil
import pytest
from bridge_util import paper, start_long_run
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader

from bridge import run
from bridge.results import records
from bridge.results.records import ColumnRecorder, read_csv


def test_a_streamed_recorder_writes_every_row_exactly(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    rows = rng.normal(size=(5003, 4)) * 10.0 ** rng.integers(-300, 300, size=(5003, 4))
    rows[7, 2] = np.nan
    recorder = ColumnRecorder(["k", "a", "b", "c"], capacity=512).stream_to(tmp_path / "r.csv")
    for row in rows:
        recorder.append(row.tolist())
    with pytest.raises(RuntimeError, match="streamed"):
        recorder.column("a")
    assert recorder.close() == tmp_path / "r.csv"
    header, data = read_csv(tmp_path / "r.csv")
    assert header == ["k", "a", "b", "c"]
    np.testing.assert_array_equal(data, rows)  # repr round-trips every float bit for bit (NaN too)


def test_a_streamed_recorder_reaches_the_disk_within_the_flush_period(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(records, "STREAM_FLUSH_S", 0.05)
    path = tmp_path / "slow.csv"
    recorder = ColumnRecorder(["k", "x"], capacity=4096).stream_to(path)
    for k in range(256):  # far fewer rows than a block: only the clock hands them over
        recorder.append([k, 0.5 * k])
        time.sleep(0.001)
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline and len(path.read_text().splitlines()) < 2:
        time.sleep(0.01)
    on_disk = len(path.read_text().splitlines()) - 1
    assert on_disk >= 64, "rows stayed in memory beyond the flush period"
    recorder.close()
    assert len(read_csv(path)[1]) == 256


@pytest.mark.slow
def test_bus_log_is_in_time_order(tmp_path: Path) -> None:
    outcome = run.run_scenario(paper(1.0, **{"transport.kind": "virtual"}), tmp_path, show_progress=False)
    assert outcome.exit_code == 0, outcome.message
    stamps = [message.timestamp for message in can.LogReader(str(tmp_path / "bus.log"))]
    assert len(stamps) > 5000
    assert all(a <= b for a, b in itertools.pairwise(stamps)), "bus.log is not in time order"
    blf = [message.timestamp for message in can.BLFReader(str(tmp_path / "bus.blf"))]
    assert len(blf) == len(stamps)


@pytest.mark.slow
def test_kill_9_mid_run_leaves_every_file_readable(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    process, pids = start_long_run(run_dir, new_session=True)
    time.sleep(3.0)  # well past the first flushes
    os.killpg(process.pid, signal.SIGKILL)  # parent and both hosts, as a crash or an OOM kill would
    process.wait(timeout=30)
    for pid in pids.values():
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and Path(f"/proc/{pid}").exists():
            time.sleep(0.05)
    header, plant = read_csv(run_dir / "plant.csv")
    assert header[0] == "k" and len(plant) > 2000
    # Rows are whole and consecutive: the file holds cycles 0..n-1 and nothing torn.
    np.testing.assert_array_equal(plant[:, 0], np.arange(len(plant)))
    _header, controller = read_csv(run_dir / "controller.csv")
    assert len(controller) > 2000
    log = list(can.LogReader(str(run_dir / "bus.log")))
    blf = list(can.BLFReader(str(run_dir / "bus.blf")))
    assert len(log) > 5000 and len(blf) > 5000
    # The drive's part of run.mcap (issue 25): without a footer when its spool was killed too, and
    # readable up to its last chunk by mcap's own NonSeekingReader; the chunks are at most ~1 s apart.
    rows = []
    frames = 0
    with (run_dir / "drive.mcap").open("rb") as handle:
        try:
            for _schema, channel, message in NonSeekingReader(handle, validate_crcs=True).iter_messages(
                log_time_order=False
            ):
                if channel.topic == "/record/plant":
                    rows.append(json.loads(message.data)["k"])
                frames += channel.topic.startswith("/can/")
        except McapError:
            pass  # the open chunk the kill cut: everything before it was read
    # The part follows bus.log (a row waits for the frames before it, and bus.log itself trails
    # plant.csv by seconds in a starved lockstep run): it holds bus.log's frames but its last chunk,
    # flushed at least every second, so 2 s of the run's frames is the bound.
    frames_per_wall_s = (len(log) - 1) / (log[-1].timestamp - log[0].timestamp)
    assert len(rows) > 1000
    assert frames >= len(log) - 2.0 * frames_per_wall_s, (frames, len(log), frames_per_wall_s)
    assert rows == list(range(len(rows)))  # in order, none missing


def test_rows_appended_after_a_read_go_on_after_the_last_row() -> None:
    # Reading joins the blocks into one array; appending must continue after the last row and grow.
    record = ColumnRecorder(["k", "x"], capacity=3)
    for k in range(7):
        record.append([k, 0.5 * k])
    assert record.column("k").tolist() == list(range(7))
    for k in range(7, 12):
        record.append([k, 0.5 * k])
    assert record.column("k").tolist() == list(range(12))
    assert record.column("x").tolist() == [0.5 * k for k in range(12)]
    with pytest.raises(ValueError, match="a row of 2 numbers was expected"):
        record.append([1.0, 2.0, 3.0])


@pytest.mark.slow
def test_the_candump_log_is_whole_lines_wherever_a_kill_9_cuts_a_write(tmp_path: Path) -> None:
    # Linux stops a write killed by SIGKILL between pages (seen in CI: a torn last line that
    # python-can's LogReader refuses). The spool never writes across a page boundary and keeps
    # lines off them, so the file cut at any page boundary must read back as whole frames.
    from bridge.results import spool

    log_path = tmp_path / "bus.log"
    bus_log = spool._BusLog(str(log_path), None, "fjr0")
    count = 6000
    frames = b"".join(
        spool.FRAME_RECORD.pack(1e-3 * k, k % 2048, k % 2, k % 9, k.to_bytes(8, "little"))
        for k in range(count)
    )
    size = spool.FRAME_RECORD.size
    for block in range(3):
        bus_log.frames(frames[block * 2000 * size : (block + 1) * 2000 * size])
        bus_log.write(final=block == 2)
    bus_log.close()
    whole = log_path.read_bytes()
    assert len(whole) > 20 * 4096
    expected = [(k % 2048, k.to_bytes(8, "little")[: k % 9]) for k in range(count)]
    read = [(m.arbitration_id, bytes(m.data)) for m in can.LogReader(str(log_path))]
    assert read == expected
    cut_path = tmp_path / "cut.log"
    for cut in range(4096, len(whole), 4096):
        cut_path.write_bytes(whole[:cut])
        prefix = [(m.arbitration_id, bytes(m.data)) for m in can.LogReader(str(cut_path))]
        assert prefix == expected[: len(prefix)] and len(prefix) >= cut // 64, f"cut at {cut}"


def test_a_csv_cut_anywhere_reads_back_as_its_whole_rows(tmp_path: Path) -> None:
    # A row cut inside its last number still parses ("0.12" of "0.125"); only the line end tells.
    path = tmp_path / "r.csv"
    rows = [[k, 0.125 * k, -1e-3 * k] for k in range(40)]
    recorder = ColumnRecorder(["k", "a", "b"], capacity=8)
    for row in rows:
        recorder.append(row)
    recorder.write_csv(path)
    whole = path.read_bytes()
    cut_path = tmp_path / "cut.csv"
    header_end = whole.index(b"\n") + 1
    for cut in range(header_end, len(whole) + 1):
        cut_path.write_bytes(whole[:cut])
        _header, data = read_csv(cut_path)
        whole_rows = whole[header_end:cut].count(b"\n")
        expected = np.asarray(rows[:whole_rows]).reshape(-1, 3)
        np.testing.assert_array_equal(data, expected, err_msg=f"cut at {cut}")


@pytest.mark.parametrize("channel", ["fjr0", "vcan3", "7", "bus"])
def test_the_spooled_bus_log_equals_python_cans_writers_given_the_channel_on_every_message(
    tmp_path: Path, channel: str
) -> None:
    # The spool gives the channel to each writer once (BLFWriter's channel2int is a regular
    # expression per message); the files must be those python-can writes with it on every message.
    from bridge.results import spool

    records = [
        (
            1.0 + 1e-3 * k,
            0x181 + k % 5,
            (k % 2) | (spool.FLAG_FD if k % 5 == 3 else 0),
            16 if k % 5 == 3 else 8,
        )
        for k in range(200)
    ]
    bus_log = spool._BusLog(str(tmp_path / "spool.log"), str(tmp_path / "spool.blf"), channel)
    bus_log.frames(b"".join(spool.FRAME_RECORD.pack(t, i, f, n, bytes(range(n))) for t, i, f, n in records))
    bus_log.close()
    with open(tmp_path / "ref.log", "w") as text:
        writers = [can.CanutilsLogWriter(text), can.BLFWriter(str(tmp_path / "ref.blf"))]
        for t, i, f, n in records:
            message = can.Message(
                timestamp=t, arbitration_id=i, is_extended_id=False, is_fd=bool(f & spool.FLAG_FD),
                data=bytes(range(n)),
                is_rx=bool(f & spool.FLAG_RX), channel=channel, check=False,
            )  # fmt: skip
            for writer in writers:
                writer.on_message_received(message)
        for writer in writers:
            writer.stop()
    # (the spool pads to page boundaries with blank lines, which candump readers skip)
    lines = [
        [line for line in (tmp_path / name).read_text().splitlines() if line.strip()]
        for name in ("spool.log", "ref.log")
    ]
    assert len(lines[0]) == len(records) and lines[0] == lines[1]
    read = [list(can.BLFReader(str(tmp_path / name))) for name in ("spool.blf", "ref.blf")]
    assert len(read[0]) == len(records)
    assert [(m.timestamp, m.arbitration_id, m.channel, m.is_fd, m.is_rx, bytes(m.data)) for m in read[0]] == [
        (m.timestamp, m.arbitration_id, m.channel, m.is_fd, m.is_rx, bytes(m.data)) for m in read[1]
    ]


_SPOOLED_RUN = """
import sys
from pathlib import Path
from bridge.run import run_scenario
from bridge.scenario import load_scenario, with_assignments
scenario = with_assignments(load_scenario("paper"), ['transport.kind="inprocess"', "outputs.plots=false",
                                                     f"timing.duration_s={sys.argv[2]}"])
sys.exit(run_scenario(scenario, Path(sys.argv[1]), show_progress=False).exit_code)
"""


@pytest.mark.slow
def test_a_forked_spool_writes_what_a_fresh_one_does_and_survives_a_kill_9(tmp_path: Path) -> None:
    # One BLAS thread: the in-process host is then single-threaded and forks its spool
    # (bridge/results/spool.py); FJR_SPOOL_FORK=0 makes it start a fresh interpreter as before.
    fork = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "FJR_SPOOL_FORK": "1"}
    fresh = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "FJR_SPOOL_FORK": "0"}
    for name, env in (("fork", fork), ("fresh", fresh)):
        subprocess.run([sys.executable, "-c", _SPOOLED_RUN, str(tmp_path / name), "1.0"], env=env, check=True)
    for file in ("plant.csv", "controller.csv", "timeseries.csv"):
        assert (tmp_path / "fork" / file).read_bytes() == (tmp_path / "fresh" / file).read_bytes(), file
    assert len(read_csv(tmp_path / "fork" / "timeseries.csv")[1]) == 1000
    # kill -9 of the host: the forked spool (the host's cmdline, not `-m bridge.results.spool`) sees
    # its pipe close and writes everything it has.
    run_dir = tmp_path / "killed"
    host = subprocess.Popen([sys.executable, "-c", _SPOOLED_RUN, str(run_dir), "600"], env=fork)
    spools: list[psutil.Process] = []
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not (run_dir / "plant.csv").is_file():
        time.sleep(0.05)
    spools = psutil.Process(host.pid).children()
    assert spools and all("bridge.results.spool" not in " ".join(p.cmdline()) for p in spools)
    time.sleep(1.5)
    host.send_signal(signal.SIGKILL)
    host.wait(timeout=30)
    psutil.wait_procs(spools, timeout=30)
    _header, plant = read_csv(run_dir / "plant.csv")
    assert len(plant) > 1000
    np.testing.assert_array_equal(plant[:, 0], np.arange(len(plant)))
    assert len(read_csv(run_dir / "controller.csv")[1]) > 1000
