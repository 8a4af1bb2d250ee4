"""Append-only files: checksummed records (the learner's chunk log, each actor's journal, guidance
datasets) and JSON lines (the learner's episode, evaluation and metrics logs).

A record on disk is ``[u32 length][u32 crc32][u8 kind][payload]``, length counting kind and payload,
the CRC over them. A process killed mid-write leaves a torn last record: :func:`read_records` stops at
the first record that is short or fails its checksum and says so, and :class:`RecordWriter` cuts such a
tail off before appending (whatever it held was never acknowledged to anyone).

Every record file begins with a ``FORMAT`` record (kind 0): its :class:`FileFormat`, the kind of file
and the version of its records' layout, bumped whenever a record changes, and the wire protocol of the
encoded messages its records hold (``protocol.codec.PROTOCOL_VERSION``; a file of any protocol from
``OLDEST_PROTOCOL`` on is read, each message checked against its own type's schema version). A file of
another kind, version or protocol, or one written before files carried a format, is refused with
:class:`FormatError` naming the file, the field, its value and the one expected: its records would be
misread, or fail with a bare error deep in whoever reads them.

Durability: ``sync="fsync"`` makes :meth:`RecordWriter.sync` call ``os.fsync`` (survives a power cut);
``"flush"`` only hands the bytes to the OS with ``os.write`` (survives any crash of the process, the
kill -9 of a whole process group included, but not of the machine).
"""

from __future__ import annotations

import json
import logging
import os
import struct
import zlib
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO, NamedTuple

from protocol.codec import OLDEST_PROTOCOL, PROTOCOL_VERSION, readable_protocol

log = logging.getLogger(__name__)

HEADER = struct.Struct("<II")
SYNC_MODES = ("fsync", "flush")
FORMAT = 0


class FormatError(ValueError):
    """A file of another format (another kind of file, another version, or none: an older udwer's)."""


def check_version(path: Path, field: str, found: object, expected: object) -> None:
    """Raise :class:`FormatError` naming ``path``, ``field``, the value ``found`` (None: missing) and the one
    ``expected``, unless they are equal."""
    if found == expected:
        return
    if found is None:
        raise FormatError(f"{path}: field {field!r} missing (written by an older udwer, or not a udwer file); "
                          f"expected {field} {expected!r}")
    raise FormatError(f"{path}: field {field!r} is {found!r}, expected {expected!r} (written by another udwer, "
                      "or another kind of file: this one cannot read it)")


class FileFormat(NamedTuple):
    """What a record file holds (``name``) and the version of its records' layout."""

    name: str
    version: int

    def frame(self) -> bytes:
        """The file's first record."""
        return frame(FORMAT, json.dumps({"format": self.name, "version": self.version,
                                         "protocol": PROTOCOL_VERSION}).encode())

    def check(self, path: Path, first: Record) -> None:
        """Raise :class:`FormatError` unless ``first``, the first record of ``path``, is this format's."""
        found: dict = {}
        if first.kind == FORMAT:
            try:
                found = json.loads(first.payload)
            except ValueError as exc:
                raise FormatError(f"{path}: unreadable format record {first.payload[:64]!r} ({exc}); expected "
                                  f"format {self.name!r}") from exc
        if not isinstance(found, dict):
            found = {}
        check_version(path, "format", found.get("format"), self.name)
        check_version(path, "version", found.get("version"), self.version)
        protocol = found.get("protocol")
        if not readable_protocol(protocol):
            check_version(path, "protocol", protocol, f"{OLDEST_PROTOCOL}-{PROTOCOL_VERSION}")


class Record(NamedTuple):
    kind: int
    payload: bytes


class Contents(NamedTuple):
    """The good records of a file, where they end, and what was wrong after them (None: nothing)."""

    records: list[Record]
    good_bytes: int
    problem: str | None


def frame(kind: int, payload: bytes) -> bytes:
    body = bytes([kind]) + payload
    return HEADER.pack(len(body), zlib.crc32(body)) + body


def read_records(path: Path, fmt: FileFormat) -> Contents:
    """Every whole record of ``path`` after its format record, up to the first torn or corrupt one (an
    absent or empty file has none, nor has one whose format record itself is torn: it was never synced
    past it). Raises :class:`FormatError` for a file not of format ``fmt``."""
    contents = _read_frames(path)
    if not contents.records and not contents.good_bytes:
        return contents
    fmt.check(path, contents.records[0])
    return contents._replace(records=contents.records[1:])


def _read_frames(path: Path) -> Contents:
    if not path.exists():
        return Contents([], 0, None)
    data = path.read_bytes()
    records: list[Record]
    records, pos = [], 0
    while pos < len(data):
        if len(data) - pos < HEADER.size:
            return Contents(records, pos, f"{path}: torn record header at byte {pos} ({len(data) - pos} bytes)")
        length, crc = HEADER.unpack_from(data, pos)
        body = data[pos + HEADER.size: pos + HEADER.size + length]
        if length == 0 or len(body) < length:
            return Contents(records, pos, f"{path}: torn record at byte {pos} ({len(body)} of {length} bytes)")
        if zlib.crc32(body) != crc:
            return Contents(records, pos, f"{path}: checksum mismatch in the record at byte {pos}; "
                                          f"{len(data) - pos} bytes from there are dropped")
        records.append(Record(body[0], bytes(body[1:])))
        pos += HEADER.size + length
    return Contents(records, pos, None)


class RecordWriter:
    """Appends records to ``path``, a file of format ``fmt`` (a new file begins with its format record);
    :meth:`sync` makes every record appended so far durable."""

    def __init__(self, path: Path, fmt: FileFormat, sync: str = "fsync") -> None:
        if sync not in SYNC_MODES:
            raise ValueError(f"sync mode {sync!r}, expected one of {SYNC_MODES}")
        path.parent.mkdir(parents=True, exist_ok=True)
        contents = read_records(path, fmt)
        if contents.problem is not None:
            log.warning("%s; cutting the file to its %d good bytes", contents.problem, contents.good_bytes)
        self.path, self.mode = path, sync
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT, 0o644)
        os.ftruncate(self._fd, contents.good_bytes)
        os.lseek(self._fd, 0, os.SEEK_END)
        self.size = contents.good_bytes
        self._pending: list[bytes] = [] if contents.good_bytes else [fmt.frame()]
        self.syncs = 0
        self._unsynced = False

    def append(self, kind: int, payload: bytes) -> None:
        """Queue one record; it reaches the file at the next :meth:`sync`."""
        self._pending.append(frame(kind, payload))

    def sync(self, durable: bool = True) -> bool:
        """Write the queued records in one ``os.write``, then, if ``durable`` and the mode is fsync,
        fsync everything written since the last fsync; False if there was nothing to do."""
        if self._pending:
            data = b"".join(self._pending)
            self._pending.clear()
            view = memoryview(data)
            while view:
                view = view[os.write(self._fd, view):]
            self.size += len(data)
            self._unsynced = True
        elif not (durable and self._unsynced):
            return False
        if durable and self._unsynced:
            if self.mode == "fsync":
                os.fsync(self._fd)
                self.syncs += 1
            self._unsynced = False
        return True

    def close(self) -> None:
        self.sync()
        os.close(self._fd)


def replace_atomically(path: Path, fill: Callable[[BinaryIO], object]) -> None:
    """Write ``path`` whole or not at all: ``fill`` writes a temp file beside it, then fsync, rename
    and fsync of the directory, so a crash at any point leaves either the old file or the new one."""
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as out:
        fill(out)
        out.flush()
        os.fsync(out.fileno())
    os.replace(tmp, path)
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


class JsonLines:
    """An append-only JSON-lines file; a torn last line (a crash mid-write) is cut off when reopened.
    Each line is written to the OS at once; :meth:`sync` with ``sync="fsync"`` makes them durable."""

    def __init__(self, path: Path, sync: str = "flush") -> None:
        self.records, good = read_json_lines(path)
        if path.exists():
            with path.open("r+b") as fh:
                fh.truncate(good)
        self._file = path.open("a")
        self.sync_mode, self._unsynced = sync, False

    def write(self, record: dict) -> None:
        self._file.write(json.dumps(record) + "\n")
        self._file.flush()
        self._unsynced = True

    def sync(self) -> None:
        if self._unsynced and self.sync_mode == "fsync":
            os.fsync(self._file.fileno())
        self._unsynced = False

    def close(self) -> None:
        self._file.close()


def read_json_lines(path: Path) -> tuple[list[dict], int]:
    """The whole lines of a JSON-lines file as records, and the bytes they take (a file may be absent)."""
    records, good = [], 0
    data = path.read_bytes() if path.exists() else b""
    for line in data.split(b"\n")[:-1]:
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            break
        good += len(line) + 1
    return records, good
