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


# ---------------------------------------------------------------- docs/configuration.md

KEY_TABLE_HEADER = re.compile(r"^\|\s*key\s*\|\s*default\s*\|\s*meaning\s*\|", re.MULTILINE)
DICT_ENTRY = "NAME"  # how docs/configuration.md spells the key of a mapping of sections


def _schema_keys() -> tuple[set[str], set[str]]:
    """(leaves, sections) of every profile key, from the typed dataclasses the loaders build.

    The dataclasses are what the loaders accept (an unknown key is refused), so they are the
    truth the page is checked against. A section type met a second time (a scenario's
    ``disturbance``) is one key that points back to where its keys are listed."""
    import dataclasses
    import types
    import typing

    from companion.profile import SECTIONS, Profile
    from sitl.config import SitlConfig

    leaves: set[str] = set()
    sections: set[str] = set()
    seen: set[type] = {SitlConfig}

    def section_of(tp: object) -> type | None:
        if typing.get_origin(tp) in (typing.Union, types.UnionType):
            inner = [a for a in typing.get_args(tp) if a is not type(None)]
            tp = inner[0] if len(inner) == 1 else None
        return tp if isinstance(tp, type) and dataclasses.is_dataclass(tp) else None

    def walk(cls: type, prefix: str) -> None:
        sections.add(prefix)
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            key, tp = f"{prefix}.{f.name}", hints[f.name]
            args = typing.get_args(tp)
            if typing.get_origin(tp) is dict and section_of(args[1]) is not None:
                sections.add(key)
                walk(args[1], f"{key}.{DICT_ENTRY}")
            elif (sub := section_of(tp)) is not None and sub not in seen:
                seen.add(sub)
                walk(sub, key)
            else:
                leaves.add(key)

    hints = typing.get_type_hints(Profile)
    seen.update(hints[name] for name in SECTIONS)
    for name in SECTIONS:
        walk(hints[name], name)
    walk(SitlConfig, "sitl")
    return leaves, sections


def _documented_keys(text: str) -> list[str]:
    """Keys in the first column of the page's key tables. A cell lists keys of one section:
    the first (and any other dotted one) in full, the rest by their last part."""
    keys: list[str] = []
    for header in KEY_TABLE_HEADER.finditer(text):
        for line in text[header.end() :].splitlines()[1:]:
            if not line.startswith("|"):
                break
            if line.startswith("|---"):
                continue
            cell = line.split("|")[1]
            parent = ""
            for name in re.findall(r"`([^`]+)`", cell):
                if "." in name:
                    parent = name.rsplit(".", 1)[0]
                    keys.append(name)
                else:
                    keys.append(f"{parent}.{name}")
    return keys


def _yaml_keys(doc: dict, prefix: str, leaves: set[str], out: set[str]) -> None:
    """Dotted keys a profile file sets, scenario names spelled as the page does."""
    for name, value in doc.items():
        key = f"{prefix}.{name}" if prefix else str(name)
        if prefix == "sitl.scenarios":
            key = f"{prefix}.{DICT_ENTRY}"
        if isinstance(value, dict) and key not in leaves:
            _yaml_keys(value, key, leaves, out)
        else:
            out.add(key)


def test_every_profile_key_is_documented_and_every_documented_key_exists() -> None:
    leaves, sections = _schema_keys()
    assert {"camera.focal_length_m", "servo.disturbance.tau_s", "sitl.camera.encoding"} <= leaves
    documented = _documented_keys((ROOT / "docs" / "configuration.md").read_text())
    assert len(documented) == len(set(documented)), "a key is listed twice"
    assert sorted(leaves - set(documented)) == [], "keys missing from docs/configuration.md"
    assert sorted(set(documented) - leaves - sections) == [], "listed keys that do not exist"


def test_every_key_the_shipped_profiles_set_is_documented() -> None:
    import yaml

    leaves, sections = _schema_keys()
    documented = set(_documented_keys((ROOT / "docs" / "configuration.md").read_text()))
    for path in sorted((ROOT / "config").glob("*.yaml")):
        used: set[str] = set()
        _yaml_keys(yaml.safe_load(path.read_text()), "", leaves, used)
        assert sorted(used - documented - sections) == [], path.name
