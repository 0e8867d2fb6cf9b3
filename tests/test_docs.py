"""The documentation stays true to the code.

The repository carries its own description of the model (docs/model.md) and cites nothing a
user cannot read: no file outside it, and every cited section of docs/model.md exists.
docs/configuration.md lists exactly the profile keys the loaders accept. Every command the
README shows exists and answers --help; its figure and every relative link resolve."""

from __future__ import annotations

import os
import re
import subprocess
import sys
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


# ---------------------------------------------------------------- README.md

FENCE = re.compile(r"^```[a-z]*\n(.*?)^```", re.MULTILINE | re.DOTALL)
IMAGE = re.compile(r"!\[[^\]]*\]\(([^)\s]+)\)")
LINK = re.compile(r"(?<!!)\[[^\]]*\]\(([^)\s]+)\)")


def _readme() -> str:
    return (ROOT / "README.md").read_text(encoding="utf-8")


def _entry_point(name: str) -> list[str]:
    """How to start a console script of this project: the one installed beside this Python
    (as `.venv/bin/NAME` in the README), else its package's ``__main__``."""
    script = Path(sys.executable).parent / name
    return [str(script)] if script.is_file() else [sys.executable, "-m", name]


def _readme_commands() -> tuple[set[tuple[str, ...]], set[str]]:
    """(command lines to run with --help, shell scripts that must only exist) shown in the
    README's code blocks. Only the program and its subcommand are taken: the options shown
    are placeholders such as ``[--flights 10]``."""
    commands: set[tuple[str, ...]] = set()
    shell: set[str] = set()
    for block in FENCE.findall(_readme()):
        for line in block.splitlines():
            words = [w for w in line.split("#")[0].split() if "=" not in w or w.startswith("-")]
            if not words:
                continue
            program = words[0].removeprefix(".venv/bin/")
            if program in ("companion", "sitl"):
                sub = words[1] if len(words) > 1 and not words[1].startswith("-") else None
                commands.add((program, sub) if sub else (program,))
            elif program == "python" or program.endswith("/python"):
                commands.add(("python", words[1]))
            elif program.startswith("scripts/"):
                shell.add(program)
            else:
                raise AssertionError(f"README command not understood: {line!r}")
    # The commands table names the rest: `companion design`, `sitl camera`, `scripts/X.py`.
    for row in re.findall(r"^\| (`.*?) \|", _readme(), flags=re.MULTILINE):
        for name in re.findall(r"`([^`]+)`", row):
            words = name.split()
            if "*" in name:
                continue  # a family of scripts, each listed in docs/benchmarks.md
            if words[0] in ("companion", "sitl"):
                commands.add(tuple(words[:2]))
            elif words[0].startswith("scripts/") and words[0].endswith(".py"):
                commands.add(("python", words[0]))
    return commands, shell


def test_every_command_in_the_readme_exists_and_its_help_runs() -> None:
    commands, shell = _readme_commands()
    # The README must keep showing its commands; an empty parse would pass vacuously.
    assert {("companion", "check"), ("companion", "teach"), ("companion", "calibrate-lag")} <= (
        commands
    )
    assert shell == {"scripts/demo", "scripts/test"}
    for script in shell:
        # Not run: both set up .venv and fly or test for minutes.
        assert os.access(ROOT / script, os.X_OK), script
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    for command in sorted(commands):
        if command[0] == "python":
            argv = [sys.executable, str(ROOT / command[1])]
        else:
            argv = [*_entry_point(command[0]), *command[1:]]
        done = subprocess.run(
            [*argv, "--help"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=60
        )
        assert done.returncode == 0, f"{' '.join(command)} --help: {done.stderr[-500:]}"
        assert "usage" in done.stdout.lower(), " ".join(command)


def test_the_readme_figure_exists_and_is_tracked() -> None:
    images = IMAGE.findall(_readme())
    assert images, "the README shows no figure"
    tracked = set(_tracked_text_files()) | set(
        subprocess.run(
            ["git", "ls-files", "docs/img"], cwd=ROOT, capture_output=True, text=True, check=True
        ).stdout.split()
    )
    for image in images:
        assert image.startswith("docs/img/"), image
        assert (ROOT / image).is_file(), image
        assert image in tracked, f"{image} is not committed"


def test_every_relative_link_of_the_readme_and_docs_resolves() -> None:
    pages = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
    broken = []
    for page in pages:
        text = page.read_text(encoding="utf-8")
        for target in IMAGE.findall(text) + LINK.findall(text):
            if "://" in target or target.startswith("#"):
                continue
            if not (page.parent / target.split("#")[0]).exists():
                broken.append(f"{page.relative_to(ROOT)}: {target}")
    assert broken == []


def test_the_real_autopilot_table_sits_between_its_markers() -> None:
    text = (ROOT / "docs" / "benchmarks.md").read_text(encoding="utf-8")
    start, end = "<!-- real-autopilot-table -->", "<!-- /real-autopilot-table -->"
    assert text.count(start) == 1 and text.count(end) == 1
    table = text[text.index(start) : text.index(end)]
    assert "| autopilot | output | passed |" in table


def test_the_readme_figure_is_one_companion_plot_draws() -> None:
    """Named demo_<name> after a figure `companion plot` writes, at its size (6.4 in wide at
    companion.plot.DPI): the demo's figure, copied, not one drawn by hand."""
    import struct

    from companion import plot

    source = Path(plot.__file__).read_text()
    for image in IMAGE.findall(_readme()):
        name = Path(image).name
        assert name.startswith("demo_"), image
        assert f'"{name.removeprefix("demo_")}"' in source, f"companion plot writes no {name}"
        head = (ROOT / image).read_bytes()[:24]
        assert head[:8] == b"\x89PNG\r\n\x1a\n", image
        width, _ = struct.unpack(">II", head[16:24])
        assert width == round(6.4 * plot.DPI), (image, width)
