"""The docs the repository carries: references into docs/ resolve, and nothing points outside the repo."""
import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"

# Paths a user who clones the repository does not have.
OUTSIDE = re.compile(r"/wor[k]/|\.\./shared|\bERRATA\b|DESIGN\.md|facts/CAN\.md")  # [k]: this line must not match itself


def _tracked() -> list[str]:
    try:
        out = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout")
    return [p for p in out.splitlines() if (ROOT / p).is_file()]


def _sections() -> set[str]:
    """Section ids of docs/errata.md: "## M1. ..." -> "M1"."""
    text = (DOCS / "errata.md").read_text(encoding="utf-8")
    return set(re.findall(r"^## ([A-Z]\d+)\. ", text, flags=re.M))


def _anchor(heading: str) -> str:
    """GitHub's anchor of a Markdown heading."""
    h = re.sub(r"[^\w\- ]", "", heading.strip().lower())
    return h.replace(" ", "-")


def test_no_tracked_file_points_outside_the_repository():
    bad = []
    for p in _tracked():
        if p == "tests/test_docs.py":
            continue
        try:
            text = (ROOT / p).read_text(encoding="utf-8")
        except UnicodeDecodeError:
            continue
        for n, line in enumerate(text.splitlines(), 1):
            if OUTSIDE.search(line):
                bad.append(f"{p}:{n}: {line.strip()}")
    assert not bad, "\n".join(bad)


def test_errata_section_references_exist():
    """Every "docs/errata.md X1" (or "docs/errata.md, section X1", "X1-X3") names a real section."""
    sections = _sections()
    assert {"M1", "T2", "C6", "K1", "F1"} <= sections
    ref = re.compile(r"docs/errata\.md(?:,? (?:section )?|#)?\s*([A-Z]\d+)(?:\s*-\s*([A-Z]\d+))?")
    missing = []
    for p in _tracked():
        if p == "tests/test_docs.py":  # its docstring shows the forms
            continue
        try:
            text = (ROOT / p).read_text(encoding="utf-8")
        except UnicodeDecodeError:
            continue
        for m in ref.finditer(text):
            for sec in filter(None, m.groups()):
                if sec not in sections:
                    missing.append(f"{p}: {m.group(0)}")
    assert not missing, "\n".join(missing)


def test_links_inside_docs_resolve():
    """Relative links in docs/*.md and scenarios/README.md point at existing files, #anchors at headings."""
    for md in [*DOCS.glob("*.md"), ROOT / "scenarios" / "README.md"]:
        text = md.read_text(encoding="utf-8")
        for target in re.findall(r"\]\(([^)\s]+)\)", text):
            if re.match(r"[a-z]+://", target):
                continue
            path, _, frag = target.partition("#")
            dest = (md.parent / path).resolve() if path else md
            assert dest.exists(), f"{md.name}: broken link {target}"
            if frag and dest.suffix == ".md":
                heads = re.findall(r"^#+ (.+)$", dest.read_text(encoding="utf-8"), flags=re.M)
                assert frag in {_anchor(h) for h in heads}, f"{md.name}: no heading for #{frag} in {dest.name}"
