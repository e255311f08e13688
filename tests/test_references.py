"""The repository stands alone: no file cites a document it does not contain, or a folder beside the checkout.

Every tracked text file (code, docs, configs) is read; a cited `*.md` must resolve, inside the tree, from the
repository root, from the citing file's folder, or from docs/ (the docs cite each other by bare name).
"""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TEXT_SUFFIXES = {".py", ".md", ".toml", ".service", ".cfg", ".txt", ".yml", ".yaml"}
MD = re.compile(r"(?<![\w./-])((?:\.\./)*[\w./-]+\.md)\b")
SHARED = "/".join(("..", "shared"))  # spelled in pieces so that this file does not cite it either
OUTSIDE = re.compile(re.escape(SHARED))


def _tracked_text_files() -> list[Path]:
    out = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True)
    if out.returncode != 0:
        pytest.skip("not a git checkout")
    files = [ROOT / f for f in out.stdout.splitlines()]
    return [f for f in files if (f.suffix in TEXT_SUFFIXES or f.name in ("Makefile", "run")) and f.is_file()]


def dangling_references(path: Path, text: str) -> list[str]:
    """The citations in `text` (the contents of `path`) that point outside the tree or at no file."""
    bad = []
    for n, line in enumerate(text.splitlines(), 1):
        if OUTSIDE.search(line):
            bad.append(f"{path}:{n}: {OUTSIDE.search(line).group(0)}")
        for ref in MD.findall(line):
            if not any(_inside(base / ref) for base in (ROOT, path.parent, ROOT / "docs")):
                bad.append(f"{path}:{n}: {ref}")
    return bad


def _inside(candidate: Path) -> bool:
    resolved = candidate.resolve()
    return resolved.is_file() and resolved.is_relative_to(ROOT)


def test_the_scan_sees_a_dangling_reference(tmp_path):
    probe = ROOT / "docs" / "probe" ".md"
    gone = "paper" + "-errata.md"
    text = f"see {SHARED}/reference/rplidar.md, {gone} and docs/rplidar.md (hazard 3), kobuki.md\n"
    bad = dangling_references(probe, text)
    assert [b.split(": ", 1)[1] for b in bad] == [SHARED, f"{SHARED}/reference/rplidar.md", gone]


def test_no_file_cites_what_the_repository_does_not_contain():
    files = _tracked_text_files()
    assert len(files) > 50, "the scan found almost no files: it would prove nothing"
    missing = []
    for path in files:
        if path == Path(__file__).resolve():
            continue  # its probe strings are made to look like dangling references
        try:
            text = path.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            continue
        missing += [b.replace(str(ROOT) + "/", "") for b in dangling_references(path, text)]
    assert not missing, "cite docs/ (paper.md, rplidar.md, kobuki.md, ...):\n" + "\n".join(missing)
