"""Resume bookkeeping: which stage outputs in an out folder are complete, and for what.

Each finished step writes `.state/<name>.json` holding a key (hash of its inputs and the
settings it depends on, chained through earlier stages) and its report. A step is redone
when its record is missing or its key differs; later stages chain the key, so changing
e.g. the back-end keeps the fragments and redoes registration onwards.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any, Mapping, Sequence

from ..atomic import write_json_atomic
from .config import ReconstructionConfig

STATE_FOLDER = ".state"


def stage_key(previous: str, config: ReconstructionConfig, settings: Sequence[str],
              extra: Any = None) -> str:
    """Hash of the previous stage's key, the named config settings and `extra` inputs."""
    flat = config.to_open3d()
    content = {"previous": previous, "settings": {k: flat[k] for k in settings},
               "extra": extra}
    return hashlib.sha256(json.dumps(content, sort_keys=True).encode()).hexdigest()


class RunState:
    """Reads and writes the step records of one out folder."""

    def __init__(self, out: Path):
        self.folder = Path(out) / STATE_FOLDER

    def claim(self) -> None:
        """Mark the out folder as a reconstruction's before anything else is written, so
        that a run killed at any point can be resumed (see `check_out_folder`)."""
        self.folder.mkdir(parents=True, exist_ok=True)

    def done(self, name: str, key: str, outputs: Sequence[Path] = ()) -> dict[str, Any] | None:
        """The stored report if step `name` finished with `key` and its outputs exist."""
        try:
            record = json.loads((self.folder / f"{name}.json").read_text())
        except (FileNotFoundError, json.JSONDecodeError):
            return None
        if record.get("key") != key or not all(Path(p).exists() for p in outputs):
            return None
        return record["report"]

    def mark(self, name: str, key: str, report: Mapping[str, Any]) -> None:
        """Record that step `name` finished with `key`."""
        write_json_atomic(self.folder / f"{name}.json", {"key": key, "report": dict(report)})


def check_out_folder(out: Path) -> None:
    """Refuse a non-empty folder that holds no earlier run (protects unrelated files)."""
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} is a file; pass a folder")
    if out.is_dir() and any(out.iterdir()) and not (out / STATE_FOLDER).is_dir():
        raise ValueError(f"--out {out} is not empty and holds no earlier reconstruction; pass "
                         "a new or empty folder")


def remove_stale_temporaries(out: Path) -> int:
    """Delete temporary files a killed run left (`.<name>.<random>.tmp.<ext>`); count them."""
    stale = [p for p in Path(out).rglob(".*.tmp*") if p.is_file()]
    for path in stale:
        path.unlink()
    return len(stale)
