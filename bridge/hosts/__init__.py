"""The processes: host loops that move a cycle's frames over a transport, their entry points, which
transport each side opens (wiring), the Zenoh↔CAN gateway, and what a host reports when it ends.
Imports ``cycle``, ``results``, ``protocol``, ``transport`` and ``scenario`` (docs/architecture.md).
"""
