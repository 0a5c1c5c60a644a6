"""On-disk cache of per-pair registration results, keyed by inputs and settings.

A key is the SHA-256 of the two point-cloud files' bytes, the kind of registration, its
settings and its initial guess, so a cached answer is reused only for exactly the same
question; a killed run resumes without recomputing finished pairs.
"""
from __future__ import annotations

import functools
import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np

from ..atomic import write_json_atomic

# Bumped when what a record holds or how it is computed changes; old records are then unused.
CACHE_VERSION = 2


@functools.lru_cache(maxsize=None)
def file_digest(path: Path, size: int, mtime_ns: int) -> str:
    """SHA-256 of a file's bytes (memoised per size and modification time)."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def digest_of(path: Path) -> str:
    """SHA-256 of the file at `path`."""
    stat = path.stat()
    return file_digest(path.resolve(), stat.st_size, stat.st_mtime_ns)


class PairCache:
    """JSON records `<folder>/<key>.json` holding transformation, information and flags."""

    def __init__(self, folder: Path):
        self.folder = Path(folder)

    def key(self, kind: str, source: Path, target: Path, settings: dict[str, Any],
            init: np.ndarray | None = None) -> str:
        """Cache key for registering `source` onto `target`."""
        question = {"version": CACHE_VERSION, "kind": kind, "source": digest_of(source),
                    "target": digest_of(target),
                    "settings": settings,
                    "init": None if init is None else np.asarray(init).round(12).tolist()}
        return hashlib.sha256(json.dumps(question, sort_keys=True).encode()).hexdigest()

    def get(self, key: str) -> dict[str, Any] | None:
        """The cached record for `key`, or None (a corrupt record counts as missing)."""
        path = self.folder / f"{key}.json"
        try:
            record = json.loads(path.read_text())
        except (FileNotFoundError, json.JSONDecodeError):
            return None
        return _with_arrays(record)

    def put(self, key: str, transformation: np.ndarray, information: np.ndarray | None = None,
            **fields: Any) -> dict[str, Any]:
        """Store a result (atomically) and return it as `get` would."""
        record = {"transformation": np.asarray(transformation).tolist(), **fields}
        if information is not None:
            record["information"] = np.asarray(information).tolist()
        write_json_atomic(self.folder / f"{key}.json", record)
        return _with_arrays(record)


def _with_arrays(record: dict[str, Any]) -> dict[str, Any]:
    """`record` with its matrices as numpy arrays (JSON holds them as nested lists)."""
    return {name: np.array(value) if name in ("transformation", "information") else value
            for name, value in record.items()}
