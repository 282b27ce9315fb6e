"""A checked, front-to-back walk over the records of an MCAP file, for archives that may be damaged.

``mcap.stream_reader.StreamReader`` trusts its input: a short read surfaces as ``struct.error``, a bad
magic as an error indistinguishable from a cut-off end, and CRCs are not checked by default. This walk
reads each record whole (header, then exactly ``length`` bytes) before parsing it, so every failure is
one of three, each recorded on the :class:`Scan` as one line with its byte offset:

* not an MCAP file (bad magic): :class:`~acrossvam_core.errors.DataError`, raised at once;
* ``truncated``: the file ends inside a record, before the data section's end (a crash);
* ``corrupt``: a record that cannot be what it claims: a chunk whose CRC, size or compression fails,
  an unparsable record, a length past the end of a file that does end with a footer, or a data-section
  or summary CRC that does not match.

Records before the first failure are yielded (a chunk's records only once its CRC has passed), so a
reader can keep every complete clip that came before the damage.
"""

from __future__ import annotations

import io
import os
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    Chunk,
    DataEnd,
    Footer,
    Header,
    McapRecord,
    Message,
    Metadata,
    Schema,
)

from acrossvam_core.errors import DataError

MAGIC = b"\x89MCAP0\r\n"
RECORD_HEADER = struct.Struct("<BQ")
MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time; then the data
FOOTER_SIZE = RECORD_HEADER.size + 20
MAX_RECORD = 1 << 30  # no record of an AcrossVAM archive comes near this; a larger length is damage
_KNOWN = {int(op) for op in Opcode}
_PARSE_ERRORS = (struct.error, McapError, UnicodeDecodeError, ValueError, OverflowError)
_PARSERS = {
    Opcode.HEADER: Header.read,
    Opcode.SCHEMA: Schema.read,
    Opcode.CHANNEL: Channel.read,
    Opcode.METADATA: Metadata.read,
    Opcode.CHUNK: Chunk.read,
    Opcode.DATA_END: DataEnd.read,
    Opcode.FOOTER: Footer.read,
}


@dataclass
class Scan:
    """What the walk found: the writer's ``library`` (from the header record), where the file ended
    early (``truncated`` says where) or was damaged (``corrupt`` says what and where), both one line."""

    size: int = 0
    library: str | None = None
    truncated: str | None = None
    corrupt: str | None = None


class _Damage(Exception):
    """Raised inside the walk; becomes ``Scan.corrupt``."""


def scan_records(path: str | Path, scan: Scan | None = None) -> Iterator[McapRecord]:
    """Header, Schema, Channel, Metadata and Message records in file order, chunks opened and checked.

    Stops at the data section's end, at a cut-off end or at the first damage (recorded on ``scan``).
    """
    scan = scan if scan is not None else Scan()
    with open(path, "rb") as f:
        scan.size = os.fstat(f.fileno()).st_size
        if f.read(len(MAGIC)) != MAGIC:
            raise DataError(f"{path}: not an MCAP file (it does not start with the MCAP magic bytes)")
        footer = _footer(f, scan.size)
        f.seek(len(MAGIC))
        try:
            yield from _walk(f, scan, footer)
        except _Damage as err:
            scan.corrupt = str(err)


def _walk(f: BinaryIO, scan: Scan, footer: Footer | None) -> Iterator[McapRecord]:
    crc, pos = zlib.crc32(MAGIC), len(MAGIC)
    while True:
        head = f.read(RECORD_HEADER.size)
        if len(head) < RECORD_HEADER.size:
            _ended(scan, footer, pos, "inside a record header" if head else "between records")
            return
        opcode, length = RECORD_HEADER.unpack(head)
        if opcode == 0 or (opcode not in _KNOWN and scan.library == "acrossvam"):
            raise _Damage(f"byte {pos}: no MCAP record has opcode {opcode:#04x}")
        if length > scan.size - pos - len(head) or length > MAX_RECORD:
            if footer is not None or length > MAX_RECORD:
                raise _Damage(f"byte {pos}: a record claims {length} bytes, more than the file holds")
            _ended(scan, footer, pos, f"inside a {_name(opcode)} record")
            return
        body = f.read(length)
        if opcode == Opcode.DATA_END:
            data_end = _parse(opcode, body, pos)
            assert isinstance(data_end, DataEnd)
            if data_end.data_section_crc not in (0, crc):
                raise _Damage("the data section fails its CRC (damage outside the message chunks)")
            _check_summary(f, scan, footer, pos + len(head) + length)
            return
        crc = zlib.crc32(body, zlib.crc32(head, crc))
        rec = _parse(opcode, body, pos)
        if isinstance(rec, Header):
            scan.library = rec.library
        if isinstance(rec, Chunk):
            yield from _chunk_records(rec, pos)
        elif isinstance(rec, (Header, Schema, Channel, Metadata, Message)):
            yield rec
        elif isinstance(rec, Footer):
            raise _Damage(f"byte {pos}: a footer before the data section's end record")
        pos += len(head) + length


def _name(opcode: int) -> str:
    return Opcode(opcode).name.lower() if opcode in _KNOWN else f"opcode {opcode:#04x}"


def _ended(scan: Scan, footer: Footer | None, pos: int, where: str) -> None:
    """The data ran out before the data end: a cut-off file, or damage if the file has its footer."""
    if footer is not None:
        raise _Damage(f"byte {pos}: the records end {where} before the data section's end")
    scan.truncated = f"the file ends at byte {scan.size}, {where}"


def _parse(opcode: int, body: bytes | memoryview, pos: int) -> McapRecord | None:
    """One record from its whole body; None for a record kind this reader does not need."""
    try:
        if opcode == Opcode.MESSAGE:  # the bulk of every archive: unpacked directly, without a stream
            channel, seq, log_time, publish_time = MESSAGE_HEAD.unpack_from(body)
            data = bytes(body[MESSAGE_HEAD.size :])
            return Message(
                channel_id=channel, log_time=log_time, data=data, publish_time=publish_time, sequence=seq
            )
        parser = _PARSERS.get(opcode)  # type: ignore[call-overload]
        return parser(ReadDataStream(io.BytesIO(body))) if parser is not None else None
    except _PARSE_ERRORS as err:
        raise _Damage(f"byte {pos}: the {_name(opcode)} record is unreadable ({err})") from None


def _chunk_records(chunk: Chunk, pos: int) -> Iterator[McapRecord]:
    """The records inside a chunk, once its size and CRC have been checked."""
    where = f"the chunk at byte {pos}"
    if chunk.uncompressed_size > MAX_RECORD:
        raise _Damage(f"{where} claims {chunk.uncompressed_size} bytes uncompressed")
    try:
        if chunk.compression == "zstd":
            data = zstandard.ZstdDecompressor().decompress(
                chunk.data, max_output_size=chunk.uncompressed_size
            )
        elif chunk.compression == "":
            data = chunk.data
        else:
            raise _Damage(f"{where} uses compression {chunk.compression!r}, which this reader does not read")
    except zstandard.ZstdError as err:
        raise _Damage(f"{where} does not decompress ({err})") from None
    if len(data) != chunk.uncompressed_size:
        raise _Damage(f"{where} holds {len(data)} bytes, not the {chunk.uncompressed_size} it claims")
    if chunk.uncompressed_crc not in (0, zlib.crc32(data)):
        raise _Damage(f"{where} fails its CRC")
    view, at = memoryview(data), 0
    while at < len(data):
        start = at + RECORD_HEADER.size
        if start > len(data):
            raise _Damage(f"{where}: a record inside it runs past the chunk's end")
        opcode, length = RECORD_HEADER.unpack_from(view, at)
        if length > len(data) - start:
            raise _Damage(f"{where}: a record inside it runs past the chunk's end")
        rec = _parse(opcode, view[start : start + length], pos)
        if isinstance(rec, (Schema, Channel, Message)):
            yield rec
        at = start + length


def _footer(f: BinaryIO, size: int) -> Footer | None:
    """The footer of a file that ends with one (a footer record, then the magic); None if cut off."""
    if size < 2 * len(MAGIC) + FOOTER_SIZE:
        return None
    f.seek(size - len(MAGIC) - FOOTER_SIZE)
    tail = f.read(FOOTER_SIZE + len(MAGIC))
    opcode, length = RECORD_HEADER.unpack_from(tail)
    if tail[-len(MAGIC) :] != MAGIC or opcode != Opcode.FOOTER or length != 20:
        return None
    start, offsets, crc = struct.unpack_from("<QQI", tail, RECORD_HEADER.size)
    return Footer(summary_start=start, summary_offset_start=offsets, summary_crc=crc)


def _check_summary(f: BinaryIO, scan: Scan, footer: Footer | None, data_end: int) -> None:
    """After the data end: note a cut-off summary, or check the summary's CRC when the footer has one."""
    if footer is None:
        scan.truncated = f"the file ends at byte {scan.size}, in the summary after the last message"
        return
    footer_at = scan.size - len(MAGIC) - FOOTER_SIZE
    if footer.summary_crc == 0 or footer.summary_start == 0:
        return
    if not data_end <= footer.summary_start <= footer_at:
        raise _Damage(
            f"the footer puts the summary at byte {footer.summary_start}, outside the file's summary"
        )
    f.seek(footer.summary_start)
    summary = f.read(footer_at - footer.summary_start) + f.read(RECORD_HEADER.size + 16)
    if zlib.crc32(summary) != footer.summary_crc:
        raise _Damage("the summary section fails its CRC (the messages passed theirs)")
