"""One control cycle and the pieces it is made of, free of transports, processes and clocks.

``drive_unit`` (one drive's rules), ``plant`` (the FMU adaptor), ``drive_side`` / ``controller_side``
(the two ends of a cycle), ``stats`` (frame accounting), ``assembly`` (building a run from a
scenario) and ``loop`` (the in-process closed loop). Imports only ``results``, ``protocol``,
``transport``, ``scenario`` and the numerics (docs/architecture.md).
"""
