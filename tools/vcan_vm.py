#!/usr/bin/env python3
"""Real SocketCAN (vcan0) on a kernel without CAN support: a throw-away QEMU VM.

The VM boots Debian's distribution kernel (``linux-image-amd64``, which has ``vcan`` as a
module) under QEMU's TCG emulator with the HOST root file system as its root, shared
read-only over 9p. A tiny init script (PID 1) mounts proc/sys/dev and scratch space (TMPDIR) on /run,
creates ``vcan0`` (``modprobe vcan``; ``ip link add dev vcan0 type vcan``; mtu 72 for CAN FD),
runs one command and writes its exit code and output to a second, writable 9p share, then
powers the VM off. No network device at all (``-nic none``); KVM is not used (it hangs on
these machines), so everything is emulated and slow (boot ~30 s).

    python tools/vcan_vm.py prepare                  # apt-get what is missing, build the initramfs
    python tools/vcan_vm.py run -- ip -details link show vcan0
    python tools/vcan_vm.py run --cwd "$PWD" -- .venv/bin/python -m pytest -q -m vcan tests/...

Cache: ``$FJR_HIL_VCAN_VM_DIR`` or ``$XDG_CACHE_HOME/fjr-hil/vcan-vm`` (``~/.cache/fjr-hil/vcan-vm``):
the private initramfs-tools config dir, the initramfs and one folder per run (removed afterwards).
The host's /etc/initramfs-tools is never touched.
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import hashlib
import os
import platform
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

#: Modules the initramfs must carry to mount a 9p root over virtio (deps are added by mkinitramfs).
INITRAMFS_MODULES = ("virtio_pci", "9pnet", "9pnet_virtio", "netfs", "9p")
#: Debian packages and the command (or file test) that shows each one is present.
APT_PACKAGES = {
    "qemu-system-x86": "qemu-system-x86_64",
    "initramfs-tools": "mkinitramfs",
    "kmod": "modprobe",
    "iproute2": "ip",
}
KERNEL_PACKAGE = "linux-image-amd64"
RESULTS_TAG = "results"
ROOT_TAG = "hostroot"
#: 9p transfer size: larger than the 8 KiB default so Python's many small reads cost fewer round trips.
MSIZE = 512 * 1024
#: Environment variables handed from the host into the VM when set (FMU cache, BLAS core choice).
PASSED_ENV = ("HOME", "XDG_CACHE_HOME", "FJR_HIL_BUILD_DIR", "OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE", "LANG")
SAFE_PATH = "/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin"


class VcanVmError(RuntimeError):
    """The VM could not run the command (boot failure, bad argument, QEMU error)."""


class VcanVmUnavailableError(VcanVmError):
    """QEMU, the kernel or the initramfs cannot be had on this machine (not Linux x86-64, no apt, ...)."""


class VcanVmTimeoutError(VcanVmError):
    """The VM did not power off within the time limit; QEMU was killed. ``console`` holds its tail."""

    def __init__(self, message: str, console: str = "") -> None:
        super().__init__(message)
        self.console = console


@dataclass(frozen=True)
class VmImage:
    """What ``prepare()`` found or built: kernel, initramfs and the kernel's version."""

    kernel: Path
    initrd: Path
    kernel_version: str


@dataclass(frozen=True)
class VmRun:
    """One command run inside the VM. Unpacks as ``exit_code, output = run_in_vm(...)``.

    Attributes:
        exit_code   the command's exit status inside the VM
        output      its stdout and stderr, interleaved
        console     the VM's serial console (kernel and init messages), for diagnosing boots
        setup_log   what creating vcan0 printed (empty when it worked silently)
        boot_s      guest uptime when the init script started (kernel + initramfs, emulated)
        elapsed_s   host wall time from starting QEMU to its exit
    """

    exit_code: int
    output: str
    console: str
    setup_log: str
    boot_s: float
    elapsed_s: float

    def __iter__(self) -> Iterator[object]:
        return iter((self.exit_code, self.output))


def cache_dir() -> Path:
    """``$FJR_HIL_VCAN_VM_DIR`` or ``$XDG_CACHE_HOME/fjr-hil/vcan-vm`` (default ``~/.cache/...``)."""
    explicit = os.environ.get("FJR_HIL_VCAN_VM_DIR")
    if explicit:
        return Path(explicit).expanduser().resolve()
    cache_home = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return (Path(cache_home).expanduser() / "fjr-hil" / "vcan-vm").resolve()


@contextlib.contextmanager
def _locked(directory: Path) -> Iterator[None]:
    """Serialise prepare() between processes (two pytest runs must not build the same initramfs)."""
    directory.mkdir(parents=True, exist_ok=True)
    with open(directory / ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def _vcan_module_present(version: str) -> bool:
    can_dir = Path("/lib/modules") / version / "kernel" / "drivers" / "net" / "can"
    return any(can_dir.glob("vcan.ko*"))


def find_kernel() -> tuple[str, Path] | None:
    """Newest ``/boot/vmlinuz-<version>`` whose modules include vcan, as ``(version, path)``."""
    found = []
    for kernel in Path("/boot").glob("vmlinuz-*"):
        version = kernel.name.removeprefix("vmlinuz-")
        if _vcan_module_present(version) and (Path("/lib/modules") / version / "modules.dep").exists():
            found.append((version, kernel))
    if not found:
        return None

    # Debian versions sort well enough numerically part by part ("6.1.0-58-amd64")
    def key(item: tuple[str, Path]) -> list[int]:
        return [int(part) for part in item[0].replace("-", ".").split(".") if part.isdigit()]

    return max(found, key=key)


def missing_packages() -> list[str]:
    """Debian packages ``prepare()`` would install (empty when everything is there)."""
    missing = [
        package for package, command in APT_PACKAGES.items() if shutil.which(command, path=SAFE_PATH) is None
    ]
    if find_kernel() is None:
        missing.append(KERNEL_PACKAGE)
    return missing


def _apt_install(packages: Sequence[str], log: Path) -> None:
    if os.geteuid() != 0 or shutil.which("apt-get") is None:
        raise VcanVmUnavailableError(
            f"missing Debian packages {' '.join(packages)} and no root apt-get to install them "
            f"(run: sudo apt-get install --no-install-recommends {' '.join(packages)})"
        )
    environment = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
    with open(log, "a") as out:
        for command in (
            ["apt-get", "update", "-qq"],
            ["apt-get", "install", "-y", "-qq", "--no-install-recommends", *packages],
        ):
            out.write(f"$ {shlex.join(command)}\n")
            out.flush()
            try:
                done = subprocess.run(
                    command, stdout=out, stderr=subprocess.STDOUT, env=environment, timeout=900, check=False
                )
            except subprocess.TimeoutExpired as error:
                raise VcanVmUnavailableError(
                    f"{shlex.join(command)} took longer than 900 s (see {log})"
                ) from error
            if done.returncode != 0:
                raise VcanVmUnavailableError(
                    f"{shlex.join(command)} failed with exit code {done.returncode} (see {log})"
                )


INITRAMFS_CONF = (
    "# fjr-hil vcan VM: written by tools/vcan_vm.py\n"
    "MODULES=list\nBUSYBOX=auto\nCOMPRESS=gzip\nDEVICE=\nNFSROOT=auto\nRUNSIZE=10%\nFSTYPE=auto\n"
)


def _initramfs_config(config: Path) -> str:
    """Write a private initramfs-tools config dir (only the listed modules: a small image); its hash."""
    (config / "conf.d").mkdir(parents=True, exist_ok=True)
    (config / "hooks").mkdir(exist_ok=True)
    (config / "scripts").mkdir(exist_ok=True)
    modules = "\n".join(INITRAMFS_MODULES) + "\n"
    (config / "initramfs.conf").write_text(INITRAMFS_CONF)
    (config / "modules").write_text(modules)
    return hashlib.sha256((INITRAMFS_CONF + modules).encode()).hexdigest()[:8]


def prepare(install: bool = True) -> VmImage:
    """Make sure QEMU and a vcan-capable kernel are installed and the 9p initramfs exists.

    Installs missing Debian packages with apt-get when ``install`` (needs root), then builds
    ``<cache>/initrd-<version>-<config hash>.img`` with ``mkinitramfs -d <cache>/initramfs-conf`` unless it is
    already there. Idempotent and safe to call from several processes at once.
    Raises ``VcanVmUnavailableError`` when this cannot work here (one line naming the cause).
    """
    if platform.system() != "Linux" or platform.machine() not in ("x86_64", "AMD64"):
        raise VcanVmUnavailableError(
            f"the vcan VM needs Linux on x86-64, found {platform.system()} on {platform.machine()}"
        )
    root = cache_dir()
    with _locked(root):
        missing = missing_packages()
        if missing:
            if not install:
                raise VcanVmUnavailableError(f"missing Debian packages: {' '.join(missing)}")
            _apt_install(missing, root / "apt.log")
            still = missing_packages()
            if still:
                raise VcanVmUnavailableError(f"still missing after apt-get install: {' '.join(still)}")
        kernel = find_kernel()
        assert kernel is not None  # missing_packages() checked it
        version, vmlinuz = kernel
        config = root / "initramfs-conf"
        # the config's hash in the name: a changed module list builds a new image
        initrd = root / f"initrd-{version}-{_initramfs_config(config)}.img"
        if not initrd.is_file():
            scratch = initrd.with_suffix(".tmp")
            command = ["mkinitramfs", "-d", str(config), "-o", str(scratch), version]
            environment = {**os.environ, "PATH": SAFE_PATH}
            done = subprocess.run(
                command, capture_output=True, text=True, env=environment, timeout=600, check=False
            )
            if done.returncode != 0 or not scratch.is_file():
                last = (done.stderr.strip().splitlines() or ["no output"])[-1]
                raise VcanVmUnavailableError(f"{shlex.join(command)} failed ({done.returncode}): {last}")
            os.replace(scratch, initrd)
        return VmImage(kernel=vmlinuz, initrd=initrd, kernel_version=version)


# PID 1 inside the VM. initramfs-tools has already moved its /proc, /sys, /dev and /run onto the
# new root; mount them again only if missing. Everything the command produces goes to the writable
# share; the read-only host root stays untouched.
INIT_SCRIPT = r"""#!/bin/sh
# fjr-hil vcan VM init (PID 1), written by tools/vcan_vm.py
PATH=@SAFE_PATH@
export PATH
mountpoint -q /proc || mount -t proc proc /proc
mountpoint -q /sys || mount -t sysfs sysfs /sys
mountpoint -q /dev || mount -t devtmpfs devtmpfs /dev
mkdir -p /dev/pts /dev/shm 2>/dev/null
mountpoint -q /dev/pts || mount -t devpts devpts /dev/pts
mountpoint -q /dev/shm || mount -t tmpfs -o mode=1777 tmpfs /dev/shm
mountpoint -q /run || mount -t tmpfs -o mode=755 tmpfs /run
# Scratch space on the /run tmpfs; the host's /tmp stays visible (read-only), because the repository
# under test may live there (CI clones into a temporary folder).
# Its own tmpfs: /run itself is mounted noexec, and the FMU's shared library is extracted here.
mkdir -p /run/tmp && mount -t tmpfs -o mode=1777,exec tmpfs /run/tmp
R=/run/vm-results
mkdir -p "$R"
if ! mount -t 9p -o trans=virtio,version=9p2000.L,msize=@MSIZE@ @RESULTS_TAG@ "$R"; then
    echo "fjr-vcan-vm: cannot mount the results share" > /dev/console
    echo o > /proc/sysrq-trigger
fi
cut -d' ' -f1 /proc/uptime > "$R/boot_uptime"
echo "fjr-vcan-vm: init running" > /dev/console
ip link set lo up
{
    modprobe vcan &&
    ip link add dev vcan0 type vcan &&
    ip link set dev vcan0 mtu 72 &&
    ip link set dev vcan0 up
} > "$R/setup.log" 2>&1 || echo "vcan0 set-up failed" >> "$R/setup.log"
/bin/sh "$R/command.sh" > "$R/output.log" 2>&1 < /dev/null
echo $? > "$R/exit_code.tmp"
mv "$R/exit_code.tmp" "$R/exit_code"
sync
umount "$R" 2>/dev/null
echo "fjr-vcan-vm: command done, powering off" > /dev/console
echo o > /proc/sysrq-trigger
sleep 5
poweroff -f
"""


def _command_script(command: Sequence[str], cwd: Path | None, environment: Mapping[str, str]) -> str:
    lines = ["#!/bin/sh", "# the command to run inside the VM, written by tools/vcan_vm.py"]
    lines += [f"export {name}={shlex.quote(value)}" for name, value in environment.items()]
    if cwd is not None:
        lines.append(f"cd {shlex.quote(str(cwd))} || exit 127")
    lines.append(f"exec {shlex.join(command)}")
    return "\n".join(lines) + "\n"


def _guest_environment(extra: Mapping[str, str] | None) -> dict[str, str]:
    environment = {name: os.environ[name] for name in PASSED_ENV if os.environ.get(name)}
    environment.setdefault("HOME", str(Path.home()))
    environment.update(
        {
            # the host's PATH, so the same python/pip/fjr are found; the safe one as fallback
            "PATH": f"{os.environ.get('PATH', '')}:{SAFE_PATH}".strip(":"),
            "TMPDIR": "/run/tmp",
            # the root is read-only: no byte-code files, matplotlib caches on the tmpfs
            "PYTHONDONTWRITEBYTECODE": "1",
            "MPLCONFIGDIR": "/run/tmp/matplotlib",
            "MPLBACKEND": "Agg",
            "FJR_HIL_IN_VCAN_VM": "1",
        }
    )
    environment.update(extra or {})
    return environment


def qemu_command(image: VmImage, run_dir: Path, init: Path, memory_mib: int, cpus: int) -> list[str]:
    """The QEMU command line: TCG only, no network, host root read-only + the run folder writable."""
    cmdline = " ".join(
        [
            f"root={ROOT_TAG}",
            "rootfstype=9p",
            f"rootflags=trans=virtio,version=9p2000.L,msize={MSIZE},cache=loose",
            "ro",
            "fastboot",
            "console=ttyS0",
            f"init={init}",
            "panic=1",  # with -no-reboot a kernel panic ends QEMU instead of hanging
            "loglevel=4",
        ]
    )
    return [
        "qemu-system-x86_64",
        "-accel", "tcg,thread=multi",
        "-cpu", "max",
        "-m", str(memory_mib),
        "-smp", str(cpus),
        "-nographic",
        "-monitor", "none",
        "-no-reboot",
        "-nic", "none",
        "-kernel", str(image.kernel),
        "-initrd", str(image.initrd),
        "-append", cmdline,
        "-virtfs",
        f"local,path=/,mount_tag={ROOT_TAG},security_model=passthrough,readonly=on,multidevs=remap",
        "-virtfs", f"local,path={run_dir},mount_tag={RESULTS_TAG},security_model=passthrough",
    ]  # fmt: skip


def _kill_group(process: subprocess.Popen[bytes]) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.killpg(process.pid, signal.SIGKILL)
    process.wait(timeout=30)


def run_in_vm(
    command: Sequence[str],
    timeout_s: float = 300.0,
    cwd: str | Path | None = None,
    env: Mapping[str, str] | None = None,
    memory_mib: int = 2048,
    cpus: int = 2,
    image: VmImage | None = None,
) -> VmRun:
    """Boot the VM, create vcan0, run ``command`` inside (in ``cwd``), power off; return the result.

    ``command`` runs with the host's PATH/HOME and ``env`` on top; the host file system is
    visible read-only at the same paths (/tmp included); TMPDIR is a fresh tmpfs under /run. The
    whole boot-run-poweroff is bounded by ``timeout_s`` of wall time: past it QEMU is killed and
    ``VcanVmTimeoutError`` raised.
    Raises ``VcanVmError`` when the VM ended without the command's exit code (boot failure),
    ``VcanVmUnavailableError`` from ``prepare()`` when QEMU or the kernel cannot be had.
    """
    if not command or not all(isinstance(part, str) and part for part in command):
        raise VcanVmError(f"command must be a non-empty list of non-empty strings, got {list(command)!r}")
    if timeout_s <= 0:
        raise VcanVmError(f"timeout_s must be > 0, got {timeout_s}")
    image = image or prepare()
    runs = cache_dir() / "runs"
    runs.mkdir(parents=True, exist_ok=True)
    run_dir = Path(tempfile.mkdtemp(prefix="run-", dir=runs))
    try:
        init = run_dir / "init.sh"
        init.write_text(
            INIT_SCRIPT.replace("@SAFE_PATH@", SAFE_PATH)
            .replace("@MSIZE@", str(MSIZE))
            .replace("@RESULTS_TAG@", RESULTS_TAG)
        )
        init.chmod(0o755)
        working_dir = Path(cwd).resolve() if cwd is not None else None
        (run_dir / "command.sh").write_text(_command_script(command, working_dir, _guest_environment(env)))
        console_path = run_dir / "console.log"
        started = time.monotonic()
        with open(console_path, "wb") as console_file:
            process = subprocess.Popen(
                qemu_command(image, run_dir, init, memory_mib, cpus),
                stdin=subprocess.DEVNULL,
                stdout=console_file,
                stderr=subprocess.STDOUT,
                start_new_session=True,  # its own group, so a timeout kills all of it
            )
            try:
                qemu_exit = process.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                _kill_group(process)
                console = console_path.read_text(errors="replace")
                output = _read(run_dir / "output.log")
                raise VcanVmTimeoutError(
                    f"vcan VM did not finish within {timeout_s:.0f} s; QEMU killed "
                    f"(output so far: {output[-300:]!r})",
                    console=console[-4000:]
                    + ("\n--- command output ---\n" + output[-4000:] if output else ""),
                ) from None
            except BaseException:
                _kill_group(process)
                raise
        elapsed = time.monotonic() - started
        console = console_path.read_text(errors="replace")
        exit_file = run_dir / "exit_code"
        if not exit_file.is_file():
            tail = " | ".join(console.strip().splitlines()[-3:])
            raise VcanVmError(f"vcan VM ended (QEMU exit {qemu_exit}) without running the command: {tail}")
        boot_text = _read(run_dir / "boot_uptime").strip()
        return VmRun(
            exit_code=int(exit_file.read_text().strip()),
            output=_read(run_dir / "output.log"),
            console=console,
            setup_log=_read(run_dir / "setup.log"),
            boot_s=float(boot_text) if boot_text else float("nan"),
            elapsed_s=elapsed,
        )
    finally:
        shutil.rmtree(run_dir, ignore_errors=True)


def _read(path: Path) -> str:
    try:
        return path.read_text(errors="replace")
    except FileNotFoundError:
        return ""


def main(argv: Sequence[str] | None = None) -> int:
    """``prepare`` or ``run [--timeout S] [--cwd DIR] -- COMMAND...``; exit code of the command."""
    parser = argparse.ArgumentParser(prog="vcan_vm.py", description=__doc__.split("\n\n")[0])
    commands = parser.add_subparsers(dest="action", required=True)
    commands.add_parser("prepare", help="install QEMU and the kernel if missing, build the initramfs")
    run = commands.add_parser("run", help="boot the VM, create vcan0, run COMMAND, print its output")
    run.add_argument("--timeout", type=float, default=600.0, help="wall-time limit in s (default 600)")
    run.add_argument("--cwd", default=None, help="working directory inside the VM (default: current)")
    run.add_argument("--memory", type=int, default=2048, help="VM memory in MiB (default 2048)")
    run.add_argument("--console", action="store_true", help="also print the VM's serial console")
    run.add_argument("command", nargs=argparse.REMAINDER, help="-- COMMAND [ARGS...]")
    args = parser.parse_args(argv)
    try:
        if args.action == "prepare":
            started = time.monotonic()
            image = prepare()
            print(f"kernel {image.kernel} ({image.kernel_version})")
            print(f"initrd {image.initrd}")
            print(f"ready in {time.monotonic() - started:.1f} s")
            return 0
        command = args.command[1:] if args.command[:1] == ["--"] else args.command
        if not command:
            parser.error("run needs a command after --")
        result = run_in_vm(
            command, timeout_s=args.timeout, cwd=args.cwd or os.getcwd(), memory_mib=args.memory
        )
    except VcanVmTimeoutError as error:
        print(error.console, file=sys.stderr)
        print(f"vcan_vm: {error}", file=sys.stderr)
        return 124
    except VcanVmError as error:
        print(f"vcan_vm: {error}", file=sys.stderr)
        return 125
    if args.console:
        print(result.console, file=sys.stderr)
    if result.setup_log.strip():
        print(f"vcan_vm: vcan0 set-up: {result.setup_log.strip()}", file=sys.stderr)
    sys.stdout.write(result.output)
    print(
        f"vcan_vm: exit code {result.exit_code}; guest boot {result.boot_s:.1f} s, "
        f"total {result.elapsed_s:.1f} s",
        file=sys.stderr,
    )
    return result.exit_code


if __name__ == "__main__":
    sys.exit(main())
