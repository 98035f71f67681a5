"""The repository documents itself: no pointer to files a user does not have (the key tables
of the docs are checked against the config declarations in test_schema.py)."""

import re
from pathlib import Path

from diffdem.cli import build_parser

ROOT = Path(__file__).parents[1]
OUTSIDE = re.compile(r"\.\./shared|PHYSICS\.md|DROP\.md|BOWL\.md|STYLE\.md")


def test_nothing_points_outside_the_repository():
    files = [ROOT / "README.md", *ROOT.glob("docs/*.md"), *ROOT.glob("src/diffdem/**/*.py"),
             *ROOT.glob("src/diffdem/data/*.toml")]
    offenders = [f"{p.relative_to(ROOT)}:{k}" for p in files
                 for k, line in enumerate(p.read_text().splitlines(), 1) if OUTSIDE.search(line)]
    assert not offenders, offenders
    for action in build_parser()._subparsers._group_actions[0].choices.values():
        assert not OUTSIDE.search(action.format_help())


def test_readme_links_to_docs_resolve():
    for target in re.findall(r"\]\((docs/[^)#]+)", (ROOT / "README.md").read_text()):
        assert (ROOT / target).is_file(), target


def test_readme_results_blocks_are_the_ones_the_results_files_give():
    """The README's measured numbers are written from the results files (docs/write_results.py),
    never typed: a block that differs means a study was re-run and the README not rewritten."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("write_results", ROOT / "docs" /
                                                  "write_results.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    text = (ROOT / "README.md").read_text()
    assert "<!-- results: drop_study -->" in text
    for page in mod.PAGES:  # the README and the docs pages that hold results blocks
        text = (ROOT / page).read_text()
        assert mod.rewrite(text) == text, f"{page}: run: python docs/write_results.py"
    # a new, empty block is filled in place and does not swallow the text up to the next one
    mod.BLOCKS.update(one=lambda root: "1", two=lambda root: "2")
    new = ("<!-- results: one -->\n<!-- /results -->\nkept\n<!-- results: two -->\nold\n"
           "<!-- /results -->\n")
    assert mod.rewrite(new) == ("<!-- results: one -->\n1\n<!-- /results -->\nkept\n"
                                "<!-- results: two -->\n2\n<!-- /results -->\n")


def test_the_readme_is_a_first_screen():
    """What diffdem is, a picture, the two commands, what it does, the headline figures: at
    most 150 lines of at most 100 characters (a markdown table row may run longer)."""
    lines = (ROOT / "README.md").read_text().splitlines()
    assert len(lines) <= 150, len(lines)
    long = [(k + 1, len(line)) for k, line in enumerate(lines)
            if len(line) > 100 and not line.startswith("|")]
    assert not long, long


def test_docs_prose_is_at_most_100_characters_wide():
    """The README and every docs page read in a terminal: prose lines of at most 100
    characters (tables, code blocks and pictures as they are)."""
    pages = [ROOT / "README.md", ROOT / "benchmarks" / "README.md", *ROOT.glob("docs/*.md")]
    long = []
    for page in pages:
        fence = False
        for k, line in enumerate(page.read_text().splitlines()):
            if line.lstrip().startswith("```"):
                fence = not fence
            elif not fence and len(line) > 100 and not line.lstrip().startswith(("|", "![")):
                long.append(f"{page.relative_to(ROOT)}:{k + 1} ({len(line)})")
    assert not long, long
