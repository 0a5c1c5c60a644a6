"""Atomic file writes: a temporary file beside the target, then `os.replace`.

A killed run therefore never leaves a half-written file under its final name, which is what
makes "the file exists" a safe test for "this step is done" when a run resumes.
"""
from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any, Callable, Iterator


def _current_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside `path` (same suffix); on success it replaces `path`.

    The suffix is kept so that writers choosing the format by extension (Open3D) work.
    On error the temporary file is removed and `path` is left untouched.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}",
                               dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.chmod(tmp_path, 0o666 & ~_current_umask())   # mkstemp makes 0600; keep the usual mode
        os.replace(tmp_path, path)
    finally:
        tmp_path.unlink(missing_ok=True)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write `text` to `path` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_bytes_atomic(path: str | Path, data: bytes) -> None:
    """Write `data` to `path` atomically."""
    with atomic_path(path) as temporary:
        temporary.write_bytes(data)


def write_json_atomic(path: str | Path, data: Any) -> None:
    """Write `data` as indented, key-sorted JSON (stable bytes) to `path` atomically."""
    write_bytes_atomic(path, (json.dumps(data, indent=2, sort_keys=True) + "\n").encode())


def write_with_open3d(path: str | Path, writer: Callable[[str], bool | None]) -> None:
    """Run an Open3D writer atomically; raise OSError if it fails.

    Some Open3D writers (`write_pose_graph`) return None, so success is "not False and a
    non-empty file was written".
    """
    with atomic_path(path) as temporary:
        if writer(str(temporary)) is False or temporary.stat().st_size == 0:
            raise OSError(f"Open3D could not write {path}")
