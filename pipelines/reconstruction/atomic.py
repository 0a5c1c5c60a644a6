"""Atomic file writes on top of `pipelines.io_formats.atomic_path` (temp file + os.replace).

A killed run therefore never leaves a half-written file under its final name, which is what
makes "the file exists" a safe test for "this step is done" when a run resumes.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Callable

from pipelines.io_formats import atomic_path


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
