"""The repository carries its own description of the model (docs/model.md) and cites nothing a
user cannot read: no file outside it, and every cited section of docs/model.md exists."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# Notes kept outside the repository; spelled apart so that this file does not match itself.
OUTSIDE = ("SPEC" + ".md", "MEASURED" + ".md", "../" + "shared")
CITATION = re.compile(r"docs/model\.md[\s#]+(?:sections?\s+)?(\d+)(?:\s*(?:-|and)\s*(\d+))?")


def _tracked_text_files() -> dict[str, str]:
    try:
        out = subprocess.run(
            ["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True, timeout=30
        ).stdout
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout")
    files = {}
    for name in out.decode().split("\0"):
        path = ROOT / name
        if name and path.is_file():
            try:
                files[name] = path.read_text(encoding="utf-8")
            except UnicodeDecodeError:
                continue  # binary (PNG, test data)
    return files


def test_no_tracked_file_cites_notes_outside_the_repository() -> None:
    hits = [
        f"{name}:{n}: {line.strip()}"
        for name, text in _tracked_text_files().items()
        for n, line in enumerate(text.splitlines(), 1)
        if any(word in line for word in OUTSIDE)
    ]
    assert hits == []


def test_every_cited_section_of_the_model_exists() -> None:
    files = _tracked_text_files()
    model = files["docs/model.md"]
    sections = {int(n) for n in re.findall(r"^## (\d+)\. ", model, flags=re.MULTILINE)}
    assert sections == set(range(1, 10))
    cited: dict[int, list[str]] = {}
    for name, text in files.items():
        for m in CITATION.finditer(text):
            first, last = int(m.group(1)), int(m.group(2) or m.group(1))
            for n in range(first, last + 1):
                cited.setdefault(n, []).append(name)
    assert cited, "no citation of docs/model.md found"
    missing = {n: names for n, names in cited.items() if n not in sections}
    assert missing == {}
