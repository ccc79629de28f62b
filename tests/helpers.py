"""What several test files share: loading a repository script or bench, which are files, not packages."""

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def load_file(relpath: str):
    """The module in the repository file ``relpath`` (e.g. ``scripts/agent_probe.py``), freshly executed."""
    path = ROOT / relpath
    spec = importlib.util.spec_from_file_location(path.stem, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod
