"""A Zenoh router session (zenoh-python in router mode; no zenohd binary): the meeting point of
clients on three machines (drives, controller, router), with the same configuration rules as every
session here (explicit endpoints, multicast scouting off) and whatever inserts TLS and the access
policy add."""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from typing import Any

from bridge.transport.errors import TransportError
from bridge.transport.zenoh_config import RUNTIME_ENV, apply_runtime_default, zenoh_config_inserts


class ZenohRouter:
    """An open router session; :meth:`close` ends it."""

    def __init__(
        self,
        listen: Sequence[str],
        connect: Sequence[str] = (),
        zenoh_options: dict[str, Any] | None = None,
    ) -> None:
        import zenoh

        inserts = zenoh_config_inserts(
            mode="router", listen=list(listen), connect=list(connect), extra=zenoh_options
        )
        # A router forwards; it gossips nothing of its own to the clients (their endpoints are
        # explicit), and loads no plugins.
        inserts.setdefault("scouting/gossip/enabled", False)
        inserts.setdefault("plugins_loading/enabled", False)
        self.listen = list(inserts["listen/endpoints"])
        try:
            config = zenoh.Config()
            for path, value in inserts.items():
                config.insert_json5(path, json.dumps(value))
        except Exception as error:
            raise TransportError(f"zenoh router config rejected: {error}") from error
        apply_runtime_default()
        try:
            self.session = zenoh.open(config)
        except Exception as error:
            raise TransportError(f"zenoh router (listen={self.listen}) could not open: {error}") from error
        except BaseException as error:  # pyo3's PanicException: zenoh could not build its runtime
            if type(error).__name__ != "PanicException":
                raise
            raise TransportError(
                f"zenoh could not start its runtime ({RUNTIME_ENV}={os.environ.get(RUNTIME_ENV)!r}): {error}"
            ) from None

    def close(self) -> None:
        self.session.close()

    def __enter__(self) -> ZenohRouter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
