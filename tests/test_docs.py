"""The docs the repository carries: references into docs/ resolve, and nothing points outside the repo."""
import importlib.util
import re
import shlex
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
    """Relative links in README.md, docs/*.md and scenarios/README.md point at existing files,
    #anchors at headings."""
    for md in [ROOT / "README.md", *DOCS.glob("*.md"), ROOT / "scenarios" / "README.md"]:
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


# ------------------------------------------------------------------------------------------
# the README: its table of contents, its commands

README = ROOT / "README.md"


def _headings(text: str) -> list[tuple[int, str]]:
    """(level, text) of the Markdown headings outside code blocks."""
    out, fenced = [], False
    for line in text.splitlines():
        if line.startswith("```"):
            fenced = not fenced
        elif not fenced and (m := re.match(r"(#+) (.+)$", line)):
            out.append((len(m.group(1)), m.group(2)))
    return out


def test_readme_contents_list_every_section_and_resolve():
    """The README's "Contents" lists every ## and ### heading after it, in order, each entry
    an anchor GitHub gives that heading."""
    text = README.read_text(encoding="utf-8")
    toc = text.split("## Contents", 1)[1].split("\n## ", 1)[0]
    entries = re.findall(r"^\s*- \[(.+?)\]\(#([^)]+)\)$", toc, flags=re.M)
    heads = [h for lvl, h in _headings(text) if lvl in (2, 3) and h != "Contents"]
    heads = heads[[h for h in heads].index(entries[0][0]):] if entries else heads
    assert [t for t, _ in entries] == heads
    assert [a for _, a in entries] == [_anchor(h) for h in heads]


def _bash_lines(text: str) -> list[str]:
    """The lines of the README's ```bash blocks, backslash continuations joined."""
    blocks = re.findall(r"^```bash\n(.*?)^```", text, flags=re.M | re.S)
    lines = []
    for b in blocks:
        lines += [ln.strip() for ln in b.replace("\\\n", " ").splitlines() if ln.strip()]
    return lines


def _simple_commands(line: str) -> list[list[str]]:
    """A shell line split into its simple commands (at ; & && | and loop keywords), comments dropped."""
    lex = shlex.shlex(line, posix=True, punctuation_chars=True)
    lex.whitespace_split = True
    cmds, cur = [], []
    for tok in lex:
        if tok in {";", "&", "&&", "|", "||", ">", "<"} or tok in {"do", "done"}:
            if cur:
                cmds.append(cur)
            cur = [] if tok != ">" else ["<redirect>"]
            continue
        if cur == ["<redirect>"]:
            cur = []
            continue
        if not cur and re.match(r"\w+=", tok):  # a shell assignment (dump=$!)
            continue
        if tok in {"for", "wait", "sleep", "kill"} and not cur:
            cur = [tok]
            continue
        cur.append(tok)
    if cur:
        cmds.append(cur)
    return [c for c in cmds if c and c[0] not in {"<redirect>", "for", "wait", "sleep", "kill"}]


def _readme_commands() -> list[list[str]]:
    return [c for ln in _bash_lines(README.read_text(encoding="utf-8")) for c in _simple_commands(ln)]


def test_readme_wmr_cosim_commands_parse():
    """Every `wmr-cosim ...` in the README's bash blocks is accepted by the CLI's own parser (a
    real command, real options, values of the right type), and every repository file it names
    exists."""
    from wmr_cosim.cosim.cli import build_parser

    seen = 0
    for cmd in _readme_commands():
        if Path(cmd[0]).name != "wmr-cosim":
            continue
        argv = [a.replace("$k", "1") for a in cmd[1:]]
        try:
            build_parser().parse_args(argv)
        except SystemExit as e:
            pytest.fail(f"README: wmr-cosim {' '.join(argv)}: rejected by the parser (exit {e.code})")
        for a in argv:
            if re.match(r"(scenarios|studies|bus|tools|examples)/", a):
                assert (ROOT / a).exists(), f"README: wmr-cosim {' '.join(argv)}: no {a}"
        seen += 1
    assert seen >= 15


def test_readme_other_commands_exist():
    """The README's other commands: `python -m M` names an importable module, repository scripts
    and files exist, and every program is one the install or the documented tools provide."""
    known = {"python3", "python", "wmr-cosim", "rerun", "zcat", "sudo", "candump", "openssl", "chmod",
             "source", "pip"}
    for cmd in _readme_commands():
        prog = cmd[0]
        name = Path(prog).name
        if prog.startswith(".venv/bin/"):
            assert name in {"python", "pip", "wmr-cosim"}, cmd
        elif "/" in prog:
            assert (ROOT / prog).is_file(), f"README: {' '.join(cmd)}: no {prog}"
        else:
            assert name in known, f"README: unexpected program {prog!r} in {' '.join(cmd)}"
        if name.startswith("python") and "-m" in cmd:
            mod = cmd[cmd.index("-m") + 1]
            if mod not in {"venv", "pytest"}:
                assert importlib.util.find_spec(mod) is not None, f"README: python -m {mod}: no such module"
        for a in cmd[1:]:
            if re.match(r"(scenarios|studies|bus|tools|examples)/", a):
                assert (ROOT / a).exists(), f"README: {' '.join(cmd)}: no {a}"


def test_readme_command_table_lists_every_command():
    """The README's command table has one row per `wmr-cosim` subcommand, no more."""
    import argparse

    from wmr_cosim.cosim.cli import build_parser

    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    text = README.read_text(encoding="utf-8")
    table = text.split("## Commands and exit codes", 1)[1].split("\n## ", 1)[0]
    rows = re.findall(r"^\| `([a-z-]+)[ `]", table, flags=re.M)
    assert sorted(rows) == sorted(sub.choices)
    codes = re.findall(r"^\| (\d+(?: / \d+)?) \|", table, flags=re.M)
    assert codes == ["0", "1", "2", "3", "130 / 143"]
