"""mkdocs hook: the source tree that the API reference is read from.

The wheel installs the repository's ``models/`` and ``train/`` as ``pitorch.models`` and ``pitorch.train``
(setuptools' ``package-dir``). griffe, which reads the docstrings for mkdocstrings, finds packages by their place
on disk, so this hook lays out the installed names under ``build/api-src`` as links to the checkout's
directories before the build: a copy of ``pitorch/`` with copies of ``models/`` and ``train/`` inside it (copies,
not links: griffe resolves a link and would look for the submodules beside its target).
"""

from __future__ import annotations

import shutil
from pathlib import Path

from mkdocs.plugins import event_priority

ROOT = Path(__file__).resolve().parents[2]
TREE = ROOT / "build" / "api-src"
PACKAGE_DIRS = {"models": ROOT / "models", "train": ROOT / "train"}


@event_priority(100)   # before mkdocstrings reads its paths (a fresh clone has no build/ yet)
def on_config(config, **kwargs):
    if TREE.exists():
        shutil.rmtree(TREE)
    skip = shutil.ignore_patterns("__pycache__", "*.pyc")
    shutil.copytree(ROOT / "pitorch", TREE / "pitorch", ignore=skip)
    for name, source in PACKAGE_DIRS.items():
        shutil.copytree(source, TREE / "pitorch" / name, ignore=skip)
    return config
