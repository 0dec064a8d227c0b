"""Validation shared by every config: one error type, one message format, the common checks.

A config checks its fields in `__post_init__` with `require`; a bad value raises
`ConfigError`, a ValueError whose message names the owner, the field, the value and what is
allowed, e.g. `SimConfig.n_laser=-1 is invalid: allowed >= 0`. Settings valid alone but not
together (`mfsjax.train.RunSpec`) raise it too. The runner prints that message as
one line and exits with status 2, before anything compiles.
"""

from __future__ import annotations

import math


class ConfigError(ValueError):
    """A config field holds a value it does not allow."""

    def __init__(self, owner: str, field: str, value, allowed: str, context: str = ""):
        """owner: the config class (or node) holding field, "" for a top-level setting;
        context: what makes the value invalid when it is valid alone (" for method='mfs'")."""
        self.owner, self.field, self.value, self.allowed = owner, field, value, allowed
        self.context = context
        name = f"{owner}.{field}" if owner else field
        super().__init__(f"{name}={value!r} is invalid{context}: allowed {allowed}")

    def within(self, owner: str) -> ConfigError:
        """The same error reported under another owner (a nested config's parent field)."""
        return ConfigError(owner, self.field, self.value, self.allowed, self.context)


def require(ok: bool, owner: str, field: str, value, allowed: str) -> None:
    """Raise ConfigError(owner, field, value, allowed) unless ok."""
    if not ok:
        raise ConfigError(owner, field, value, allowed)


def require_all(owner: str, checks) -> None:
    """require each of checks, (field, value, ok, allowed) tuples, in order."""
    for field, value, ok, allowed in checks:
        require(ok, owner, field, value, allowed)


def checker(owner: str):
    """require(ok, field, value, allowed) for the fields of one config class."""
    def check(ok: bool, field: str, value, allowed: str) -> None:
        require(ok, owner, field, value, allowed)
    return check


def is_int(value) -> bool:
    """An int that is not a bool."""
    return isinstance(value, int) and not isinstance(value, bool)


def is_real(value) -> bool:
    """A finite int or float that is not a bool."""
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
