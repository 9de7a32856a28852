"""The one error an export raises: what is missing or wrong, in one line."""

from __future__ import annotations


class ExportError(ValueError):
    """The export cannot be made from this input; the message says why."""
