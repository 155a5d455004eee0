"""The one error type of a bad value, shared by every layer."""

from __future__ import annotations

from typing import Any


class ConfigError(ValueError):
    """A bad config value; ``str(err)`` is one line: the field, the value and what is allowed."""

    def __init__(self, name: str, value: Any, allowed: str):
        self.field, self.value, self.allowed = name, value, allowed
        super().__init__(f"{name} = {value!r}: {allowed}")
