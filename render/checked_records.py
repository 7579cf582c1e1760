"""JSON records that carry the SHA-256 of their content: written atomically, read back verified.

A record is a JSON object written as standard JSON (:func:`render.outputs.dumps_json`: NaN and
infinities become ``null``, numpy values plain numbers) with one key added, ``record_sha256``:
the SHA-256 of the canonical JSON (sorted keys, no spaces) of the rest of the object. The other
keys are left as they are, so a reader that ignores the checksum reads the record as before.
:func:`read_checked_json` returns the record without that key only when the file is a regular
file (not a symbolic link) holding a JSON object whose content matches it; otherwise it raises
``ValueError`` naming the file and what is wrong, :class:`UncheckedRecord` for a record without
the key (one written before records carried it).

The checksum covers the record's parsed content (its canonical JSON), not the file's bytes: a
change of layout alone (indentation, key order, ``1.0`` written ``1.00``) reads as the same record;
any change of a key or value, and text that is not JSON, is caught.
"""

from __future__ import annotations

import json
import os
import stat
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from render.manifest import atomic_write, job_hash
from render.outputs import dumps_json

CHECKSUM = "record_sha256"
"""The key of a record's checksum."""


class UncheckedRecord(ValueError):
    """A JSON object without :data:`CHECKSUM` (written before records carried one).

    Attributes
    ----------
    record
        The object as parsed, unverified.
    """

    def __init__(self, message: str, record: dict[str, Any]) -> None:
        super().__init__(message)
        self.record = record


def checked_json(data: Mapping[str, Any]) -> str:
    """The text of the record ``data`` with its checksum (module docstring).

    Raises
    ------
    ValueError
        ``data`` already has a top-level :data:`CHECKSUM` key (it would be taken for the
        checksum and lost).
    """
    if CHECKSUM in data:
        raise ValueError(f"the record to write holds the key {CHECKSUM!r}, its checksum's own")
    body = json.loads(dumps_json(dict(data)))
    return dumps_json({**body, CHECKSUM: job_hash(body)})


def write_checked_json(path: Path, data: Mapping[str, Any]) -> None:
    """Write the record ``data`` with its checksum to ``path`` atomically
    (:func:`render.manifest.atomic_write`).

    Raises
    ------
    ValueError
        ``data`` already has a top-level :data:`CHECKSUM` key (:func:`checked_json`).
    """
    atomic_write(Path(path), checked_json(data).encode())


def _read_regular(path: Path) -> bytes:
    """The bytes of ``path``, opened without following a link (``O_NOFOLLOW``) and read from that
    descriptor, so what is checked is what is read (no check-then-open window)."""
    flags = os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0)
    try:
        fd = os.open(path, flags)
    except FileNotFoundError as exc:
        raise ValueError(f"{path} is missing or not a regular file") from exc
    except OSError as exc:
        if path.is_symlink():  # ELOOP (Linux) or EMLINK (some BSDs) on the link itself
            raise ValueError(f"{path} is a symbolic link") from exc
        raise
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):  # a directory, a FIFO, a device
            raise ValueError(f"{path} is missing or not a regular file")
        chunks = []
        while chunk := os.read(fd, 1 << 20):
            chunks.append(chunk)
        return b"".join(chunks)
    finally:
        os.close(fd)


def read_checked_json(path: Path, *, accept_unchecked: bool = False) -> dict[str, Any]:
    """The record in ``path`` without its checksum, verified (module docstring).

    ``accept_unchecked``: a JSON object without a checksum (a record of an earlier version) is
    returned as it stands, unverified, instead of raising :class:`UncheckedRecord`; for readers
    of earlier run directories. A damaged record, a link or a malformed file is still refused.

    Raises
    ------
    UncheckedRecord
        The file holds a JSON object without a checksum (unless ``accept_unchecked``).
    ValueError
        The file is missing, a symbolic link or not a regular file, not a JSON object, or its
        content does not match its checksum (one line naming the file).
    OSError
        The file cannot be read.
    """
    path = Path(path)
    text = _read_regular(path)
    try:
        data = json.loads(text)
    except ValueError as exc:  # not UTF-8, or not JSON
        raise ValueError(f"{path} is not valid JSON ({exc})") from exc
    if not isinstance(data, dict):
        raise ValueError(f"{path} is not a JSON object")
    recorded = data.pop(CHECKSUM, None)
    if recorded is None:
        if accept_unchecked:
            return data
        raise UncheckedRecord(
            f"{path} carries no {CHECKSUM} (written before records carried a checksum)", data
        )
    if recorded != job_hash(data):
        raise ValueError(f"{path} is damaged (its content does not match its {CHECKSUM})")
    return data
