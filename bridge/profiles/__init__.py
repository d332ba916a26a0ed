"""The drive profiles bundled with fjr-hil, one package each, registered by entry point
(``fjr_hil.profiles`` in pyproject.toml) exactly as a profile from another package is.

Nothing outside this folder imports it (an import-linter contract): the core finds a profile
through bridge.protocol.profiles.get_profile.
"""
