"""User-facing errors: one clear line (what, where, how to fix), exit code 2, no traceback.

Library code raises :class:`DriftError`; only ``drift.cli`` turns it into ``exit 2``.
"""

from __future__ import annotations


class DriftError(Exception):
    """An error caused by the user's input (config, path, data), reported in one line."""

    exit_code = 2


class ConfigError(DriftError):
    """Unknown key, wrong type or unknown registry name in a config or override."""


class CacheError(DriftError):
    """A scene cache that is missing, corrupt, truncated or of another schema version."""
