"""Shared pytest fixtures. Each helper adds its own clearly marked section."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

# ==== BEGIN transport fixtures (owner: transport helper; used by tests/test_transport_*.py) ====
from netns_util import NetnsUnavailableError, network_namespace


@pytest.fixture
def netns() -> Iterator[str]:
    """A fresh network namespace (lo up, 224.0.0.0/4 via lo), deleted afterwards; skips if impossible."""
    try:
        with network_namespace() as name:
            yield name
    except NetnsUnavailableError as error:
        pytest.skip(f"cannot create a network namespace: {error}")


# ==== END transport fixtures ====


# ==== BEGIN tiers (make check / make test) ====
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """A test that takes the ``netns`` fixture needs root and a network namespace: mark it so, so
    that ``make check`` (``-m "not slow and not netns and not vcan and not netem"``) leaves it out
    by its marker, as it does the tests marked by hand."""
    for item in items:
        if "netns" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.netns)


# ==== END tiers ====
