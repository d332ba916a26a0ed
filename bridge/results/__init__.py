"""What a run leaves behind: per-cycle recorders, metrics and percentiles, the JSON writer, merging
the two hosts' records into one run folder, and plots. Imports only ``protocol`` (bus load) and
``scenario`` (docs/architecture.md).
"""
