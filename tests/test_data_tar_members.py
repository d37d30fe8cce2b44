"""The shard reader's tar parsing: the members tarfile reads, in every header format, and clear failures."""

from __future__ import annotations

import gzip
import io
import tarfile

import pytest

from cage.data.tar_members import iter_members

LONG = "ep000001.rgb." + "a_camera_with_a_long_name_" * 5 + ".000003.jpg"  # > 100 characters


def write_tar(path, tar_format, members):
    """A tar of (name, data) files (data None: a directory), a symbolic link and webdataset metadata."""
    with tarfile.open(path, "w", format=tar_format) as tar:
        for name, data in members:
            info = tarfile.TarInfo(name)
            if data is None:
                info.type = tarfile.DIRTYPE
                tar.addfile(info)
            else:
                info.size = len(data)
                tar.addfile(info, io.BytesIO(data))
        link = tarfile.TarInfo("ep000001.link")
        link.type, link.linkname = tarfile.SYMTYPE, "ep000001.proprio.npy"
        tar.addfile(link)
        meta = tarfile.TarInfo("__meta__")  # webdataset's own, never served
        meta.size = 2
        tar.addfile(meta, io.BytesIO(b"{}"))
    return path


def regular_members(path):
    with tarfile.open(path) as tar:
        return [(m.name, tar.extractfile(m).read()) for m in tar if m.isreg() and m.name != "__meta__"]


MEMBERS = [
    ("ep000001.proprio.npy", b"\x93NUMPY" + bytes(range(256)) * 3),
    ("ep000001.empty.txt", b""),
    ("ep000001.block.bin", bytes(512)),  # exactly one block of data, all zeros
    ("episodes", None),
    ("ep000002.action.npy", b"x" * 1000),
]


@pytest.mark.parametrize("tar_format", [tarfile.PAX_FORMAT, tarfile.GNU_FORMAT])
def test_members_are_those_tarfile_reads_long_names_included(tmp_path, tar_format):
    path = write_tar(tmp_path / "shard.tar", tar_format, [*MEMBERS, (LONG, b"frame")])
    members = list(iter_members(path))
    assert members == regular_members(path)
    assert [name for name, _ in members] == [m[0] for m in MEMBERS if m[1] is not None] + [LONG]


def test_a_ustar_name_continues_in_its_prefix(tmp_path):
    name = "d" * 120 + "/ep000003.rgb.fixed.000000.jpg"  # ustar stores what precedes a '/' apart
    path = write_tar(tmp_path / "shard.tar", tarfile.USTAR_FORMAT, [(name, b"jpeg")])
    assert list(iter_members(path)) == [(name, b"jpeg")]


def test_select_skips_members_without_reading_them(tmp_path):
    path = write_tar(tmp_path / "shard.tar", tarfile.PAX_FORMAT, MEMBERS)
    members = list(iter_members(path, select=lambda name: name.startswith("ep000002.")))
    assert members == [("ep000002.action.npy", b"x" * 1000)]


def test_a_compressed_tar_is_read_through_tarfile(tmp_path):
    plain = write_tar(tmp_path / "shard.tar", tarfile.PAX_FORMAT, MEMBERS)
    compressed = tmp_path / "shard.tar.gz"
    compressed.write_bytes(gzip.compress(plain.read_bytes()))
    assert list(iter_members(compressed)) == regular_members(plain)


def test_a_cut_or_damaged_tar_fails_clearly(tmp_path):
    path = write_tar(tmp_path / "shard.tar", tarfile.PAX_FORMAT, MEMBERS)
    data = path.read_bytes()
    cut = tmp_path / "cut.tar"
    cut.write_bytes(data[: 512 + 100])  # inside the first member's data
    with pytest.raises(tarfile.ReadError, match="cut short"):
        list(iter_members(cut))
    with pytest.raises(tarfile.ReadError, match="cut short"):  # also where the cut member is skipped
        list(iter_members(cut, select=lambda name: False))
    damaged = bytearray(data)
    damaged[512 + 1024 + 10] ^= 0xFF  # the second member's header, past the first member's 800 bytes
    (tmp_path / "damaged.tar").write_bytes(bytes(damaged))
    with pytest.raises(tarfile.ReadError, match="damaged or truncated member header at byte 1536"):
        list(iter_members(tmp_path / "damaged.tar"))
    (tmp_path / "empty.tar").write_bytes(b"")
    with pytest.raises(tarfile.ReadError, match="empty file"):
        list(iter_members(tmp_path / "empty.tar"))
