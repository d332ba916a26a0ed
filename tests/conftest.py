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
