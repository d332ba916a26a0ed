"""A Zenoh router session (zenoh-python in router mode; no zenohd binary): the meeting point of
clients on three machines (drives, controller, router), with the same configuration rules as every
session here (explicit endpoints, multicast scouting off) and whatever inserts TLS and the access
policy add."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from bridge.transport.zenoh_config import open_session, zenoh_config_inserts


class ZenohRouter:
    """An open router session; :meth:`close` ends it."""

    def __init__(
        self,
        listen: Sequence[str],
        connect: Sequence[str] = (),
        zenoh_options: dict[str, Any] | None = None,
    ) -> None:
        inserts = zenoh_config_inserts(
            mode="router", listen=list(listen), connect=list(connect), extra=zenoh_options
        )
        # A router forwards; it gossips nothing of its own to the clients (their endpoints are
        # explicit), and loads no plugins.
        inserts.setdefault("scouting/gossip/enabled", False)
        inserts.setdefault("plugins_loading/enabled", False)
        self.listen = list(inserts["listen/endpoints"])
        self.session = open_session(inserts, f"zenoh router (listen={self.listen})")

    def close(self) -> None:
        self.session.close()

    def __enter__(self) -> ZenohRouter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
