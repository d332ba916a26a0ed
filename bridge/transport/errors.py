"""Typed errors of the transport layer."""

from __future__ import annotations


class TransportError(Exception):
    """A transport could not be opened or used; the message names the interface and the cause."""


class FrameError(TransportError, ValueError):
    """A :class:`~bridge.transport.Frame` was built with invalid content."""
