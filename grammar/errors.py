"""The one error type of the grammar package: a bad grammar, library or design file."""

from __future__ import annotations


class GrammarError(ValueError):
    """A grammar, part library or design file is invalid.

    The message names the file, and where it applies the rule (or part, joint) and the field,
    so a command-line tool can print it as one line.
    """

    def __init__(self, message: str, *, file: str | None = None, where: str | None = None, field: str | None = None):
        self.file = file
        self.where = where
        self.field = field
        parts = []
        if file:
            parts.append(str(file))
        if where:
            parts.append(where)
        if field:
            parts.append(f"field '{field}'")
        prefix = ": ".join(parts)
        super().__init__(f"{prefix}: {message}" if prefix else message)
