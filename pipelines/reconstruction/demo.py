"""The embedded default input: a small synthetic RGB-D sequence, generated once and cached.

`o3d-geotr reconstruct` without INPUT runs on it. The hook is
`pipelines.synthetic.generate_demo_sequence(folder)`, which must write an RGB-D sequence in
the Redwood layout (color/, depth/, camera_intrinsic.json) into `folder`. It is generated
into `<cache>.partial` and renamed, so an interrupted generation is never taken as done.
Cache: $O3D_GEOTR_CACHE/demo_sequence, default ~/.cache/o3d_geotr/demo_sequence.
"""
from __future__ import annotations

import os
import shutil
from pathlib import Path

CACHE_VARIABLE = "O3D_GEOTR_CACHE"


def demo_cache_folder() -> Path:
    """Where the demo sequence is (or will be) cached."""
    root = os.environ.get(CACHE_VARIABLE) or Path.home() / ".cache" / "o3d_geotr"
    return Path(root) / "demo_sequence"


def demo_sequence(folder: str | Path | None = None) -> Path:
    """Path of the demo RGB-D sequence, generating it on first use."""
    folder = Path(folder) if folder is not None else demo_cache_folder()
    if (folder / "depth").is_dir():
        return folder
    try:
        from pipelines.synthetic import generate_demo_sequence
    except ImportError:
        raise ValueError("no INPUT given and the demo sequence generator "
                         "(pipelines.synthetic.generate_demo_sequence) is not available; "
                         "pass an RGB-D folder or a fragment folder as INPUT") from None
    partial = folder.with_name(folder.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    generate_demo_sequence(partial)
    os.replace(partial, folder)
    return folder
