"""The documentation covers the public API and the pages the README links to exist."""

import pathlib
import re

import qsr_kinematics

DOCS = pathlib.Path(__file__).parent.parent / "docs"


def test_api_md_lists_every_public_name():
    text = (DOCS / "api.md").read_text()
    missing = [n for n in qsr_kinematics.__all__ if f"`{n}" not in text]
    assert not missing, f"docs/api.md lacks {missing}"


def test_readme_links_resolve():
    readme = (DOCS.parent / "README.md").read_text()
    for link in re.findall(r"\]\((docs/[^)]+)\)", readme):
        assert (DOCS.parent / link).exists(), link


def test_api_md_lists_every_public_perception_name():
    import perception

    text = (DOCS / "api.md").read_text()
    missing = [n for n in perception.__all__ if f"`{n}" not in text]
    assert not missing, f"docs/api.md lacks {missing}"


def test_api_md_generated_blocks_are_current():
    """Regenerating docs/api.md's generated blocks from the code changes nothing (so the tables cannot drift)."""
    import sys

    sys.path.insert(0, str(DOCS / "tools"))
    try:
        import api_core
    finally:
        sys.path.remove(str(DOCS / "tools"))
    text = (DOCS / "api.md").read_text()
    assert api_core.regenerated(text) == text, "docs/api.md is out of date: run .venv/bin/python docs/tools/api_core.py --write"
