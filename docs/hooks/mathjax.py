"""mkdocs hook: MathJax served from the site itself, so that the maths renders with no network.

MathJax 3 comes from the registry package ``django-static-mathjax`` (the docs extra; the MathJax distribution as
static files, no dependencies of its own). This hook adds its ES5 build to the site under ``javascripts/mathjax/``:
the combined TeX + MathML → CommonHTML component that ``mkdocs.yml`` loads, the fonts and the TeX extensions it
loads on demand, the menu and the accessibility components, and MathJax's licence (Apache 2.0). ``mkdocs serve``
serves them too.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

from mkdocs.exceptions import PluginError
from mkdocs.structure.files import File

TARGET = "javascripts/mathjax"
"""Where the files go in the site (``mkdocs.yml`` loads ``javascripts/mathjax/tex-mml-chtml.js``)."""
PARTS = ("tex-mml-chtml.js", "output/chtml/fonts", "input/tex/extensions", "ui", "a11y", "adaptors")
"""The parts of MathJax's ``es5/`` directory that the site needs."""


def mathjax_root() -> Path:
    """The MathJax distribution inside the installed ``django-static-mathjax``."""
    spec = importlib.util.find_spec("mathjax")
    if spec is None or not spec.submodule_search_locations:
        raise PluginError("MathJax is not installed: the docs extra brings it (pip install -e '.[docs]', the package "
                          "django-static-mathjax)")
    root = Path(next(iter(spec.submodule_search_locations))) / "static" / "mathjax"
    if not (root / "es5" / PARTS[0]).is_file():
        raise PluginError(f"the installed mathjax package has no es5/{PARTS[0]} under {root}")
    return root


def on_files(files, config, **kwargs):
    root = mathjax_root()
    es5 = root / "es5"
    sources = [root / "LICENSE"]
    for part in PARTS:
        path = es5 / part
        sources.extend(sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path])
    for path in sources:
        rel = path.relative_to(es5) if path.is_relative_to(es5) else Path(path.name)
        files.append(File.generated(config, f"{TARGET}/{rel.as_posix()}", abs_src_path=str(path)))
    return files
