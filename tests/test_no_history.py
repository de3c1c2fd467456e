"""The project speaks of itself only: no tracked text file dates itself by work sittings or
ticket numbers.

Every file ``git ls-files`` lists is read (binary files are skipped) and each line is
matched against `PATTERN`; the test fails listing every ``path:line: text`` that matches.
What a file says belongs in the present tense (what the code is and does, and why); how
it came to be is what git's history is for.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# Built from parts so that this file does not match itself.
PATTERN = re.compile(r"(?i)\b(" + "sess" + r"ions?|" + "iss" + r"ue [0-9]+)\b")


def tracked_files() -> list[str]:
    out = subprocess.run(
        ["git", "ls-files", "-z"], cwd=REPO, capture_output=True, check=True
    ).stdout
    return [p for p in out.decode("utf-8", "surrogateescape").split("\0") if p]


def text_of(path: str) -> str | None:
    """The file's text, or None for a binary (or missing, e.g. deleted) file."""
    try:
        with open(os.path.join(REPO, path), "rb") as f:
            raw = f.read()
    except (FileNotFoundError, IsADirectoryError):
        return None
    if b"\0" in raw[:8192]:
        return None
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError:
        return None


def history_hits(paths) -> list[str]:
    hits = []
    for path in paths:
        text = text_of(path)
        if text is None:
            continue
        for number, line in enumerate(text.splitlines(), 1):
            if PATTERN.search(line):
                hits.append(f"{path}:{number}: {line.strip()[:160]}")
    return hits


def test_pattern_matches_what_it_should():
    # Samples built from parts, like PATTERN, so that this file does not match itself.
    for line in ("in Sess" + "ion 4 the", "two sess" + "ions", "see iss" + "ue 12",
                 "ISS" + "UE 3"):  # fmt: skip
        assert PATTERN.search(line), line
    for line in ("Known issues", "a sessionless check", "issues", "the issue of"):
        assert not PATTERN.search(line), line


@pytest.mark.skipif(
    shutil.which("git") is None or not os.path.isdir(os.path.join(REPO, ".git")),
    reason="needs git and the repository's .git",
)
def test_no_tracked_file_narrates_history():
    hits = history_hits(tracked_files())
    assert not hits, "history words in tracked files:\n" + "\n".join(hits)
