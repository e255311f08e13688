"""Docstrings and comments cite only documents that ship in the repository (docs/, models/)."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
CHECKED = ["training", "tests/training", "tests/hil", "firmware_bridge", "tests/firmware_bridge"]
MD = re.compile(r"(?<![\w./-])((?:\.\./)*[\w./-]+\.md)\b")


def test_every_cited_document_ships():
    missing = []
    for folder in CHECKED:
        for path in sorted((ROOT / folder).rglob("*.py")):
            for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
                for ref in MD.findall(line):
                    if ref.startswith("../") or not (ROOT / ref).is_file():
                        missing.append(f"{path.relative_to(ROOT)}:{n}: {ref}")
    assert not missing, "cite docs/paper.md, docs/rplidar.md, docs/kobuki.md ...:\n" + "\n".join(missing)
