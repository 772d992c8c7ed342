"""rpl_jax.files: atomic writes (whole new file or the old one kept, no temporary left behind)."""

import os
import stat

import pytest

from rpl_jax.files import atomic_open, atomic_write_bytes


def test_write_makes_folders_and_replaces_whole(tmp_path):
    path = tmp_path / "a" / "b" / "out.bin"
    atomic_write_bytes(path, b"first")
    assert path.read_bytes() == b"first"
    with atomic_open(path) as f:
        f.write(b"second, ")
        assert path.read_bytes() == b"first"  # the old contents until the block ends
        f.write(b"longer")
    assert path.read_bytes() == b"second, longer"
    assert os.listdir(path.parent) == ["out.bin"]


@pytest.mark.parametrize("error", [RuntimeError, KeyboardInterrupt])
def test_failed_write_keeps_the_old_file_and_no_temporary(tmp_path, error):
    path = tmp_path / "out.bin"
    path.write_bytes(b"old")
    with pytest.raises(error):
        with atomic_open(path) as f:
            f.write(b"half")
            raise error("stop")
    assert path.read_bytes() == b"old" and os.listdir(tmp_path) == ["out.bin"]
    with pytest.raises(RuntimeError):  # nothing there before: nothing there after
        with atomic_open(tmp_path / "new.bin"):
            raise RuntimeError("stop")
    assert os.listdir(tmp_path) == ["out.bin"]


def test_mode_follows_the_umask_like_open(tmp_path):
    old = os.umask(0o027)
    try:
        atomic_write_bytes(tmp_path / "f", b"x")
        with open(tmp_path / "g", "wb"):
            pass
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "f").stat().st_mode) == stat.S_IMODE((tmp_path / "g").stat().st_mode) == 0o640
