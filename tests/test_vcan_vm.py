"""Real SocketCAN although this kernel has no CAN: the project's vcan-gated tests run inside a
QEMU VM (tools/vcan_vm.py) that boots Debian's kernel on the host's root file system (9p,
read-only) and creates a real vcan0 there. Inside, python-can's socketcan interface and
``fjr run scenarios/paper-vcan.toml`` (drive emulator and controller as two processes on vcan0)
run for real; here we read pytest's verdict from the VM.

The boot test is slow (TCG emulation, ~3 min) and installs QEMU and the kernel with apt-get on
first use (cached afterwards); it skips with the reason when that cannot work on this machine.
"""

from __future__ import annotations

import importlib.util
import json
import os
import re
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import pytest

REPO = Path(__file__).resolve().parents[1]
#: The vcan-gated tests and the files that hold them; each must PASS inside the VM.
#: The netem tests (the VM's kernel has sch_netem, this host's has not) run last: one of them
#: reloads the vcan module with echo=1.
GATED_FILES = (
    "tests/test_transport_virtual.py",
    "tests/test_bridge_processes.py",
    "tests/test_mit_client.py",
    "tests/test_netem.py",
)
GATED_TESTS = (
    "tests/test_transport_virtual.py::test_socketcan_vcan0_back_to_back",
    "tests/test_bridge_processes.py::test_socketcan_vcan0_lockstep_equals_in_process[fjr-1.0]",
    "tests/test_bridge_processes.py::test_socketcan_vcan0_lockstep_equals_in_process[odrive-0.2]",
    "tests/test_bridge_processes.py::test_socketcan_vcan0_lockstep_equals_in_process[cia402-0.2]",
    "tests/test_bridge_processes.py::test_socketcan_vcan0_lockstep_equals_in_process[mit-0.2]",
    "tests/test_bridge_processes.py::test_socketcan_vcan0_realtime_replays_bit_for_bit[fjr]",
    "tests/test_bridge_processes.py::test_socketcan_vcan0_realtime_replays_bit_for_bit[odrive]",
    "tests/test_bridge_processes.py::test_socketcan_vcan0_realtime_replays_bit_for_bit[cia402]",
    "tests/test_bridge_processes.py::test_socketcan_vcan0_realtime_replays_bit_for_bit[mit]",
    "tests/test_mit_client.py::test_the_mini_cheetah_client_drives_fjr_drive_mit_on_vcan0",
    "tests/test_netem.py::test_netem_on_vcan0_without_echo_drops_nothing_local_receivers_see",
    "tests/test_netem.py::test_netem_on_an_echoing_vcan0_loses_what_it_drops",
    "tests/test_netem.py::test_netem_loss_under_udp_multicast_is_counted_exactly_by_the_hosts",
    "tests/test_netem.py::test_zenoh_lockstep_over_a_delayed_veth_equals_the_in_process_loop",
)
#: Wall-time bound for boot + tests + power-off (measured here: ~170 s for fjr alone; the profiles
#: over vcan0 add minutes under TCG, whose emulated CPU runs their Python ~15x slower; with the
#: realtime replays of issue 26 the gated set took more than 1200 s on 2026-12-24).
VM_TIMEOUT_S = 2400.0


def _load_vcan_vm() -> ModuleType:
    # tools/ is not a package: load the script as a module
    spec = importlib.util.spec_from_file_location("vcan_vm", REPO / "tools" / "vcan_vm.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["vcan_vm"] = module
    spec.loader.exec_module(module)
    return module


vcan_vm = _load_vcan_vm()


def pytest_counts(output: str) -> dict[str, int]:
    """``{"passed": 2, "deselected": 28, ...}`` from pytest's closing line (the last one with counts)."""
    summary = ""
    for line in output.splitlines():
        if re.search(r"\d+ (passed|failed|skipped|error|errors|deselected)\b", line):
            summary = line
    return {word: int(number) for number, word in re.findall(r"(\d+) ([a-z]+)", summary)}


@pytest.mark.vcan
@pytest.mark.slow
def test_vcan_gated_tests_pass_inside_a_vm_with_real_vcan0() -> None:
    if Path("/sys/class/net/vcan0").exists():
        pytest.skip("vcan0 exists on this host: the gated tests run directly, no VM needed")
    if os.environ.get("FJR_HIL_IN_VCAN_VM"):
        pytest.skip("already inside the vcan VM")
    try:
        image = vcan_vm.prepare()
    except vcan_vm.VcanVmUnavailableError as error:
        pytest.skip(f"vcan VM cannot be prepared here: {error}")
    # The VM sees the host read-only: build the plant FMU here so its cache is warm there.
    from fmu_plant import default_fmu_path

    default_fmu_path()
    # One boot: list the VM's network interfaces (must be lo and vcan0 only: no network), then pytest.
    command = [
        "sh", "-c", 'echo "interfaces: $(ls /sys/class/net | tr "\\n" " ")"; exec "$@"', "sh",
        sys.executable, "-m", "pytest", "-q", "-rA", "-p", "no:cacheprovider", "--durations=5",
        "-m", "vcan or netem", *GATED_FILES,
    ]  # fmt: skip
    try:
        run = vcan_vm.run_in_vm(command, timeout_s=VM_TIMEOUT_S, cwd=REPO, image=image)
    except vcan_vm.VcanVmTimeoutError as error:
        pytest.fail(f"{error}\n{error.console}")
    report = f"exit {run.exit_code}, boot {run.boot_s:.1f} s, total {run.elapsed_s:.1f} s\n{run.output}"
    assert run.setup_log.strip() == "", run.setup_log
    interfaces = re.search(r"^interfaces: (.*)$", run.output, re.MULTILINE)
    assert interfaces is not None, report
    assert sorted(interfaces.group(1).split()) == ["lo", "vcan0"], report
    assert run.exit_code == 0, report
    passed = {line.split()[1] for line in run.output.splitlines() if line.startswith("PASSED ")}
    for test_id in GATED_TESTS:
        assert test_id in passed, f"{test_id} did not pass inside the VM\n{report}"
    counts = pytest_counts(run.output)
    assert counts.get("passed", 0) >= len(GATED_TESTS), report
    for outcome in ("failed", "skipped", "error", "errors", "xfailed"):
        assert counts.get(outcome, 0) == 0, f"{outcome} inside the VM\n{report}"
    print(report)  # timings and the in-VM pytest output, shown with -rA


# ---- fast checks of the pieces (no VM boot) ------------------------------------------------------


def test_pytest_counts_reads_the_closing_line() -> None:
    output = "..\nPASSED a::b\n2 passed, 28 deselected in 119.72s (0:01:59)\n"
    assert pytest_counts(output) == {"passed": 2, "deselected": 28}
    assert pytest_counts("1 failed, 1 passed, 3 skipped in 2.0s") == {"failed": 1, "passed": 1, "skipped": 3}


def test_command_script_keeps_every_argument_exact(tmp_path: Path) -> None:
    # Run the generated script with the host's /bin/sh, as the VM's init does: the child must see
    # the very argv, environment and working directory (quoting is the risk).
    arguments = ["it's", 'a "quoted" $HOME', "back\\slash", "two  spaces", "*", "ünïcode"]
    probe = "import json, os, sys; print(json.dumps([sys.argv[1:], os.environ['FJR_PROBE'], os.getcwd()]))"
    script = vcan_vm._command_script(
        [sys.executable, "-c", probe, *arguments], tmp_path, {"FJR_PROBE": "x; y 'z'"}
    )
    path = tmp_path / "command.sh"
    path.write_text(script)
    done = subprocess.run(["/bin/sh", str(path)], capture_output=True, text=True, timeout=30, check=True)
    assert json.loads(done.stdout) == [arguments, "x; y 'z'", str(tmp_path)]


def test_qemu_command_has_no_network_and_no_kvm(tmp_path: Path) -> None:
    image = vcan_vm.VmImage(kernel=Path("/boot/vmlinuz-x"), initrd=Path("/tmp/initrd"), kernel_version="x")
    command = vcan_vm.qemu_command(image, tmp_path, tmp_path / "init.sh", memory_mib=1024, cpus=2)
    assert command[command.index("-nic") + 1] == "none"
    assert "-enable-kvm" not in command and command[command.index("-accel") + 1].startswith("tcg")
    shares = [command[i + 1] for i, part in enumerate(command) if part == "-virtfs"]
    assert "path=/," in shares[0] and "readonly=on" in shares[0]
    assert f"path={tmp_path}," in shares[1] and "readonly" not in shares[1]
    append = command[command.index("-append") + 1].split()
    assert {"root=hostroot", "rootfstype=9p", "ro", f"init={tmp_path / 'init.sh'}"} <= set(append)


def test_bad_command_is_a_typed_error() -> None:
    with pytest.raises(vcan_vm.VcanVmError, match="non-empty list"):
        vcan_vm.run_in_vm([], timeout_s=10)
    with pytest.raises(vcan_vm.VcanVmError, match="timeout_s must be > 0"):
        vcan_vm.run_in_vm(["true"], timeout_s=0)
