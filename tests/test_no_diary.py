"""The repository's docs, docstrings and comments describe the product, not its development.

Every tracked text file (``git ls-files``: ``*.py``, ``*.md``, ``*.toml``, ``*.service`` and
everything under ``deploy/``) is searched, case-insensitively, for development-history words:
work-session numbers ("session 5"; a zenoh session, ``session.put`` and the like are fine),
"previously", "the previous version", "now fixed", "used to be/poll/work", "an earlier run" and
anecdotes about the development machine ("with nothing else running"). A hit fails the test,
listed as ``file:line: text``. History belongs in git; a figure belongs in bench/RESULTS.md with
the command that reproduces it.

This file is not searched (it spells the patterns out), and :data:`ALLOWED` names the few lines
where a pattern's words describe the product itself.
"""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
SELF = Path(__file__).resolve().relative_to(REPO).as_posix()
SUFFIXES = (".py", ".md", ".toml", ".service")

PATTERNS = [
    re.compile(p, re.IGNORECASE)
    for p in (
        r"(?<!zenoh )\bsessions? [0-9]",
        r"\bprevious(ly| version)\b",
        r"\bnow fixed\b",
        r"\bused to (be|poll|work)\b",
        r"\bearlier run\b",
        r"\bnothing else (of ours )?running\b",
        r"\bon the 2-core machine\b",
    )
]

#: (path, text on the line): the words describe the product, not its development
ALLOWED = {
    # a log line of kcfed-sim demo about the user's own earlier demo run in the same folder
    ("kcfed/sim/demo.py", "removed the kept models of an earlier run for"),
}


def diary_lines(path: str, text: str) -> list[str]:
    """``path:line: text`` for every line of ``text`` that matches a pattern and is not allowed."""
    hits = []
    for number, line in enumerate(text.splitlines(), start=1):
        if not any(p.search(line) for p in PATTERNS):
            continue
        if any(path == where and words in line for where, words in ALLOWED):
            continue
        hits.append(f"{path}:{number}: {line.strip()}")
    return hits


def tracked_text_files() -> list[str]:
    try:
        out = subprocess.run(["git", "ls-files"], cwd=REPO, capture_output=True, text=True,
                             check=True, timeout=60).stdout
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout: no tracked files to search")
    return [f for f in out.splitlines()
            if (f.endswith(SUFFIXES) or f.startswith("deploy/")) and f != SELF]


def test_the_patterns_catch_diary_words_and_spare_zenoh_sessions() -> None:
    diary = [
        "Measured in session 5 (bench/RESULTS.md, session 4).",
        "Sessions 2-3 kept every reply.",
        "The previous version of this page used reduced sizes.",
        "It previously polled; this is now fixed.",
        "The head of the queue used to poll every 0.5 ms.",
        "An earlier run of the same script gave 2.6 MB.",
        "82 s on the 2-core machine with nothing else running.",
    ]
    product = [
        "The zenoh session is opened once, at the entry point, and passed down.",
        "The server sends tasks with session.put (Session.put: same QoS).",
        "Every client session costs the server about 0.26 MB; a zenoh session 2 clients share.",
        "kcfed-server --state resumes the rounds completed before the restart.",
    ]
    assert len(diary_lines("x.md", "\n".join(diary))) == len(diary)
    assert diary_lines("x.md", "\n".join(product)) == []
    assert diary_lines("kcfed/sim/demo.py", 'log.info("removed the kept models of an earlier run'
                                            ' for %s", x)') == []
    assert diary_lines("kcfed/other.py", "removed the kept models of an earlier run for") != []


def test_no_development_history_in_docs_docstrings_or_comments() -> None:
    files = tracked_text_files()
    assert "README.md" in files
    hits: list[str] = []
    for f in files:
        path = REPO / f
        if not path.is_file():
            continue  # deleted in the work tree, not yet in the index
        try:
            text = path.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            continue
        hits += diary_lines(f, text)
    assert not hits, ("development-history words (describe the product as it is; history is "
                      "in git):\n" + "\n".join(hits))
