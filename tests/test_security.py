"""Zenoh over mutual TLS with access control (docs/security.md): the certificates of ``fjr certs``
read back by ``cryptography`` and ``openssl``, the start-up refusals of a host whose TLS cannot
work, and the paper scenario through ``fjr router`` with intruders written here in zenoh-python.

Everything on 127.0.0.1 with real processes and real Zenoh sessions: ``fjr router`` and ``fjr run``
(the drive and controller hosts as Zenoh clients of the router), the intruders each in a process of
their own.
"""

from __future__ import annotations

import datetime
import json
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from bridge_util import STATE_COLUMNS, paper, plant_columns

from bridge.run import run_scenario
from bridge.scenario import ScenarioError
from bridge.security import certs
from bridge.security.tls import TlsFiles, TlsSetupError, check_files
from bridge.transport import TransportError, free_tcp_port

REPO = Path(__file__).resolve().parents[1]
FJR = [sys.executable, "-m", "bridge.cli"]


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("lab")
    certs.init(folder, hosts=["192.0.2.7", "robot.lab"])
    return folder


@pytest.fixture(scope="module")
def other_lab(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("other")
    certs.init(folder)  # another CA, the same names: what an intruder can make
    return folder


# ---- the certificates -----------------------------------------------------------------------------
def test_certs_init_writes_a_ca_and_one_certificate_per_role_that_openssl_verifies(lab: Path) -> None:
    from cryptography import x509
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    assert (lab / "ca.pem").is_file()
    for role in ("controller", "drive", "gateway", "router", "viewer"):
        certificate = x509.load_pem_x509_certificate((lab / f"{role}.pem").read_bytes())
        assert certificate.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == role
        names = certificate.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert [str(ip) for ip in names.get_values_for_type(x509.IPAddress)] == ["127.0.0.1", "192.0.2.7"]
        assert names.get_values_for_type(x509.DNSName) == ["localhost", "robot.lab"]
        usage = certificate.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        assert set(usage) == {ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH}
        assert (lab / f"{role}.key").stat().st_mode & 0o077 == 0  # the key: its owner's only
        if shutil.which("openssl"):
            verified = subprocess.run(
                ["openssl", "verify", "-CAfile", str(lab / "ca.pem"), str(lab / f"{role}.pem")],
                capture_output=True, text=True, check=False,
            )  # fmt: skip
            assert verified.stdout.strip().endswith(": OK"), verified.stdout + verified.stderr
    with pytest.raises(certs.CertificateError, match=r"already holds ca\.pem"):
        certs.init(lab)


def _expired(lab: Path, folder: Path) -> TlsFiles:
    # Signed here with the CA's key by cryptography directly: valid for a day, ten days ago.
    ca_key, ca_certificate = certs.load_ca(lab)
    key, certificate = certs.sign(
        ca_key, ca_certificate, "controller", ["127.0.0.1"], days=1,
        not_before=datetime.datetime.now(datetime.UTC) - datetime.timedelta(days=10),
    )  # fmt: skip
    from cryptography.hazmat.primitives import serialization

    (folder / "old.pem").write_bytes(certificate.public_bytes(serialization.Encoding.PEM))  # type: ignore[attr-defined]
    (folder / "old.key").write_bytes(
        key.private_bytes(  # type: ignore[attr-defined]
            serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
        )
    )
    return TlsFiles(lab / "ca.pem", folder / "old.pem", folder / "old.key", "controller")


def test_a_host_s_own_files_that_cannot_work_are_named_with_the_cause(
    lab: Path, other_lab: Path, tmp_path: Path
) -> None:
    good = TlsFiles(lab / "ca.pem", lab / "drive.pem", lab / "drive.key", "drive")
    assert check_files(good) == "drive"
    cases = [
        (
            TlsFiles(lab / "ca.pem", other_lab / "drive.pem", other_lab / "drive.key", "drive"),
            "not signed by the CA",
        ),
        (
            TlsFiles(lab / "ca.pem", lab / "drive.pem", lab / "controller.key", "drive"),
            "not the private key of",
        ),
        (
            TlsFiles(lab / "ca.pem", lab / "nobody.pem", lab / "drive.key", "drive"),
            "nobody.pem: certificate not found",
        ),
        (_expired(lab, tmp_path), "old.pem: certificate expired on"),
    ]
    for files, message in cases:
        with pytest.raises(TlsSetupError, match=message):
            check_files(files)


def test_the_scenario_refuses_tls_endpoints_without_tls_and_tcp_endpoints_with_it(lab: Path) -> None:
    with pytest.raises(ScenarioError, match=r"every link is TLS, write it tls/127\.0\.0\.1:7000"):
        paper(0.1, **{"transport.zenoh.tls.dir": str(lab), "transport.zenoh.listen": ["tcp/127.0.0.1:7000"]})
    with pytest.raises(ScenarioError, match=r"is a TLS endpoint: set \[transport.zenoh.tls\]"):
        paper(0.1, **{"transport.zenoh.listen": ["tls/127.0.0.1:7000"]})
    with pytest.raises(ScenarioError, match="needs dir, or ca, cert and key"):
        paper(0.1, **{"transport.zenoh.tls.ca": str(lab / "ca.pem")})


# ---- start-up against a TLS listener: one line naming the endpoint and the cause -------------------
@pytest.mark.slow
def test_a_host_whose_tls_cannot_work_fails_at_start_up_in_one_line(
    lab: Path, other_lab: Path, tmp_path: Path
) -> None:
    from bridge.hosts.wiring import ROLE_CONTROLLER, ROLE_DRIVE, open_for_role

    endpoint = f"tls/127.0.0.1:{free_tcp_port()}"
    secured = paper(0.1, **{"transport.zenoh.tls.dir": str(lab), "transport.zenoh.listen": [endpoint]})
    drive = open_for_role(secured, ROLE_DRIVE)  # a real listener, with the lab's CA
    try:
        foreign = secured.with_overrides(**{"transport.zenoh.tls.dir": str(other_lab)})
        with pytest.raises(
            TransportError, match=f"zenoh endpoint {re.escape(endpoint)}: its certificate is not signed by"
        ):
            open_for_role(foreign, ROLE_CONTROLLER)
        # Our CA, but a certificate from another CA (the names match): the listener refuses it.
        expired_dir = tmp_path / "intruder"
        expired_dir.mkdir()
        for name in ("controller.pem", "controller.key"):
            shutil.copy(other_lab / name, expired_dir / name)
        shutil.copy(lab / "ca.pem", expired_dir / "ca.pem")
        refused = secured.with_overrides(**{"transport.zenoh.tls.dir": str(expired_dir)})
        with pytest.raises(TransportError, match=r"controller.pem: not signed by the CA"):
            open_for_role(refused, ROLE_CONTROLLER)  # (our own check finds it before the peer would)
        # A viewer's certificate where a controller's is needed: the policy would deny it all.
        viewer = secured.with_overrides(
            **{
                "transport.zenoh.tls.cert": str(lab / "viewer.pem"),
                "transport.zenoh.tls.key": str(lab / "viewer.key"),
            }
        )
        with pytest.raises(TransportError, match=r"names 'viewer', which .* lets do 'viewer'"):
            open_for_role(viewer, ROLE_CONTROLLER)
        # Plain TCP against the TLS listener, through the command line: exit 2, one line.
        plain = tmp_path / "plain.toml"
        plain.write_text(f'[transport.zenoh]\nconnect = ["tcp/{endpoint.split("/", 1)[1]}"]\n')
        started = time.monotonic()
        result = subprocess.run(
            [*FJR, "controller", str(plain), "--out", str(tmp_path / "c")],
            capture_output=True, text=True, timeout=60, cwd=REPO,
        )  # fmt: skip
        assert result.returncode == 2, result.stderr
        lines = result.stderr.strip().splitlines()
        assert (
            len(lines) == 1 and "its listener speaks TLS" in lines[0] and endpoint.split("/")[1] in lines[0]
        )
        assert time.monotonic() - started < 20  # not the start-up timeout's silent wait
    finally:
        drive.close()


# ---- the policy at the router, in one process --------------------------------------------------
@pytest.mark.parametrize(("viewer", "feedback_seen"), [("viewer", True), ("none", False)])
def test_a_viewer_receives_feedback_only_if_the_policy_lets_it(
    lab: Path, viewer: str, feedback_seen: bool
) -> None:
    # fjr router's session (ZenohRouter with the compiled policy) and the drive host's transport
    # as a client; the viewer a bare zenoh-python client with the viewer's certificate.
    import zenoh

    from bridge.hosts.wiring import ROLE_DRIVE, open_for_role, secure_zenoh_options
    from bridge.transport import Frame
    from bridge.transport.zenoh_router import ZenohRouter

    endpoint = f"tls/127.0.0.1:{free_tcp_port()}"
    scenario = paper(
        0.1,
        **{
            "transport.zenoh.tls.dir": str(lab),
            "transport.zenoh.mode": "client",
            "transport.zenoh.connect": [endpoint],
            "transport.zenoh.access.subjects": {
                "controller": "controller",
                "drive": "drive",
                "viewer": viewer,
            },
        },
    )
    router = ZenohRouter(
        [endpoint], zenoh_options=secure_zenoh_options(scenario, "router", None, [], {})["zenoh_options"]
    )
    drive = open_for_role(scenario, ROLE_DRIVE)
    config = zenoh.Config()
    for key, value in {
        "mode": "client",
        "connect/endpoints": [endpoint],
        "scouting/multicast/enabled": False,
        "transport/link/protocols": ["tls"],
        "transport/link/tls/root_ca_certificate": str(lab / "ca.pem"),
        "transport/link/tls/connect_certificate": str(lab / "viewer.pem"),
        "transport/link/tls/connect_private_key": str(lab / "viewer.key"),
        "transport/link/tls/enable_mtls": True,
    }.items():
        config.insert_json5(key, json.dumps(value))
    session = zenoh.open(config)
    seen: list[str] = []
    session.declare_subscriber("fjr/fjr/**", lambda sample: seen.append(str(sample.key_expr)))
    try:
        time.sleep(0.5)
        for _ in range(20):
            drive.send(Frame(0x501, bytes(8)))  # feedback_compact, node 1
            drive.send_many([Frame(0x080, bytes(1)), Frame(0x502, bytes(8))])
            time.sleep(0.01)
        time.sleep(0.5)
    finally:
        session.close()
        drive.close()
        router.close()
    # 20 per-key samples and 20 bundles (one sample each).
    assert (len(seen) == 40) if feedback_seen else (seen == []), seen[:5]


# ---- three parties over a router, and intruders --------------------------------------------------
INTRUDERS = ("no-tls", "other-ca", "viewer", "drive-cert")


def intrude(case: str, endpoint: str, lab: str, other_lab: str, seconds: float) -> dict:
    """(child) An intruder with zenoh-python: connect to the router as ``case`` says, subscribe to
    the feedback, and put 1000 torque commands a key (valid ones: the E2E CRC computed, counters
    swept; with the drive's certificate, forged copies of the commands it sees), per key and in
    bundles; report what it could do."""
    import zenoh

    from bridge.protocol.codec import DriveCodec
    from bridge.transport import Frame
    from bridge.transport.bundle import pack_bundle, unpack_bundle

    robot = "fjr/fjr"
    config = zenoh.Config()
    inserts: dict = {
        "mode": "client",
        "connect/endpoints": [endpoint if case != "no-tls" else "tcp/" + endpoint.split("/", 1)[1]],
        "scouting/multicast/enabled": False,
        "connect/timeout_ms": 3000,
    }
    folder, role = {
        "other-ca": (other_lab, "controller"),
        "viewer": (lab, "viewer"),
        "drive-cert": (lab, "drive"),
    }.get(case, (lab, "controller"))
    if case != "no-tls":
        inserts.update(
            {
                "transport/link/protocols": ["tls"],
                "transport/link/tls/root_ca_certificate": f"{lab}/ca.pem",
                "transport/link/tls/connect_certificate": f"{folder}/{role}.pem",
                "transport/link/tls/connect_private_key": f"{folder}/{role}.key",
                "transport/link/tls/enable_mtls": True,
            }
        )
    for key, value in inserts.items():
        config.insert_json5(key, json.dumps(value))
    try:
        session = zenoh.open(config)
    except Exception as error:  # client mode: refused at connect
        return {"case": case, "connected": False, "error": str(error)[:200]}
    received = {"feedback": 0, "commands": 0}
    codec = DriveCodec()
    forged: list = []

    def on_sample(sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        if "torque_command" in key or key.endswith("bundle/controller"):
            received["commands"] += 1
            if case != "drive-cert":
                return
            if key.endswith("bundle/controller"):  # the controller's cycle: its commands inside
                for frame in unpack_bundle(sample.payload.to_bytes()):
                    if frame.arbitration_id in (0x101, 0x102):
                        forged.append((f"{robot}/n{frame.arbitration_id - 0x100}/torque_command", frame.data))
            else:
                forged.append((key, sample.payload.to_bytes()))
        elif "/alive/" not in key:
            received["feedback"] += 1

    # Remote samples only: its own puts would otherwise come back to it (and be forged again).
    subscriber = session.declare_subscriber(f"{robot}/**", on_sample, allowed_origin=zenoh.Locality.REMOTE)
    seen_drive = []
    tokens = session.liveliness().declare_subscriber(
        f"{robot}/alive/*", lambda s: seen_drive.append(str(s.key_expr)), history=True
    )
    deadline = time.monotonic() + 20
    while not any(k.endswith("/drive") for k in seen_drive) and time.monotonic() < deadline:
        time.sleep(0.01)
    puts = 0
    end = time.monotonic() + seconds
    for k in range(1000):
        pairs = [codec.encode_torque_command_values(node, 40.0, True, k % 15) for node in (1, 2)]
        frames = [Frame(can_id, data) for can_id, data in pairs]
        for node, frame in zip((1, 2), frames, strict=True):
            session.put(f"{robot}/n{node}/torque_command", frame.data)
        session.put(f"{robot}/bundle/controller", pack_bundle(frames))
        session.put(f"{robot}/bundle/drive", pack_bundle(frames))  # a key the drive-side may use
        puts += 4
        while forged:  # the drive's certificate sees the commands: replay them, altered, at once
            key, data = forged.pop()
            node = int(key.split("/n")[-1].split("/")[0])
            counter = codec.decode(0x100 + node, data).counter
            session.put(key, codec.encode_torque_command_values(node, -40.0, True, counter)[1])
            puts += 1
        time.sleep(max(0.0, (end - time.monotonic()) / (1000 - k)))
    time.sleep(0.2)
    subscriber.undeclare()
    tokens.undeclare()
    session.close()
    return {"case": case, "connected": True, "puts": puts, "saw_drive": bool(seen_drive), **received}


def _secured(lab: Path, endpoint: str, duration_s: float) -> object:
    return paper(
        duration_s,
        **{
            "transport.zenoh.tls.dir": str(lab),
            "transport.zenoh.mode": "client",
            "transport.zenoh.connect": [endpoint],
        },
    )


@pytest.mark.slow
def test_the_paper_scenario_over_the_router_with_mtls_and_acl_equals_the_in_process_loop_intruders_or_not(
    lab: Path, other_lab: Path, tmp_path: Path
) -> None:
    endpoint = f"tls/127.0.0.1:{free_tcp_port()}"
    scenario = _secured(lab, endpoint, 6.0)
    scenario_file = tmp_path / "secured.json"
    scenario_file.write_text(scenario.model_dump_json())
    router = subprocess.Popen(
        [*FJR, "router", str(scenario_file), "--out", str(tmp_path / "router")],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO,
    )  # fmt: skip
    try:
        ready = json.loads(router.stdout.readline())  # type: ignore[union-attr]
        assert ready["ready"] and ready["listen"] == [endpoint] and ready["access_control"] is True
        quiet = run_scenario(scenario, tmp_path / "quiet", show_progress=False)
        intruders = [
            subprocess.Popen(
                [sys.executable, __file__, "intrude", case, endpoint, str(lab), str(other_lab), "2.0"],
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
                cwd=REPO,
            )
            for case in INTRUDERS
        ]
        attacked = run_scenario(scenario, tmp_path / "attacked", show_progress=False)
        reports = {}
        for case, process in zip(INTRUDERS, intruders, strict=True):
            out, err = process.communicate(timeout=120)
            assert process.returncode == 0, err[-2000:]
            reports[case] = json.loads(out.strip().splitlines()[-1])
    finally:
        router.terminate()
        router.communicate(timeout=30)
    alone = run_scenario(
        paper(6.0, **{"transport.kind": "inprocess"}), tmp_path / "alone", show_progress=False
    )
    for outcome in (quiet, attacked, alone):
        assert outcome.exit_code == 0, outcome.message
    # Bit for bit: over the router with mTLS + ACL, attacked or not, as in one process.
    reference = plant_columns(tmp_path / "alone" / "plant.csv")
    for run in ("quiet", "attacked"):
        plant = plant_columns(tmp_path / run / "plant.csv")
        for name in (*STATE_COLUMNS, "tau_cmd[1]", "tau_cmd[2]"):
            np.testing.assert_array_equal(plant[name], reference[name], err_msg=f"{run}: {name}")
    # The same run without the intruders and with them: identical records (but the wall clock).
    quiet_plant, attacked_plant = (
        plant_columns(tmp_path / run / "plant.csv") for run in ("quiet", "attacked")
    )
    assert set(quiet_plant) == set(attacked_plant)
    for name in sorted(set(quiet_plant) - {"wall_s"}):
        np.testing.assert_array_equal(quiet_plant[name], attacked_plant[name], err_msg=name)
    # From the drive's own record: every command it received is one the controller sent.
    for outcome in (quiet, attacked):
        commands = outcome.summary["frames"]["command"]
        assert commands["received"] == commands["sent"] == 2 * 6000, commands
        assert outcome.summary["commands_rejected"] == 0
    # What each intruder could do: (a)/(b) refused at connect; (c) a viewer receives feedback, and
    # no command; (d) the drive's certificate sees the commands, and commands nothing (above).
    assert not reports["no-tls"]["connected"] and not reports["other-ca"]["connected"], reports
    viewer, drive_cert = reports["viewer"], reports["drive-cert"]
    assert viewer["connected"] and viewer["saw_drive"] and viewer["puts"] == 4000
    assert viewer["feedback"] > 1000 and viewer["commands"] == 0, viewer
    assert drive_cert["connected"] and drive_cert["puts"] > 4000 and drive_cert["feedback"] == 0, drive_cert
    print(json.dumps(reports))


if __name__ == "__main__":
    import faulthandler
    import os
    import traceback

    assert sys.argv[1] == "intrude"
    faulthandler.dump_traceback_later(60, exit=True)  # a hung intruder says where
    try:
        report = intrude(sys.argv[2], sys.argv[3], sys.argv[4], sys.argv[5], float(sys.argv[6]))
        print(json.dumps(report), flush=True)
    except BaseException:
        traceback.print_exc()
        sys.stderr.flush()
        os._exit(1)  # zenoh's runtime threads would keep a failed child alive
    os._exit(0)
