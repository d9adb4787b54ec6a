"""Every ``hil …`` line in the code blocks of the README and docs/ is one the parser takes:
options may stand anywhere (before or after the positionals) on every command."""

from __future__ import annotations

import itertools
import shlex
from pathlib import Path

import pytest

from hil.cli import _parser

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def _hil_lines(path: Path, langs: tuple[str, ...]) -> list[tuple[int, str]]:
    """(line number, the arguments after ``hil``) of each command in a code block of one of
    ``langs`` ("" = a block without a language)."""
    out, lang, inside = [], "", False
    lines = path.read_text().splitlines()
    i = 0
    while i < len(lines):
        ln = lines[i]
        if ln.startswith("```"):
            inside, lang = (False, "") if inside else (True, ln[3:].strip())
        elif inside and lang in langs:
            start, text = i + 1, ln
            while text.endswith("\\") and i + 1 < len(lines):  # a continued line
                i += 1
                text = text[:-1] + " " + lines[i]
            for part in text.split("&&"):
                p = part.strip()
                for prefix in ("python3 -m hil ", "hil "):
                    if p.startswith(prefix):
                        out.append((start, p[len(prefix):]))
        i += 1
    return out


def _expand(words: list[str]) -> list[list[str]]:
    """``plant|controller`` in a usage line stands for each alternative."""
    alts = [w.split("|") if "|" in w and "=" not in w and not w.startswith("-") else [w]
            for w in words]
    return [list(c) for c in itertools.product(*alts)]


# the README's plain blocks are commands; docs/ also draws diagrams in plain blocks, so there
# only the blocks marked as shell count
CASES = [(f"{p.relative_to(ROOT)}:{n}", args) for p in DOCS
         for n, args in _hil_lines(p, ("", "bash", "sh", "console") if p.name == "README.md"
                                   else ("bash", "sh", "console"))]


def test_the_docs_have_hil_lines_to_check():
    assert len(CASES) > 25


@pytest.mark.parametrize("where, args", CASES, ids=[c[0] for c in CASES])
def test_every_documented_hil_line_parses(where, args):
    for argv in _expand(shlex.split(args, comments=True)):
        try:
            _parser().parse_args(argv)
        except SystemExit as e:
            pytest.fail(f"{where}: `hil {' '.join(argv)}` is refused by the parser (exit {e})")


@pytest.mark.parametrize("argv", [
    ["param", "set", "--expect-version", "3", "controller", "window=64"],
    ["param", "set", "controller", "window=64", "--expect-version", "3"],
    ["param", "set", "controller", "--expect-version", "3", "window=64"],
])
def test_options_anywhere(argv):
    a = _parser().parse_args(argv)
    assert (a.action, a.expect_version, a.words) == ("set", 3, ["controller", "window=64"])
