"""The Python blocks of the README and of the docs site run as written and print what the page says they print:
each ```python block is followed by a ```text block with its exact output."""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("**/*.md"))]
BLOCK = re.compile(r"```python\n(.*?)```\s*(?:```text\n(.*?)```)?", flags=re.S)
SNIPPETS = [(page, i, m.group(1), m.group(2)) for page in PAGES
            for i, m in enumerate(BLOCK.finditer(page.read_text()))]


def test_the_readme_and_the_quickstart_have_snippets():
    pages = {page.name for page, *_ in SNIPPETS}
    assert {"README.md", "quickstart.md"} <= pages


@pytest.mark.parametrize("page, i, code, expected", SNIPPETS,
                         ids=[f"{p.relative_to(ROOT)}-{i}" for p, i, *_ in SNIPPETS])
def test_snippet_prints_what_the_page_shows(page, i, code, expected, capsys):
    assert expected is not None, f"{page.name} snippet {i}: no ```text block with its output follows it"
    exec(compile(code, f"{page.name} snippet {i}", "exec"), {})
    assert capsys.readouterr().out == expected
