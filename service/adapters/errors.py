"""Errors raised by the scan readers.

``ScanFormatError`` is a ``ValueError`` that names the offending input in ``field`` (one of
``FIELDS``); the API turns it into HTTP 422 and the CLI into exit code 2 with the message on stderr.
The message names the file part and the problem, e.g.
``"cloud: PLY header declares 2304000 vertices but file has bytes for 1200"``.
"""

from __future__ import annotations

FIELDS = ("cloud", "image", "masks", "depth", "camera", "coco", "units", "columns", "label_property", "label_from")


class ScanFormatError(ValueError):
    """A scan input file is malformed or inconsistent with the others."""

    def __init__(self, message: str, *, field: str) -> None:
        if field not in FIELDS:
            raise ValueError(f"unknown ScanFormatError field {field!r} (expected one of {FIELDS})")
        if not message.startswith(f"{field}:"):
            message = f"{field}: {message}"
        super().__init__(message)
        self.field = field
        self.message = message
