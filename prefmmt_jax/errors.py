"""Errors raised on bad input: each names the file, the field and what was expected."""
from __future__ import annotations


class PrefMMTInputError(ValueError):
    """Bad user input (a data file, a label file, a checkpoint, a config)."""

    def __init__(self, message: str, *, file: str | None = None, field: str | None = None,
                 expected: str | None = None):
        parts = []
        if file is not None:
            parts.append(f"file {file!s}")
        if field is not None:
            parts.append(f"field '{field}'")
        where = (", ".join(parts) + ": ") if parts else ""
        tail = f" (expected {expected})" if expected is not None else ""
        super().__init__(f"{where}{message}{tail}")
        self.file, self.field, self.expected = file, field, expected
