"""Run records: what a robot sent and what the server answered, for replay through a server again.

File layout (no pickle; every record is one protocol-codec msgpack map):

    b"USSREC01"                               8-byte magic and format version
    [u32 big-endian length][msgpack map] ...  one per record, in the order they happened

Records ("record" field):
    header  {"format": 1, "created": ISO time, "client": version, "metadata": the server's metadata,
             "encoding": how frames were sent}
    start   {"message": the start message as sent (prompt, frames, timestamp, geometry), "reply": its reply}
    step    {"message": the step message as sent, "reply": the reply (result / dropped / error),
             "told": the command the robot executed or None, "rtt_ms": client round trip}
    event   {"event": kind, "message": text}  (link down, resumed, re-created, ...)

A length prefix per record (rather than a bare msgpack stream) lets the reader use the codec's checked
`unpackb` as it is, and lets a run that crashed mid-write be read up to its last whole record.
"""

from __future__ import annotations

import datetime
import struct
from collections.abc import Iterator
from pathlib import Path
from typing import Any, BinaryIO

from uss_client import codec

MAGIC = b"USSREC01"
_LEN = struct.Struct(">I")
MAX_RECORD_BYTES = 256 * 1024 * 1024  # one record holds at most a few raw frames


def client_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("uss-client")
    except PackageNotFoundError:  # run from a source tree
        return "source"


class RecordError(ValueError):
    """The file is not a uss record, or a record in it is damaged."""


class Recorder:
    """Appends records to a file; flushes each so a crash loses at most the record being written."""

    def __init__(self, path: Path | str) -> None:
        self.path = Path(path)
        try:
            self._file: BinaryIO = open(self.path, "wb")  # noqa: SIM115 - closed by close()
        except OSError as exc:
            raise ValueError(f"--record: cannot write {str(self.path)!r}: {exc.strerror or exc}") from None
        self._file.write(MAGIC)

    def header(self, metadata: dict[str, Any], encoding: str) -> None:
        """The first record: the server's metadata and how frames were sent."""
        self.write(
            "header",
            format=1,
            created=datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
            client=client_version(),
            metadata=metadata,
            encoding=encoding,
        )

    def write(self, kind: str, **fields: Any) -> None:
        data = codec.packb({"record": kind, **fields})
        self._file.write(_LEN.pack(len(data)))
        self._file.write(data)
        self._file.flush()

    def close(self) -> None:
        if not self._file.closed:
            self._file.close()

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def read_records(path: Path | str, strict: bool = False) -> Iterator[dict[str, Any]]:
    """The records of a file in order. A truncated last record (a crashed run) ends the iteration, or raises
    RecordError when `strict`."""
    path = Path(path)
    if not path.is_file():
        raise RecordError(f"--replay: no record file at {str(path)!r}")
    with open(path, "rb") as f:
        if f.read(len(MAGIC)) != MAGIC:
            raise RecordError(f"--replay: {path.name!r} is not a uss-robot record (no {MAGIC!r} header)")
        index = 0
        while True:
            head = f.read(_LEN.size)
            if not head:
                return
            if len(head) < _LEN.size:
                if strict:
                    raise RecordError(f"{path.name}: record {index} is cut short (truncated file)")
                return
            (length,) = _LEN.unpack(head)
            if length > MAX_RECORD_BYTES:
                raise RecordError(f"{path.name}: record {index} claims {length} bytes, over {MAX_RECORD_BYTES}")
            data = f.read(length)
            if len(data) < length:
                if strict:
                    raise RecordError(f"{path.name}: record {index} is cut short (truncated file)")
                return
            try:
                record = codec.unpackb(data, max_bytes=MAX_RECORD_BYTES)
            except codec.CodecError as exc:
                raise RecordError(f"{path.name}: record {index} is damaged: {exc}") from None
            if not isinstance(record, dict) or not isinstance(record.get("record"), str):
                raise RecordError(f"{path.name}: record {index} is not a map with a 'record' kind")
            if index == 0 and record["record"] != "header":
                raise RecordError(f"{path.name}: the first record must be the header, got {record['record']!r}")
            yield record
            index += 1
