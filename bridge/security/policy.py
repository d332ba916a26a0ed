"""The access policy of a scenario, compiled to Zenoh's own ``access_control`` (default deny), and
shown as a table (``fjr security show``).

What each permission allows, by key (docs/security.md):

* ``controller``: put on the keys the drives receive (commands, configuration, queries) and on its
  own bundle key; receive the keys the controller receives (feedback, status, answers) and the
  bundles of the drive side;
* ``drive``: the reverse;
* ``viewer``: receive what a controller receives; put nothing;
* every subject may declare subscribers and liveliness subscribers on the robot's keys (a
  subscription carries no data; what reaches it is the ``put`` egress rules' business) and its own
  liveliness token (``alive/<name>``), and sees the others'.

Bundles (one sample carrying a cycle's frames) are opaque to Zenoh's access control, so a host
takes bundles only from names whose permission lets them send what it receives
(:func:`bundle_senders`); the ACL makes sure only they can put there.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from bridge.protocol.profiles import get_profile
from bridge.transport.keymap import alive_key, bundle_key, frames_key_expr

#: The sides of the link; a permission sends one side's frames and receives the other's.
SENDS = {"controller": "controller", "drive": "drive", "viewer": None, "none": None}
RECEIVES = {"controller": "drive", "drive": "controller", "viewer": "drive", "none": None}


@dataclass(frozen=True, slots=True)
class KeyRow:
    """One row of the policy table: a key, who may put on it, who receives it."""

    key: str
    what: str
    put: tuple[str, ...]
    receive: tuple[str, ...]


def _keys(scenario: Any, side: str) -> list[str]:
    """The frame keys ``side`` sends: what the other side receives (its profile's ids)."""
    profile = get_profile(scenario.drive.profile)
    key_map = profile.key_map(scenario)
    other = "drive" if side == "controller" else "controller"
    return list(dict.fromkeys(key_map.key_for(i) for i in profile.receive_ids(scenario, other)))


def _subjects(scenario: Any) -> dict[str, str]:
    return dict(scenario.transport.zenoh.access.subjects)


def bundle_senders(scenario: Any, side: str) -> list[str]:
    """The names whose bundles a host of ``side`` takes: the subjects allowed to send what it
    receives (with access control off: the roles the hosts use)."""
    zenoh = scenario.transport.zenoh
    other = RECEIVES[side]
    if not zenoh.access_control:
        return [other, "gateway"]
    return sorted(name for name, permission in _subjects(scenario).items() if SENDS[permission] == other)


def _side_keys(scenario: Any, side: str, names: list[str]) -> list[str]:
    robot = scenario.transport.zenoh.robot
    return _keys(scenario, side) + [bundle_key(robot, name) for name in names]


def access_control(scenario: Any) -> dict[str, Any]:
    """Zenoh's ``access_control`` section for the scenario's policy: default deny, one rule set per
    subject, subjects by certificate common name."""
    robot = scenario.transport.zenoh.robot
    subjects = _subjects(scenario)
    senders = {
        side: sorted(n for n, p in subjects.items() if SENDS[p] == side) for side in ("controller", "drive")
    }
    rules: list[dict[str, Any]] = [
        {
            "id": "subscribe",
            "messages": ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"],
            "flows": ["ingress", "egress"],
            "permission": "allow",
            "key_exprs": [frames_key_expr(robot)],
        },
        {
            "id": "see-tokens",
            "messages": ["liveliness_token"],
            "flows": ["egress"],
            "permission": "allow",
            "key_exprs": [alive_key(robot, "*")],
        },
    ]
    for side in ("controller", "drive"):
        keys = _side_keys(scenario, side, senders[side])
        rules.append(
            {
                "id": f"put-{side}",
                "messages": ["put"],
                "flows": ["ingress"],
                "permission": "allow",
                "key_exprs": _keys(scenario, side),  # its bundle key: the subject's own rule
            }
        )
        rules.append(
            {
                "id": f"receive-{side}",
                "messages": ["put"],
                "flows": ["egress"],
                "permission": "allow",
                "key_exprs": keys,
            }
        )
    policies = []
    subject_entries = []
    for name, permission in sorted(subjects.items()):
        if permission == "none":
            continue
        subject_entries.append({"id": name, "cert_common_names": [name]})
        granted = ["subscribe", "see-tokens"]
        if SENDS[permission]:
            granted.append(f"put-{SENDS[permission]}")
        if RECEIVES[permission]:
            granted.append(f"receive-{RECEIVES[permission]}")
        # Its own: the liveliness tokens it may declare, and its bundle key if it sends.
        rules.append(
            {
                "id": f"token-{name}",
                "messages": ["liveliness_token"],
                "flows": ["ingress"],
                "permission": "allow",
                "key_exprs": _token_keys(robot, name, permission),
            }
        )
        granted.append(f"token-{name}")
        if SENDS[permission]:
            rules.append(
                {
                    "id": f"bundle-{name}",
                    "messages": ["put"],
                    "flows": ["ingress"],
                    "permission": "allow",
                    "key_exprs": [bundle_key(robot, name)],
                }
            )
            granted.append(f"bundle-{name}")
        policies.append({"rules": granted, "subjects": [name]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subject_entries,
        "policies": policies,
    }


def _token_keys(robot: str, name: str, permission: str) -> list[str]:
    """The liveliness tokens ``name`` may declare: its own, and the role it stands in for (a
    gateway declares the drives' or the controller's token)."""
    keys = [alive_key(robot, name)]
    if permission in ("controller", "drive") and name != permission:
        keys.append(alive_key(robot, permission))
    return keys


def policy_rows(scenario: Any) -> list[KeyRow]:
    """The policy as (key, what, may put, receives), every key of the robot a rule names."""
    robot = scenario.transport.zenoh.robot
    subjects = _subjects(scenario)
    rows = []
    for side, what in (("controller", "command / configuration"), ("drive", "feedback / status")):
        senders = tuple(sorted(n for n, p in subjects.items() if SENDS[p] == side))
        receivers = tuple(sorted(n for n, p in subjects.items() if RECEIVES[p] == side))
        for key in _keys(scenario, side):
            rows.append(KeyRow(key, what, senders, receivers))
        for name in senders:
            rows.append(KeyRow(bundle_key(robot, name), f"{what} (bundle)", (name,), receivers))
    everyone = tuple(sorted(n for n, p in subjects.items() if p != "none"))
    rows.append(KeyRow(alive_key(robot, "<name>"), "liveliness token", ("<name> itself",), everyone))
    return rows
