"""``fjr router SCENARIO``: a Zenoh router for three machines — drives, controller, router — with the
scenario's TLS and access policy (docs/security.md, docs/zenoh.md).

The hosts connect to it as Zenoh clients (``[transport.zenoh] mode = "client"``, ``connect`` = the
router's endpoint). A client accepts no connections and forwards nothing, so the router is the one
node that forwards and the one place the access control must sit (a forwarding node without it
would let anyone through: ../shared/notes/zenoh-security.md). Multicast scouting and gossip are
off; the router listens on ``--listen`` (repeatable), else on the scenario's ``connect`` endpoints
(where its clients look for it), else ``<scheme>/127.0.0.1:7447``.

Prints one line ``{"ready": true, "listen": [...], "access_control": ...}`` once open; runs until
SIGINT / SIGTERM (exit 130) or ``--duration`` (exit 0); exit 2 for a scenario or TLS set-up that
cannot work, with one line naming the cause. Writes router.json into ``--out`` when given.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

from bridge.hosts.main import load_any
from bridge.hosts.wiring import secure_zenoh_options
from bridge.results.jsonio import write_json
from bridge.scenario import ScenarioError
from bridge.transport import TransportError

EXIT_OK, EXIT_CONFIG, EXIT_INTERRUPTED = 0, 2, 130
ROLE_ROUTER = "router"


def router_endpoints(scenario: Any, listen: list[str] | None) -> list[str]:
    zenoh = scenario.transport.zenoh
    return list(listen or zenoh.connect or [f"{zenoh.scheme}/127.0.0.1:7447"])


def run_router(
    scenario: Any,
    listen: list[str] | None = None,
    duration_s: float | None = None,
    out_dir: Path | None = None,
    stop: threading.Event | None = None,
) -> int:
    from bridge.transport.zenoh_router import ZenohRouter

    endpoints = router_endpoints(scenario, listen)
    zenoh = scenario.transport.zenoh
    for endpoint in endpoints:
        if zenoh.tls is not None and not endpoint.startswith("tls/"):
            print(
                f"fjr router: error: --listen {endpoint}: with [transport.zenoh.tls] every link is TLS",
                file=sys.stderr,
            )
            return EXIT_CONFIG
    report: dict[str, Any] = {
        "role": ROLE_ROUTER,
        "listen": endpoints,
        "access_control": zenoh.access_control,
    }
    started = time.monotonic()
    try:
        options = secure_zenoh_options(scenario, ROLE_ROUTER, None, [], {})
        router = ZenohRouter(endpoints, zenoh_options=options.get("zenoh_options"))
    except TransportError as error:
        print(f"fjr router: error: {error} (exit {EXIT_CONFIG})", file=sys.stderr)
        if out_dir is not None:
            write_json(out_dir / "router.json", {**report, "exit_code": EXIT_CONFIG, "reason": str(error)})
        return EXIT_CONFIG
    stop = stop or threading.Event()
    with router:
        print(json.dumps({"ready": True, **report}), flush=True)
        code, reason = EXIT_INTERRUPTED, "interrupted"
        while not stop.wait(0.1):
            if duration_s is not None and time.monotonic() - started >= duration_s:
                code, reason = EXIT_OK, f"duration of {duration_s:g} s elapsed"
                break
    if out_dir is not None:
        write_json(
            out_dir / "router.json",
            {**report, "exit_code": code, "reason": reason, "wall_s": time.monotonic() - started},
        )
    return code


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``fjr router`` to the ``fjr`` command line."""
    parser = subparsers.add_parser(
        "router",
        help="a Zenoh router (mTLS + access control from the scenario) for drives and controller as clients",
        description=(__doc__ or "").split("\n\n")[0],
        epilog="exit codes: 0 --duration elapsed; 2 bad scenario or TLS set-up; 130 interrupted "
        "(SIGINT/SIGTERM).",
    )
    parser.add_argument("scenario", help="scenario TOML or resolved scenario.json")
    parser.add_argument(
        "--listen", action="append", metavar="ENDPOINT",
        help="endpoint to listen on (repeatable; default: the scenario's transport.zenoh.connect)",
    )  # fmt: skip
    parser.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds")
    parser.add_argument("--out", type=Path, default=None, metavar="DIR", help="write router.json there")
    parser.set_defaults(handler=cmd_router)


def cmd_router(args: argparse.Namespace) -> int:
    if args.duration is not None and args.duration <= 0:
        print(f"fjr router: error: --duration must be > 0, got {args.duration}", file=sys.stderr)
        return EXIT_CONFIG
    try:
        scenario = load_any(args.scenario)
    except ScenarioError as error:
        print(f"fjr router: error: {error}", file=sys.stderr)
        return EXIT_CONFIG
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
    stop = threading.Event()
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda *_: stop.set())
    return run_router(scenario, args.listen, args.duration, args.out, stop)
