"""griffe extension for the API reference: the docstrings' few reStructuredText constructs, read as Markdown.

The docstrings are Google-style with two pieces of reST, as Sphinx and torch's own docstrings write them:
roles such as :func:`tipi_update` and ``.. math::`` blocks. This extension turns a role into inline code and a
math block into an arithmatex display block (``\\[ … \\]``), which MathJax typesets on the site. The source
files are not changed; ``help()`` and IDEs keep the docstrings as written.
"""

from __future__ import annotations

import re
import textwrap
from pathlib import Path

import griffe

ROLE = re.compile(r":(?:func|class|meth|mod|data|attr|exc|obj):`~?([^`]+)`")
MATH = re.compile(r"^(?P<indent>[ \t]*)\.\. math::[ \t]*\n(?P<body>(?:(?P=indent)[ \t]+\S.*\n?|[ \t]*\n)+)", re.M)


def rest_to_markdown(text: str) -> str:
    """Roles to inline code, ``.. math::`` blocks to display maths."""
    def display(m: re.Match) -> str:
        body = textwrap.dedent(m.group("body")).strip("\n")
        indent = m.group("indent")
        return f"{indent}\\[\n" + textwrap.indent(body, indent) + f"\n{indent}\\]\n\n"

    return ROLE.sub(r"`\1`", MATH.sub(display, text))


class RestMarkup(griffe.Extension):
    """Applies :func:`rest_to_markdown` to every docstring griffe loads."""

    def on_object(self, *, obj, **kwargs) -> None:
        if obj.docstring is not None:
            obj.docstring.value = rest_to_markdown(obj.docstring.value)


ROOT = Path(__file__).resolve().parents[2]
API_TREE = ROOT / "build" / "api-src"
"""Where docs/hooks/api_sources.py lays out the installed package names for griffe."""


def repository_path(path: Path) -> Path:
    """The repository's own file behind a file of the laid-out tree: ``build/api-src/pitorch/models/x.py`` is
    ``models/x.py``, ``build/api-src/pitorch/train/x.py`` is ``train/x.py``, ``build/api-src/pitorch/x.py`` is
    ``pitorch/x.py``; any other path is returned as it is."""
    try:
        rel = path.resolve().relative_to(API_TREE.resolve())
    except ValueError:
        return path
    parts = rel.parts
    if len(parts) >= 2 and parts[0] == "pitorch" and parts[1] in ("models", "train"):
        parts = parts[1:]
    return ROOT.joinpath(*parts)


class RepositoryPaths(griffe.Extension):
    """Names each module's file by its place in the repository, not in the laid-out tree griffe read it from, so
    that the API pages' "Source code in …" names ``pitorch/optim/tipi.py`` or ``models/forward.py``. The source
    lines are registered under the new path too (the files are the same bytes)."""

    def on_package(self, *, pkg, **kwargs) -> None:
        lines = pkg.lines_collection
        todo = [pkg]
        while todo:
            mod = todo.pop()
            old = mod._filepath
            if isinstance(old, Path):
                new = repository_path(old)
                if new != old:
                    if old in lines:
                        lines[new] = lines[old]
                    mod._filepath = new
            todo.extend(m for m in mod.modules.values() if not m.is_alias)
