"""Atomic writes: a failed write leaves the old file and no temporary behind."""

import os
import stat

import pytest

from amber_env.atomic import atomic_write, atomic_write_text


def test_failed_write_keeps_old_content_and_leaves_no_temporary(tmp_path):
    target = tmp_path / "sub" / "table.json"
    atomic_write_text(target, "old\n")

    def boom(tmp):
        tmp.write_text("half")
        raise RuntimeError("crash mid-write")

    with pytest.raises(RuntimeError):
        atomic_write(target, boom)
    assert target.read_text() == "old\n"
    assert [p.name for p in target.parent.iterdir()] == ["table.json"]
    atomic_write_text(target, "new\n")
    assert target.read_text() == "new\n"


def test_atomic_write_gives_the_permissions_open_would(tmp_path):
    """Not mkstemp's owner-only 0o600: a sidecar or table others may read."""
    old = os.umask(0o022)
    try:
        path = atomic_write_text(tmp_path / "t.json", "{}\n")
        plain = tmp_path / "plain.json"
        plain.write_text("{}\n")
    finally:
        os.umask(old)
    assert stat.S_IMODE(path.stat().st_mode) == stat.S_IMODE(plain.stat().st_mode) == 0o644
