"""Atomic file writes: a temporary file beside the target, renamed over it only when complete,
so no half-written checkpoint, shard, table or frame survives a crash."""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

__all__ = ["atomic_write", "atomic_write_text", "write_json"]


def atomic_write(path: str | os.PathLike[str], write: Callable[[Path], None]) -> Path:
    """Call ``write(tmp)`` on a temporary file next to ``path`` (parents created), then
    ``os.replace`` it onto ``path``; on any failure the temporary file is removed. The file
    gets the permissions ``open()`` would give it (``0o666`` less the umask), not
    ``mkstemp``'s owner-only ``0o600``."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp",
                                    dir=target.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        write(tmp)
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, target)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return target


def _umask() -> int:
    """The process umask (read by setting and restoring it: ``os`` has no getter)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def atomic_write_text(path: str | os.PathLike[str], text: str) -> Path:
    """:func:`atomic_write` of a text file."""
    def write(tmp: Path) -> None:
        tmp.write_text(text)
    return atomic_write(path, write)


def write_json(obj: Any, path: str | os.PathLike[str] | None = None, indent: int = 2) -> str:
    """``obj`` as indented JSON text, also written atomically to ``path`` when given."""
    text = json.dumps(obj, indent=indent)
    if path:
        atomic_write_text(path, text + "\n")
    return text
