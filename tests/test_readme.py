"""The README stays what a newcomer reads in five minutes: at most 200 lines, starting with the two commands, no
issue numbers, and every local link resolves."""

from __future__ import annotations

import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
README = (REPO / "README.md").read_text(encoding="utf-8")


def test_readme_is_at_most_200_lines():
    assert len(README.splitlines()) <= 200, len(README.splitlines())


def test_readme_starts_with_the_two_commands():
    first_block = README[README.index("```"):].split("```")[1]
    assert first_block.split() == ["make", "demo", "make", "test"]


def test_readme_names_no_issue_numbers_or_sessions():
    assert not re.search(r"(issue|#)\s*\d+", README, flags=re.I)
    assert not re.search(r"this (round|session)|the earlier host", README, flags=re.I)


def test_readme_links_resolve():
    for target in re.findall(r"\]\(([^)#]+)\)", README):
        if "://" not in target:
            assert (REPO / target).exists(), target
