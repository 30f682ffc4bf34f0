"""README.md is a front page: under 12 KB, naming every document in docs/ (and none that is not there), and its
results block gives the commands that produce its numbers."""

from __future__ import annotations

import re

from source_tree import ROOT

README = ROOT / "README.md"
MAX_BYTES = 12_000


def test_the_readme_stays_under_12_kb():
    size = len(README.read_bytes())
    assert size < MAX_BYTES, f"README.md is {size} bytes; move detail into docs/ and link it"


def test_the_readme_names_every_document_and_only_documents_that_exist():
    named = set(re.findall(r"docs/([A-Z0-9_]+\.md)", README.read_text()))
    present = {p.name for p in (ROOT / "docs").glob("*.md")}
    assert named == present, f"not named: {sorted(present - named)}; missing: {sorted(named - present)}"


def test_every_result_names_the_command_that_gives_it():
    text = README.read_text()
    results = text.split("## Results", 1)[1].split("\n## ", 1)[0]
    bullets = [b for b in results.split("\n- ")[1:]]
    assert len(bullets) >= 3
    for bullet in bullets:
        assert re.search(r"`fasm [a-z]", " ".join(bullet.split())), f"a result without its command: {bullet[:80]}"
