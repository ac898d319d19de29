"""Errors that say exactly which file, record and field was wrong."""

from __future__ import annotations

from pathlib import Path
from typing import Optional


class DataFormatError(ValueError):
    """Malformed input data: names the file, the record and the field."""

    def __init__(
        self,
        message: str,
        *,
        file: Optional[Path | str] = None,
        record: Optional[object] = None,
        field: Optional[str] = None,
    ) -> None:
        self.file = str(file) if file is not None else None
        self.record = record
        self.field = field
        where = []
        if self.file:
            where.append(f"file {self.file}")
        if record is not None:
            where.append(f"record {record}")
        if field:
            where.append(f"field {field!r}")
        prefix = ", ".join(where)
        super().__init__(f"{prefix}: {message}" if prefix else message)


class SubmissionError(ValueError):
    """A prediction file that fails the strict submission checks."""
