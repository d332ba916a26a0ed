"""Throw-away Linux network namespaces for transport tests.

Anything that sends UDP multicast (python-can ``udp_multicast``) runs *inside* a
namespace made here, never on the host's interfaces: the namespace has only ``lo``,
brought up, with a multicast route ``224.0.0.0/4 dev lo`` (without a route, IPv4
multicast sends fail with ENETUNREACH).

    with network_namespace() as ns:
        child = netns_popen(ns, ["-c", "print('inside')"])

Needs root and iproute2; :class:`NetnsUnavailableError` carries the reason (for pytest.skip).
"""

from __future__ import annotations

import itertools
import os
import shutil
import subprocess
import sys
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from typing import Any

NAME_PREFIX = "fjr-test"
_counter = itertools.count()


class NetnsUnavailableError(RuntimeError):
    """A network namespace cannot be created here; the message says why."""


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    result = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=10, check=False)
    if check and result.returncode != 0:
        raise NetnsUnavailableError(
            f"'ip {' '.join(args)}' failed: {result.stderr.strip() or result.returncode}"
        )
    return result


@contextmanager
def network_namespace(multicast_route: bool = True) -> Iterator[str]:
    """Create ``fjr-test-<pid>-<n>``, bring ``lo`` up, add the multicast route, yield the name.

    The namespace is deleted on exit, also when the body raises.

    :raises NetnsUnavailableError: not root, no ``ip`` binary, or ``ip netns add`` failed (stderr quoted).
    """
    if os.geteuid() != 0:
        raise NetnsUnavailableError("network namespaces need root (euid is not 0)")
    if shutil.which("ip") is None:
        raise NetnsUnavailableError("iproute2 'ip' command not found")
    name = f"{NAME_PREFIX}-{os.getpid()}-{next(_counter)}"
    _ip("netns", "add", name)
    try:
        _ip("-n", name, "link", "set", "lo", "up")
        if multicast_route:
            _ip("-n", name, "route", "add", "224.0.0.0/4", "dev", "lo")
        yield name
    finally:
        _ip("netns", "delete", name, check=False)


def netns_command(namespace: str, python_args: Sequence[str]) -> list[str]:
    """argv running this interpreter with ``python_args`` inside ``namespace``."""
    return ["ip", "netns", "exec", namespace, sys.executable, *python_args]


def netns_popen(namespace: str, python_args: Sequence[str], **popen_kwargs: Any) -> subprocess.Popen[str]:
    """Start a Python child inside ``namespace`` (stdout/stderr piped, text mode by default)."""
    popen_kwargs.setdefault("stdout", subprocess.PIPE)
    popen_kwargs.setdefault("stderr", subprocess.PIPE)
    popen_kwargs.setdefault("text", True)
    return subprocess.Popen(netns_command(namespace, python_args), **popen_kwargs)


def namespace_exists(namespace: str) -> bool:
    """True if ``ip netns list`` shows ``namespace``."""
    listing = _ip("netns", "list", check=False).stdout
    return any(line.split()[0] == namespace for line in listing.splitlines() if line.strip())
