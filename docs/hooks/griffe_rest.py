"""griffe extension for the API reference: the docstrings' few reStructuredText constructs, read as Markdown.

The docstrings are Google-style with two pieces of reST, as Sphinx and torch's own docstrings write them:
roles such as :func:`tipi_update` and ``.. math::`` blocks. This extension turns a role into inline code and a
math block into an arithmatex display block (``\\[ … \\]``), which MathJax typesets on the site. The source
files are not changed; ``help()`` and IDEs keep the docstrings as written.
"""

from __future__ import annotations

import re
import textwrap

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
