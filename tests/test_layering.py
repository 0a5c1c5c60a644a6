"""The core package (`o3d_geotr`: model, ops, registration, API) stands on its own: it
imports nothing from `pipelines/`, the applications built on it."""
import ast
import subprocess
import sys
from pathlib import Path

CORE = Path(__file__).resolve().parents[1] / "o3d_geotr"


def _imported_modules(path: Path) -> list[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names += [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.append(node.module)
    return names


def test_core_sources_import_nothing_from_pipelines():
    offenders = [f"{path.relative_to(CORE.parent)}: {name}"
                 for path in sorted(CORE.rglob("*.py"))
                 for name in _imported_modules(path)
                 if name == "pipelines" or name.startswith("pipelines.")]
    assert offenders == []


def test_importing_the_core_loads_no_pipelines_module():
    code = ("import sys, o3d_geotr, o3d_geotr.api, o3d_geotr.baselines; "
            "print(sorted(m for m in sys.modules if m.split('.')[0] == 'pipelines'))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=CORE.parent, check=True).stdout.strip()
    assert out == "[]"
