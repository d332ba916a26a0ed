"""Zenoh ↔ CAN gateway: the controller on Zenoh, the drives on a python-can bus — or, with
``drives_on = "zenoh"``, a master on the CAN bus and the (emulated) drives on Zenoh.

Topology (docs/zenoh.md)::

    controller (host A) ──Zenoh──▶ gateway (host B) ──can0 / vcan0 / udp_multicast──▶ drives
    master on CAN (e.g. odrive-can) ──can0──▶ gateway ──Zenoh──▶ fjr drive (host C)   [--drives-on zenoh]

Frames are forwarded 1:1: the Zenoh payload *is* the CAN data field and the key maps back to
the same arbitration id (:class:`bridge.hosts.wiring.DriveKeyMap`), so neither side can tell that a
gateway is in the path. Two threads, one per direction:

* Zenoh → CAN: the controller's messages (``receive_ids(ROLE_DRIVE, …)``: torque commands and
  torque-limit configuration);
* CAN → Zenoh: the drives' messages (``receive_ids(ROLE_CONTROLLER, …)``: Sync, feedback, status,
  counters, acknowledgements).

Remote (RTR) frames are forwarded like data frames, both ways (a query from a master on CAN reaches
a drive on Zenoh, its answer comes back).

Liveliness: the gateway's Zenoh session announces the role ``gateway`` and, standing in for the
drives behind it, also a ``drive`` token (``controller`` when the drives are on Zenoh;
:class:`LivelinessStandIn`), so a controller's ``wait_for_peer("drive")`` start-up barrier works
unchanged. Once drive traffic has been seen on CAN, ``drive_silence_s`` of silence withdraws the
``drive`` token (the controller sees the drives vanish, as it would over Zenoh); the next CAN frame
declares it again.

``python -m bridge.hosts.gateway SCENARIO --can-interface udp_multicast --zenoh-listen tcp/127.0.0.1:7448``
(also ``fjr gateway``) runs :func:`run_gateway` and writes ``gateway.json`` into ``--out``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import sys
import threading
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bridge.hosts.main import load_any
from bridge.hosts.report import EXIT_CONFIG, EXIT_INTERRUPTED, EXIT_OK, EXIT_PEER_LOST
from bridge.hosts.wiring import (
    ROLE_CONTROLLER,
    ROLE_DRIVE,
    key_map_for,
    profile_receive_ids,
    secure_zenoh_options,
)
from bridge.protocol.profiles import get_profile
from bridge.results.jsonio import read_json, write_json
from bridge.results.metrics import SampleHistogram, percentiles
from bridge.scenario import Scenario, ScenarioError
from bridge.transport import Transport, TransportError, free_tcp_port, open_transport

ROLE_GATEWAY = "gateway"
ZENOH_TO_CAN = "zenoh_to_can"
CAN_TO_ZENOH = "can_to_zenoh"

#: Receive poll period of the forwarding threads: bounds how long stop() waits for them.
POLL_S = 0.05
#: A forwarding thread gives up after this many receive failures in a row.
MAX_CONSECUTIVE_ERRORS = 10
#: CAN → Zenoh: a bundle ends at a Sync, at this many frames, or after this long with no next frame
#: (a drive's frames of one cycle follow each other within tens of µs).
MAX_BATCH = 64
BUNDLE_WINDOW_S = 0.0003


class GatewayError(TransportError):
    """The gateway cannot be set up (bad transport, bad options)."""


@dataclass
class DirectionStats:
    """Counters of one forwarding direction; written only by that direction's thread.

    ``dropped`` = ``unmapped`` (id not forwarded in this direction) + ``send_failed`` (the target
    transport raised) + ``overflow`` (frames the source transport's own receive queue discarded).
    ``errors`` counts every TransportError (receive or send).
    """

    forwarded: int = 0
    unmapped: int = 0
    send_failed: int = 0
    errors: int = 0
    last_error: str | None = None
    residence_us: SampleHistogram = field(default_factory=SampleHistogram)  # bounded memory

    def as_dict(self, overflow: int, source_unmapped: int) -> dict[str, Any]:
        unmapped = self.unmapped + source_unmapped
        return {
            "forwarded": self.forwarded,
            "dropped": unmapped + self.send_failed + overflow,
            "dropped_unmapped": unmapped,
            "dropped_send_failed": self.send_failed,
            "dropped_overflow": overflow,
            "errors": self.errors,
            "last_error": self.last_error,
            "residence_us": percentiles(self.residence_us),
        }


class LivelinessStandIn:
    """A second liveliness token on a Zenoh transport's session: ``fjr/<robot>/alive/<role>``.

    The gateway uses it to announce ``drive`` on behalf of the drives behind it.
    """

    def __init__(self, zenoh_transport: Transport, role: str = ROLE_DRIVE) -> None:
        from bridge.transport.keymap import alive_key, check_segment

        session = getattr(zenoh_transport, "session", None)
        robot = getattr(zenoh_transport, "robot", None)
        if session is None or robot is None:
            raise GatewayError(
                f"liveliness stand-in needs a Zenoh transport, got {type(zenoh_transport).__name__}"
            )
        self.role = check_segment(role, "role")
        self._liveliness = session.liveliness()
        self._key = alive_key(robot, self.role)
        self._token: Any = None
        self._lock = threading.Lock()
        self.declared_count = 0
        self.withdrawn_count = 0

    @property
    def declared(self) -> bool:
        return self._token is not None

    def declare(self) -> None:
        """Declare the token (no-op when already declared)."""
        with self._lock:
            if self._token is None:
                self._token = self._liveliness.declare_token(self._key)
                self.declared_count += 1

    def withdraw(self) -> None:
        """Undeclare the token (no-op when not declared)."""
        with self._lock:
            if self._token is not None:
                token, self._token = self._token, None
                with contextlib.suppress(Exception):  # the session may be closing
                    token.undeclare()
                self.withdrawn_count += 1


class Gateway:
    """Forwards frames between a Zenoh transport and a CAN transport, one thread per direction.

    :param zenoh_transport: the controller-facing side (any :class:`Transport`; normally Zenoh).
    :param can_transport: the drive-facing side (a python-can transport).
    :param to_can_ids: ids forwarded Zenoh → CAN; others are counted as dropped (unmapped).
        None forwards every id.
    :param to_zenoh_ids: ids forwarded CAN → Zenoh; others are counted as dropped (unmapped).
        None forwards every id (an id the Zenoh key map does not know then fails its send and is
        counted as ``send_failed``).
    :param stand_in: a ``drive`` liveliness token to withdraw after ``drive_silence_s`` without any
        CAN frame (once CAN traffic has been seen) and to declare again on the next frame.
    :param drive_silence_s: silence on CAN that withdraws ``stand_in``; None never withdraws.
    :param poll_s: receive timeout of the threads; stop() returns within about this long.
    :param closing_ids: ids that end a cycle's frames on CAN (the Sync): CAN → Zenoh forwards
        what came before and including one of them as one bundle (:meth:`Transport.send_many`).
    :param bundle_window_s: CAN → Zenoh: a silence this long also ends a bundle (None: no bundles,
        every frame forwarded on its own).

    Start with :meth:`start` (or ``with``); :meth:`stop` ends both threads. The transports are
    not closed by the gateway; their owner closes them after :meth:`stop`.
    """

    def __init__(
        self,
        zenoh_transport: Transport,
        can_transport: Transport,
        *,
        to_can_ids: Iterable[int] | None = None,
        to_zenoh_ids: Iterable[int] | None = None,
        stand_in: LivelinessStandIn | None = None,
        drive_silence_s: float | None = None,
        poll_s: float = POLL_S,
        closing_ids: Iterable[int] = (),
        bundle_window_s: float | None = BUNDLE_WINDOW_S,
    ) -> None:
        for name, transport in (("zenoh_transport", zenoh_transport), ("can_transport", can_transport)):
            if not isinstance(transport, Transport):
                raise GatewayError(
                    f"{name} must be a bridge.transport.Transport, got {type(transport).__name__}"
                )
        if zenoh_transport is can_transport:
            raise GatewayError("zenoh_transport and can_transport must be two different transports")
        if drive_silence_s is not None and drive_silence_s <= 0:
            raise GatewayError(f"drive_silence_s must be > 0 or None, got {drive_silence_s!r}")
        if poll_s <= 0:
            raise GatewayError(f"poll_s must be > 0, got {poll_s!r}")
        self.zenoh_transport = zenoh_transport
        self.can_transport = can_transport
        self._allowed = {
            ZENOH_TO_CAN: None if to_can_ids is None else frozenset(to_can_ids),
            CAN_TO_ZENOH: None if to_zenoh_ids is None else frozenset(to_zenoh_ids),
        }
        self._stats = {ZENOH_TO_CAN: DirectionStats(), CAN_TO_ZENOH: DirectionStats()}
        self._stand_in = stand_in
        self._silence_s = drive_silence_s
        self._poll_s = poll_s
        self._closing_ids = frozenset(closing_ids)
        self._bundle_window_s = bundle_window_s
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._overflow_base = {ZENOH_TO_CAN: 0, CAN_TO_ZENOH: 0}
        self._unmapped_base = 0
        self.failure: str | None = None
        self.last_activity: float | None = None  # monotonic time of the last frame received
        self.started_at: float | None = None

    # ---- lifecycle ---------------------------------------------------------------------
    def start(self) -> Gateway:
        """Start both forwarding threads (once)."""
        if self._threads:
            raise GatewayError("gateway already started")
        # Count only what is lost while the gateway runs.
        self._overflow_base = {
            ZENOH_TO_CAN: self.zenoh_transport.counters.dropped,
            CAN_TO_ZENOH: self.can_transport.counters.dropped,
        }
        self._unmapped_base = getattr(self.zenoh_transport, "unmapped", 0)
        self.started_at = time.monotonic()
        self._threads = [
            threading.Thread(
                target=self._forward,
                args=(ZENOH_TO_CAN, self.zenoh_transport, self.can_transport),
                name="fjr-gateway-zenoh-to-can",
                daemon=True,
            ),
            threading.Thread(
                target=self._forward,
                args=(CAN_TO_ZENOH, self.can_transport, self.zenoh_transport),
                name="fjr-gateway-can-to-zenoh",
                daemon=True,
            ),
        ]
        for thread in self._threads:
            thread.start()
        return self

    def stop(self, timeout: float = 2.0) -> bool:
        """Ask both threads to end and join them; True if both ended within ``timeout`` s."""
        self._stop.set()
        deadline = time.monotonic() + timeout
        for thread in self._threads:
            thread.join(max(0.0, deadline - time.monotonic()))
        return not any(thread.is_alive() for thread in self._threads)

    @property
    def running(self) -> bool:
        """True while both threads run (False once stopped or one has failed)."""
        return bool(self._threads) and all(thread.is_alive() for thread in self._threads)

    def __enter__(self) -> Gateway:
        return self.start()

    def __exit__(self, *exc_info: object) -> None:
        self.stop()

    # ---- counters ----------------------------------------------------------------------
    def stats(self) -> dict[str, Any]:
        """Per-direction counters: forwarded, dropped (unmapped/send_failed/overflow), errors."""
        zenoh_unmapped = getattr(self.zenoh_transport, "unmapped", 0) - self._unmapped_base
        overflow = {
            ZENOH_TO_CAN: self.zenoh_transport.counters.dropped - self._overflow_base[ZENOH_TO_CAN],
            CAN_TO_ZENOH: self.can_transport.counters.dropped - self._overflow_base[CAN_TO_ZENOH],
        }
        result: dict[str, Any] = {
            ZENOH_TO_CAN: self._stats[ZENOH_TO_CAN].as_dict(overflow[ZENOH_TO_CAN], zenoh_unmapped),
            CAN_TO_ZENOH: self._stats[CAN_TO_ZENOH].as_dict(overflow[CAN_TO_ZENOH], 0),
            "failure": self.failure,
        }
        if self._stand_in is not None:
            result["drive_token"] = {
                "declared": self._stand_in.declared,
                "declarations": self._stand_in.declared_count,
                "withdrawals": self._stand_in.withdrawn_count,
            }
        return result

    # ---- forwarding --------------------------------------------------------------------
    def _forward(self, direction: str, source: Transport, target: Transport) -> None:
        stats = self._stats[direction]
        allowed = self._allowed[direction]
        watch_drives = (
            direction == CAN_TO_ZENOH and self._stand_in is not None and self._silence_s is not None
        )
        residence = stats.residence_us
        monotonic = time.monotonic
        # CAN → Zenoh: gather a cycle's frames into one bundle; Zenoh → CAN: frames go out one by
        # one whatever they came in (CAN has no bundles), so no gathering.
        bundle_window_s = self._bundle_window_s if direction == CAN_TO_ZENOH else None
        closing_ids = self._closing_ids
        consecutive_errors = 0
        last_can_frame: float | None = None
        while not self._stop.is_set():
            try:
                frame = source.recv(self._poll_s)
            except TransportError as error:
                stats.errors += 1
                stats.last_error = str(error)
                if self._stop.is_set():
                    break
                consecutive_errors += 1
                if source.closed or consecutive_errors >= MAX_CONSECUTIVE_ERRORS:
                    self.failure = f"{direction} receive failed: {error}"
                    break
                time.sleep(self._poll_s)
                continue
            consecutive_errors = 0
            if frame is None:
                if (
                    watch_drives
                    and last_can_frame is not None
                    and monotonic() - last_can_frame > self._silence_s  # type: ignore[operator]
                ):
                    self._stand_in.withdraw()  # type: ignore[union-attr]
                continue
            # One sender's cycle travels as one send_many (one bundle on Zenoh): take what follows
            # the first frame until a cycle-closing frame (Sync) or a short silence.
            batch = [frame]
            if bundle_window_s is not None:
                while batch[-1].arbitration_id not in closing_ids and len(batch) < MAX_BATCH:
                    try:
                        more = source.recv(bundle_window_s)
                    except TransportError:
                        break  # the next loop turn receives again and counts it
                    if more is None:
                        break
                    batch.append(more)
            arrival = batch[0].timestamp or monotonic()
            self.last_activity = batch[-1].timestamp or monotonic()
            if watch_drives:
                last_can_frame = self.last_activity
                if not self._stand_in.declared:  # type: ignore[union-attr]
                    self._stand_in.declare()  # type: ignore[union-attr]
            if allowed is not None:
                kept = [f for f in batch if f.arbitration_id in allowed]
                stats.unmapped += len(batch) - len(kept)
                batch = kept
            if not batch:
                continue
            try:
                target.send_many(batch)
            except TransportError as error:
                stats.send_failed += len(batch)
                stats.errors += 1
                stats.last_error = str(error)
                if target.closed and not self._stop.is_set():
                    self.failure = f"{direction} send failed: {error}"
                    break
                continue
            stats.forwarded += len(batch)
            sent_at = monotonic()
            residence.extend((sent_at - (f.timestamp or arrival)) * 1e6 for f in batch)


# ---- run_gateway ---------------------------------------------------------------------------
def gateway_ids(scenario: Scenario) -> tuple[list[int], list[int]]:
    """(ids forwarded Zenoh → CAN, ids forwarded CAN → Zenoh) for the scenario's nodes."""
    return profile_receive_ids(scenario, ROLE_DRIVE), profile_receive_ids(scenario, ROLE_CONTROLLER)


def _closing_ids(scenario: Scenario) -> list[int]:
    """The frames that end a drive cycle on CAN (the fjr protocol's Sync; the profile says)."""
    return list(get_profile(scenario.drive.profile).closing_ids(scenario))


def _endpoints(value: Sequence[str] | str | None) -> list[str]:
    if value is None:
        return []
    return [value] if isinstance(value, str) else list(value)


def run_gateway(
    scenario: Scenario,
    *,
    out_dir: str | Path,
    can_kind: str = "virtual",
    can_channel: str | None = None,
    can_options: dict[str, Any] | None = None,
    zenoh_listen: Sequence[str] | str | None = None,
    zenoh_connect: Sequence[str] | str | None = None,
    zenoh_mode: str | None = None,
    zenoh_options: dict[str, Any] | None = None,
    stop_event: threading.Event | None = None,
    duration_s: float | None = None,
    idle_timeout_s: float | None = None,
    drive_silence_s: float | None = 2.0,
    ready: Any = None,
    drives_on: str = "can",
) -> int:
    """Run a gateway for ``scenario``'s robot and nodes until stopped; write ``out_dir/gateway.json``.

    Zenoh side: ``scenario.transport.zenoh`` (robot, mode) with the endpoints given here; with
    neither ``zenoh_listen`` nor ``zenoh_connect``, the scenario's ``listen`` (peer mode: the gateway
    stands where the drive emulator would) or ``connect`` (client mode), else a free
    ``tcp/127.0.0.1`` port. CAN side: python-can ``can_kind``/``can_channel`` with kernel/driver
    filters for the drives' ids (``fd`` from the scenario's feedback layout).

    Ends when ``stop_event`` is set (exit 130), after ``duration_s`` (0), after ``idle_timeout_s``
    without any frame once traffic has flowed (0; 3 if nothing ever arrived), or when a direction
    fails (3). ``ready(info)`` is called once both sides are open. Exit 2 if a side cannot be opened.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    zenoh_spec = scenario.transport.zenoh
    mode = zenoh_mode or zenoh_spec.mode
    listen = _endpoints(zenoh_listen)
    connect = _endpoints(zenoh_connect)
    if not listen and not connect:
        if mode == "client":
            connect = list(zenoh_spec.connect or [])
        else:
            listen = list(zenoh_spec.listen or []) or [f"{zenoh_spec.scheme}/127.0.0.1:{free_tcp_port()}"]
    if drives_on not in ("can", "zenoh"):
        raise ValueError(f"drives_on: expected 'can' or 'zenoh', found {drives_on!r}")
    to_can_ids, to_zenoh_ids = gateway_ids(scenario)
    stand_in_role, closing = ROLE_DRIVE, _closing_ids(scenario)
    if drives_on == "zenoh":
        # The master on CAN, the drives on Zenoh: each direction carries the other side's frames;
        # the gateway stands in for the master, and a master's cycle ends by a short silence.
        to_can_ids, to_zenoh_ids = to_zenoh_ids, to_can_ids
        stand_in_role, closing = ROLE_CONTROLLER, []
    report: dict[str, Any] = {
        "role": ROLE_GATEWAY,
        "pid": os.getpid(),
        "robot": zenoh_spec.robot,
        "node_ids": scenario.drive.node_ids,
        "zenoh": {"mode": mode, "listen": listen, "connect": connect},
        "can": {"interface": can_kind, "channel": can_channel, "fd": scenario.drive.fd},
        "forwarded_ids": {ZENOH_TO_CAN: to_can_ids, CAN_TO_ZENOH: to_zenoh_ids},
        "drives_on": drives_on,
    }
    code, reason = EXIT_OK, "completed"
    gateway: Gateway | None = None
    stand_in: LivelinessStandIn | None = None
    transports: list[Transport] = []
    started = time.monotonic()
    try:
        try:
            options: dict[str, Any] = {
                "role": ROLE_GATEWAY,
                "mode": mode,
                "key_map": key_map_for(scenario),
                "receive_ids": to_can_ids,
                "listen": listen,
                "connect": connect,
            }
            options.update(zenoh_options or {})
            # TLS and the access policy: the gateway speaks for the side it stands in front of.
            side = ROLE_CONTROLLER if drives_on == "zenoh" else ROLE_DRIVE
            options = secure_zenoh_options(scenario, ROLE_GATEWAY, side, list(connect or []), options)
            zenoh_side = open_transport("zenoh", zenoh_spec.robot, **options)
            transports.append(zenoh_side)
            can_side = open_transport(
                can_kind,
                can_channel,
                **{"fd": scenario.drive.fd, "receive_ids": to_zenoh_ids, **(can_options or {})},
            )
            transports.append(can_side)
        except TransportError as error:
            raise _AbortError(EXIT_CONFIG, str(error)) from None
        stand_in = LivelinessStandIn(zenoh_side, stand_in_role)
        stand_in.declare()
        gateway = Gateway(
            zenoh_side,
            can_side,
            to_can_ids=to_can_ids,
            to_zenoh_ids=to_zenoh_ids,
            stand_in=stand_in,
            drive_silence_s=drive_silence_s,
            closing_ids=closing,
        ).start()
        if ready is not None:
            ready({"zenoh_listen": listen, "zenoh_connect": connect, "can": report["can"]})
        code, reason = _supervise(gateway, stop_event, duration_s, idle_timeout_s)
    except _AbortError as abort:
        code, reason = abort.code, abort.reason
    except KeyboardInterrupt:
        code, reason = EXIT_INTERRUPTED, "interrupted"
    finally:
        if gateway is not None:
            if not gateway.stop(timeout=2.0):
                report["threads_still_running"] = True
            report.update(gateway.stats())
        if stand_in is not None:
            stand_in.withdraw()
        for transport in reversed(transports):
            with contextlib.suppress(Exception):
                counters = transport.counters
                report.setdefault("transport_counters", {})[transport.kind] = {
                    "sent": counters.sent,
                    "received": counters.received,
                    "dropped": counters.dropped,
                }
            transport.close()
        report["wall_s"] = time.monotonic() - started
        report["exit_code"] = code
        report["reason"] = reason
        write_json(out / "gateway.json", report)
    return code


class _AbortError(Exception):
    def __init__(self, code: int, reason: str) -> None:
        super().__init__(reason)
        self.code = code
        self.reason = reason


def _supervise(
    gateway: Gateway,
    stop_event: threading.Event | None,
    duration_s: float | None,
    idle_timeout_s: float | None,
) -> tuple[int, str]:
    stop = stop_event or threading.Event()
    started = time.monotonic()
    while not stop.wait(0.05):
        now = time.monotonic()
        if gateway.failure is not None:
            return EXIT_PEER_LOST, gateway.failure
        if duration_s is not None and now - started >= duration_s:
            return EXIT_OK, f"duration of {duration_s:g} s elapsed"
        if idle_timeout_s is not None:
            last = gateway.last_activity
            if last is None and now - started >= idle_timeout_s:
                return EXIT_PEER_LOST, f"no frame in either direction within {idle_timeout_s:g} s"
            if last is not None and now - last >= idle_timeout_s:
                forwarded = sum(gateway.stats()[d]["forwarded"] for d in (ZENOH_TO_CAN, CAN_TO_ZENOH))
                return EXIT_OK, f"idle for {idle_timeout_s:g} s after {forwarded} frames forwarded"
    return EXIT_INTERRUPTED, "interrupted"


# ---- command line --------------------------------------------------------------------------
def add_gateway_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "scenario", help="scenario TOML or resolved scenario.json (robot, node ids, feedback layout)"
    )
    parser.add_argument(
        "--can-interface", default="virtual", help="python-can interface of the drive side (default: virtual)"
    )
    parser.add_argument("--can-channel", help="python-can channel, e.g. can0, vcan0 or a multicast group")
    parser.add_argument(
        "--zenoh-listen", action="append", metavar="ENDPOINT", help="Zenoh endpoint to listen on (repeatable)"
    )
    parser.add_argument(
        "--zenoh-connect",
        action="append",
        metavar="ENDPOINT",
        help="Zenoh endpoint to connect to (repeatable)",
    )
    parser.add_argument(
        "--zenoh-mode", choices=("peer", "client"), help="Zenoh session mode (default: scenario)"
    )
    parser.add_argument("--out", default=".", help="folder for gateway.json (default: .)")
    parser.add_argument("--duration", type=float, metavar="S", help="stop after S wall-clock seconds")
    parser.add_argument(
        "--idle-timeout",
        type=float,
        metavar="S",
        help="stop after S s without frames (once traffic has flowed)",
    )
    parser.add_argument(
        "--drives-on",
        choices=("can", "zenoh"),
        default="can",
        help="where the drives are: on the CAN bus, the controller on Zenoh (default); or on Zenoh "
        "(fjr drive), a master on the CAN bus",
    )
    parser.add_argument(
        "--drive-silence",
        type=float,
        default=2.0,
        metavar="S",
        help="withdraw the 'drive' liveliness token after S s without CAN frames (0: never; default 2)",
    )


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``fjr gateway`` to the ``fjr`` command line."""
    parser = subparsers.add_parser(
        "gateway",
        help="forward drive-protocol frames between Zenoh (controller) and a CAN bus (drives)",
        description="Zenoh <-> CAN gateway: the controller's frames from Zenoh onto the CAN bus, the drives' "
        "frames from the bus onto Zenoh, 1:1 (same ids, same bytes). Writes gateway.json into --out.",
        epilog="exit codes: 0 duration/idle end; 2 bad input or a side cannot be opened; 3 no traffic or a "
        "side failed; 130 interrupted (SIGINT/SIGTERM).",
    )
    add_gateway_arguments(parser)
    parser.set_defaults(handler=cmd_gateway)


def cmd_gateway(args: argparse.Namespace) -> int:
    """Handler of ``fjr gateway`` / ``python -m bridge.hosts.gateway``."""
    for name in ("duration", "idle_timeout", "drive_silence"):
        value = getattr(args, name)
        if value is not None and value < 0:
            print(
                f"fjr gateway: error: --{name.replace('_', '-')} must be >= 0, got {value}", file=sys.stderr
            )
            return EXIT_CONFIG
    try:
        scenario = load_any(args.scenario)
    except ScenarioError as error:
        print(f"fjr gateway: error: {error}", file=sys.stderr)
        return EXIT_CONFIG
    stop = threading.Event()
    if threading.current_thread() is threading.main_thread():
        for signum in (signal.SIGINT, signal.SIGTERM):
            signal.signal(signum, lambda _signum, _frame: stop.set())

    def announce(info: dict[str, Any]) -> None:
        print(json.dumps({"ready": True, **info}), flush=True)

    code = run_gateway(
        scenario,
        out_dir=args.out,
        can_kind=args.can_interface,
        can_channel=args.can_channel,
        zenoh_listen=args.zenoh_listen,
        zenoh_connect=args.zenoh_connect,
        zenoh_mode=args.zenoh_mode,
        stop_event=stop,
        duration_s=args.duration,
        idle_timeout_s=args.idle_timeout,
        drive_silence_s=args.drive_silence or None,
        ready=announce,
        drives_on=args.drives_on,
    )
    if code != EXIT_OK:
        reason = read_json(Path(args.out) / "gateway.json").get("reason", "")
        print(f"fjr gateway: {reason} (exit {code})", file=sys.stderr)
    return code


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m bridge.hosts.gateway``."""
    parser = argparse.ArgumentParser(
        prog="python -m bridge.hosts.gateway", description="fjr-hil Zenoh <-> CAN gateway"
    )
    add_gateway_arguments(parser)
    return cmd_gateway(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
