"""The one check for a name that becomes a path component: grid, cell, experiment, study and
split names (issue 13: a grid named ``..`` wrote its cells into the parent of ``--runs`` and its
report as ``...md``; a cell named ``..`` wrote outside its experiment directory).

A name is letters, digits, ``_ . -``, starting with a letter, digit or ``_``: so never ``.`` or
``..``, never hidden (leading dot), never an option look-alike (leading ``-``), no separator, no
whitespace or control character. Joined under a directory the user named, it stays inside it.
"""

from __future__ import annotations

import re

from drift.errors import ConfigError

MAX_NAME = 128  # well under NAME_MAX (255 bytes on ext4 / xfs / NFS) with suffixes added
_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.\-]*")


def is_path_name(value: object) -> bool:
    return isinstance(value, str) and len(value) <= MAX_NAME and _NAME.fullmatch(value) is not None


def path_name(value: object, what: str) -> str:
    """``value`` if it is a safe single path component, else a one-line ConfigError naming
    ``what`` (e.g. "grid.yaml: cell name")."""
    if not is_path_name(value):
        raise ConfigError(
            f"{what} {value!r}: a name becomes a folder, so it may use letters, digits, _ . - "
            f"(not starting with . or -, at most {MAX_NAME} characters)"
        )
    return str(value)
