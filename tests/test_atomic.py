"""Atomic writes: a failed write leaves the old file and no temporary behind."""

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
