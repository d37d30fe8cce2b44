"""The regular files of a shard (a tar), in file order, read from their 512-byte headers.

Python's `tarfile` builds a full `TarInfo` for every member (about 0.2 ms each); a shard holds one file
per frame and camera, so that was a sixth of the data loader's time. This reader takes from each header
only what a shard needs (name, size, type), checks its checksum, and reads or skips the data. POSIX
(PAX) and GNU long names and sizes are followed. A file that does not begin with a tar header (a
compressed tar, say) is read through `tarfile` instead, as webdataset reads it.
"""

from __future__ import annotations

import os
import re
import tarfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import BinaryIO

from webdataset import tariterators

BLOCK = 512
_END = bytes(BLOCK)
_REGULAR = (b"0", b"\0", b"7")
_META = re.compile(r"__[^/]*__($|/)")  # webdataset's own members (``__key__``-like names): never served


def iter_members(
    path: str | Path, select: Callable[[str], bool] | None = None
) -> Iterator[tuple[str, bytes]]:
    """(name, data) of the regular files of an uncompressed tar, those ``select`` keeps, in file order.

    Raises:
        tarfile.ReadError: a header fails its checksum or is cut short, or a member's data is cut short.
    """
    with open(path, "rb") as file:
        file_size = os.fstat(file.fileno()).st_size
        header = file.read(BLOCK)
        if not header:
            raise tarfile.ReadError("empty file")
        if header != _END and (len(header) < BLOCK or not _valid(header)):
            yield from _through_tarfile(path, select)
            return
        long_name: str | None = None
        pax: dict[str, str] = {}
        while header and header != _END:  # no more data or a zero block: the archive's end
            if len(header) < BLOCK or not _valid(header):
                offset = file.tell() - len(header)
                raise tarfile.ReadError(f"a damaged or truncated member header at byte {offset}")
            kind, size = header[156:157], _number(header[124:136])
            if kind in (b"L", b"x"):  # the next member's long name, or its POSIX extended attributes
                data = _read(file, size)
                if kind == b"L":
                    long_name = data.split(b"\0", 1)[0].decode("utf-8", "surrogateescape")
                else:
                    pax = _pax_records(data)
            else:
                name = pax.get("path") or long_name or _header_name(header)
                size = int(pax.get("size", size))
                regular = kind in _REGULAR and not name.endswith("/")
                if regular and not _META.match(name) and (select is None or select(name)):
                    yield name, _read(file, size)
                elif file.seek(_padded(size), 1) > file_size:  # skipped without reading
                    raise tarfile.ReadError(f"unexpected end of data: a member cut short at byte {file_size}")
                long_name, pax = None, {}
            header = file.read(BLOCK)


def _through_tarfile(path: str | Path, select: Callable[[str], bool] | None) -> Iterator[tuple[str, bytes]]:
    with open(path, "rb") as stream:
        for member in tariterators.tar_file_iterator(stream, select_files=select):
            yield member["fname"], member["data"]


def _valid(header: bytes) -> bool:
    """The header's checksum: the sum of its bytes with the checksum field read as spaces."""
    try:
        stored = _number(header[148:156])
    except ValueError:
        return False
    unsigned = sum(header[:148]) + 8 * 32 + sum(header[156:])
    return stored == unsigned


def _number(field: bytes) -> int:
    """A header's numeric field: NUL/space-terminated octal, or GNU base-256 (high bit set)."""
    if field[0] & 0x80:
        return int.from_bytes(field[1:], "big")
    digits = field.split(b"\0", 1)[0].strip()
    return int(digits, 8) if digits else 0


def _header_name(header: bytes) -> str:
    name = header[:100].split(b"\0", 1)[0]
    if header[257:263] == b"ustar\x00":  # POSIX ustar: a name too long for its field starts in the prefix
        prefix = header[345:500].split(b"\0", 1)[0]
        if prefix:
            name = prefix + b"/" + name
    return name.decode("utf-8", "surrogateescape")


def _pax_records(data: bytes) -> dict[str, str]:
    """POSIX extended header records, ``"<length> <key>=<value>\\n"`` each."""
    records, offset = {}, 0
    while offset < len(data) and data[offset] != 0:
        length = int(data[offset : data.index(b" ", offset)])
        key, _, value = data[data.index(b" ", offset) + 1 : offset + length - 1].partition(b"=")
        records[key.decode("utf-8")] = value.decode("utf-8", "surrogateescape")
        offset += length
    return records


def _read(file: BinaryIO, size: int) -> bytes:
    data = file.read(size)
    if len(data) < size:
        raise tarfile.ReadError(f"unexpected end of data: a member cut short at byte {file.tell()}")
    file.seek(_padded(size) - size, 1)
    return data


def _padded(size: int) -> int:
    return -(-size // BLOCK) * BLOCK
