"""``fjr certs init|issue`` and ``fjr security show``: the command line of bridge.security."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

EXIT_CONFIG = 2


def register(subparsers: argparse._SubParsersAction) -> None:
    certs = subparsers.add_parser(
        "certs",
        help="a lab CA and one certificate per role for Zenoh's mutual TLS (a convenience, not a PKI)",
        description="Write a certificate authority and the certificates Zenoh's mutual TLS needs "
        "(docs/security.md). A convenience for a lab without a PKI: one CA key on disk, no revocation.",
    )
    commands = certs.add_subparsers(dest="certs_command", required=True, metavar="SUBCOMMAND")
    init = commands.add_parser(
        "init",
        help="DIR/ca.pem (+ ca.key) and DIR/<role>.pem + .key for controller, drive, gateway, router, viewer",
        description="A new CA (DIR/ca.pem, DIR/ca.key: keep ca.key off the robot's machines) and, for "
        "each role controller, drive, gateway, router and viewer, DIR/<role>.pem and DIR/<role>.key "
        "(ECDSA P-256, common name = the role, SANs for 127.0.0.1, localhost and --hosts; TLS client "
        "and server use).",
        epilog="exit codes: 0 written; 2 bad input or DIR already holds a set (--force replaces it).",
    )
    init.add_argument("dir", type=Path, help="folder to write into (created if missing)")
    init.add_argument(
        "--hosts", default="", metavar="H,…", help="more SANs: host names or IP addresses, comma-separated"
    )
    init.add_argument("--days", type=int, default=365, help="validity of every certificate (default 365)")
    init.add_argument("--force", action="store_true", help="replace an existing set (its keys are lost)")
    init.set_defaults(handler=_cmd_certs_init)
    issue = commands.add_parser(
        "issue",
        help="one more certificate signed by DIR's CA (a new name, or a renewal: rotation)",
        description="DIR/<NAME>.pem + DIR/<NAME>.key signed by DIR/ca.key: a machine's own name for "
        "the access policy, or a role's certificate renewed (docs/security.md: rotation).",
        epilog="exit codes: 0 written; 2 bad input or no CA in DIR.",
    )
    issue.add_argument("dir", type=Path, help="folder holding ca.pem and ca.key")
    issue.add_argument("name", help="common name: the subject the access policy names")
    issue.add_argument("--hosts", default="", metavar="H,…", help="more SANs, comma-separated")
    issue.add_argument("--days", type=int, default=365, help="validity (default 365)")
    issue.set_defaults(handler=_cmd_certs_issue)

    security = subparsers.add_parser(
        "security",
        help="show a scenario's access policy (who may put or receive on each key)",
        description="The access policy a scenario compiles to Zenoh's access control (docs/security.md).",
    )
    security_commands = security.add_subparsers(dest="security_command", required=True, metavar="SUBCOMMAND")
    show = security_commands.add_parser(
        "show",
        help="the policy as a table: subject × key × put / receive",
        description="Print the scenario's policy: for every key, what travels there and which subjects "
        "(certificate common names) may put on it or receive it; then the TLS files each role uses. "
        "--json prints Zenoh's access_control section as compiled.",
        epilog="exit codes: 0 shown; 2 bad scenario.",
    )
    show.add_argument("scenario", help="scenario TOML (or a bundled name) or a resolved scenario.json")
    show.add_argument("--json", action="store_true", help="print Zenoh's access_control JSON instead")
    show.set_defaults(handler=_cmd_security_show)


def _hosts(value: str) -> list[str]:
    return [host.strip() for host in value.split(",") if host.strip()]


def _cmd_certs_init(args: argparse.Namespace) -> int:
    from bridge.security.certs import CertificateError, init

    try:
        written = init(args.dir, _hosts(args.hosts), args.days, args.force)
    except CertificateError as error:
        print(f"fjr certs init: error: {error}", file=sys.stderr)
        return EXIT_CONFIG
    print(f"wrote {len(written.files)} files to {written.directory} (SANs: {', '.join(written.hosts)}; "
          f"valid until {written.not_after:%Y-%m-%d} UTC)")  # fmt: skip
    for path in written.files:
        print(f"  {path.name}")
    print("keep ca.key off the robot's machines; scenario: [transport.zenoh.tls] dir = "
          f'"{written.directory.absolute()}"')  # fmt: skip
    return 0


def _cmd_certs_issue(args: argparse.Namespace) -> int:
    from bridge.security.certs import CertificateError, issue

    try:
        written = issue(args.dir, args.name, _hosts(args.hosts), args.days)
    except CertificateError as error:
        print(f"fjr certs issue: error: {error}", file=sys.stderr)
        return EXIT_CONFIG
    names = ", ".join(path.name for path in written.files)
    print(f"wrote {names} to {written.directory} (valid until {written.not_after:%Y-%m-%d} UTC)")
    return 0


def _cmd_security_show(args: argparse.Namespace) -> int:
    import json

    from rich.console import Console
    from rich.table import Table

    from bridge.hosts.main import load_any
    from bridge.scenario import ScenarioError
    from bridge.security.policy import access_control, policy_rows
    from bridge.security.tls import tls_files

    try:
        scenario = load_any(args.scenario)
    except ScenarioError as error:
        print(f"fjr security show: error: {error}", file=sys.stderr)
        return EXIT_CONFIG
    zenoh = scenario.transport.zenoh
    if args.json:
        print(json.dumps(access_control(scenario), indent=2))
        return 0
    console = Console(width=160)
    state = (
        "on (default deny)"
        if zenoh.access_control
        else "off: anyone who reaches an endpoint may put anything"
    )
    console.print(f"robot {zenoh.robot}, profile {scenario.drive.profile}; TLS "
                  f"{'on (mutual)' if zenoh.tls else 'off'}; access control {state}")  # fmt: skip
    subjects = dict(zenoh.access.subjects)
    table = Table("subject (certificate CN)", "may")
    for name, permission in sorted(subjects.items()):
        table.add_row(name, permission)
    table.add_row("anyone else", "none")
    console.print(table)
    names = sorted(n for n, p in subjects.items() if p != "none")
    keys = Table("key", "carries", *names)
    for row in policy_rows(scenario):
        cells = []
        for name in names:
            put = name in row.put or (row.put == ("<name> itself",))
            cells.append(
                "/".join(word for word, yes in (("put", put), ("receive", name in row.receive)) if yes) or "—"
            )
        keys.add_row(row.key, row.what, *cells)
    console.print(keys)
    if zenoh.tls is not None:
        files = Table("role", "CA", "certificate", "key")
        for role in ("controller", "drive", "gateway", "router", "viewer"):
            chosen = tls_files(zenoh.tls, role)
            files.add_row(role, str(chosen.ca), str(chosen.cert), str(chosen.key))
        console.print(files)
    if not zenoh.access_control:
        console.print("(the table is what the policy would allow once [transport.zenoh.tls] is set)")
    return 0
