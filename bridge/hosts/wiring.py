"""Which transport each side opens, from the scenario; the ids and Zenoh keys are its drive
profile's (bridge.protocol.profiles; the fjr protocol's in bridge/profiles/fjr/keys.py).
"""

from __future__ import annotations

from typing import Any

from bridge.protocol.profiles import get_profile
from bridge.scenario import Scenario
from bridge.transport import Transport, TransportError, open_transport

ROLE_DRIVE = "drive"
ROLE_CONTROLLER = "controller"

#: Where the drive side listens and the controller connects when the scenario names no endpoint,
#: so ``fjr drive S`` and ``fjr controller S`` started by hand meet (Zenoh's usual port, loopback
#: only; ``tls/`` with [transport.zenoh.tls]). ``fjr run`` instead gives each run a free port.
DEFAULT_ZENOH_ENDPOINT = "tcp/127.0.0.1:7447"


def default_zenoh_endpoint(scenario: Scenario) -> str:
    return f"{scenario.transport.zenoh.scheme}/127.0.0.1:7447"


def key_map_for(scenario: Scenario) -> Any:
    """The Zenoh key map of the scenario's drive profile."""
    return get_profile(scenario.drive.profile).key_map(scenario)


def profile_receive_ids(scenario: Scenario, role: str) -> list[int]:
    """The ids ``role`` listens to in the scenario's drive profile."""
    return list(get_profile(scenario.drive.profile).receive_ids(scenario, role))


def zenoh_endpoints(scenario: Scenario, role: str) -> list[str]:
    """Peer mode: the endpoints the drive listens on, or the controller connects to."""
    zenoh = scenario.transport.zenoh
    default = default_zenoh_endpoint(scenario)
    if role == ROLE_DRIVE:
        return list(zenoh.listen or [default])
    return list(zenoh.connect or zenoh.listen or [default])


def secure_zenoh_options(
    scenario: Scenario, role: str, side: str | None, connect: list[str], options: dict[str, Any]
) -> dict[str, Any]:
    """``options`` with what TLS and the access policy add for ``role`` (bridge.security), after
    its checks (TlsSetupError, a ValueError: one line)."""
    from bridge.security import TlsSetupError, session_options

    try:
        listens = bool(options.get("listen")) or not connect
        added = session_options(scenario, role, side, connect, scenario.timing.startup_timeout_s, listens)
    except TlsSetupError as error:
        raise TransportError(str(error)) from None
    merged = dict(options)
    if "zenoh_options" in added:
        merged["zenoh_options"] = {**(options.get("zenoh_options") or {}), **added.pop("zenoh_options")}
    merged.update(added)
    return merged


def open_for_role(scenario: Scenario, role: str, **extra: Any) -> Transport:
    """Open the scenario's transport for ``role`` (``drive`` or ``controller``)."""
    spec = scenario.transport
    ids = profile_receive_ids(scenario, role)
    if spec.kind == "zenoh":
        zenoh = spec.zenoh
        options: dict[str, Any] = {
            "role": role,
            "mode": zenoh.mode,
            "key_map": key_map_for(scenario),
            "receive_ids": ids,
        }
        if zenoh.mode == "peer" and role == ROLE_DRIVE:
            options["listen"] = zenoh_endpoints(scenario, role)
        elif zenoh.mode == "peer":
            options["connect"] = zenoh_endpoints(scenario, role)
        else:
            options["connect"] = zenoh.connect
        options.update(spec.options)
        options.update(extra)
        options = secure_zenoh_options(scenario, role, role, list(options.get("connect") or []), options)
        return open_transport("zenoh", zenoh.robot, **options)
    options = {"fd": scenario.drive.fd, "receive_ids": ids, **spec.options, **extra}
    return open_transport(spec.kind, spec.channel, **options)
