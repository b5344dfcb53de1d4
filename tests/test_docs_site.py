"""The docs site as a reader sees it: the API pages' examples are code blocks, their sources are named by the
repository's files, and the maths is typeset from the site itself (no network)."""

import importlib.util
from pathlib import Path

import pytest

griffe = pytest.importorskip("griffe")
yaml = pytest.importorskip("yaml")

ROOT = Path(__file__).resolve().parents[1]
HOOKS = ROOT / "docs" / "hooks"


def _hook(name: str):
    spec = importlib.util.spec_from_file_location(f"docs_hook_{name}", HOOKS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _objects(obj):
    yield obj
    for member in obj.members.values():
        if not member.is_alias:
            yield from _objects(member)


@pytest.mark.parametrize("package", ["pitorch", "models", "train"])
def test_every_doctest_in_a_docstring_sits_in_an_examples_section(package):
    """griffe renders ``>>>`` lines as code only in an ``Examples:`` section; anywhere else (``Example:`` is an
    admonition) they become one run-on paragraph of quoted prose."""
    root = griffe.load(package, search_paths=[ROOT], docstring_parser="google", allow_inspection=False)
    bad = []
    for obj in _objects(root):
        if obj.docstring is None:
            continue
        for section in obj.docstring.parsed:
            if section.kind.value == "examples":
                continue
            text = section.value if isinstance(section.value, str) else getattr(section.value, "contents", "")
            if isinstance(text, str) and any(line.lstrip().startswith(">>>") for line in text.splitlines()):
                bad.append(f"{obj.path} ({section.kind.value} section)")
    assert not bad, f"doctests outside an Examples: section: {bad}"


@pytest.mark.parametrize("laid_out,repository", [
    ("pitorch/optim/tipi.py", "pitorch/optim/tipi.py"),
    ("pitorch/models/forward.py", "models/forward.py"),
    ("pitorch/train/loop.py", "train/loop.py"),
    ("pitorch/models/bodies/world.py", "models/bodies/world.py"),
])
def test_the_api_pages_name_the_repositorys_files(laid_out, repository):
    hooks = _hook("griffe_rest")
    assert hooks.repository_path(hooks.API_TREE / laid_out) == ROOT / repository
    assert (ROOT / repository).is_file()
    assert hooks.repository_path(ROOT / "README.md") == ROOT / "README.md"


def test_the_site_loads_no_script_or_style_from_the_network_and_mathjax_is_installed():
    config = yaml.load((ROOT / "mkdocs.yml").read_text(), Loader=yaml.BaseLoader)
    assets = [*config.get("extra_javascript", []), *config.get("extra_css", [])]
    assert not [a for a in assets if "://" in str(a)]
    mathjax = _hook("mathjax")
    assert f"{mathjax.TARGET}/{mathjax.PARTS[0]}" in assets
    root = mathjax.mathjax_root()
    assert (root / "es5" / "output" / "chtml" / "fonts" / "woff-v2").is_dir()
