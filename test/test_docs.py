"""The documentation: the README's shape, the user guide's build, and the pages generated from the code.

* docs/configuration.md and docs/cli.md are what scripts/docs_reference.py makes of the schema and the parser now;
* README.md keeps the two set-up commands first and stays within 150 lines;
* every page of mkdocs.yml's nav exists, every docs/*.md page is in the nav, and `mkdocs build --strict`
  passes (a broken link, anchor or missing page fails it);
* every `pdtm ...` command line in the README's and the guide's shell blocks parses with the real parser, and
  every config key they name (in a command or in the text) is a key of the schema.
"""
from __future__ import annotations

import importlib.util
import re
import shlex
import subprocess
import sys

import pytest
import yaml

from conftest import ROOT

DOCS = ROOT / "docs"
README = ROOT / "README.md"
SETUP_COMMANDS = [
    "bash scripts/bootstrap && .venv/bin/pdtm demo                 # main job: the default test on the rig; prints "
    "where its output went",
    "bash scripts/bootstrap && .venv/bin/python -m pytest -q test   # the whole test suite",
]
GENERATED = ("configuration.md", "cli.md")


def _reference_script():
    spec = importlib.util.spec_from_file_location("docs_reference", ROOT / "scripts" / "docs_reference.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _nav_pages(nav) -> list[str]:
    out = []
    for item in nav:
        value = next(iter(item.values())) if isinstance(item, dict) else item
        out += _nav_pages(value) if isinstance(value, list) else [value]
    return out


def _pages() -> dict[str, str]:
    """The hand-written pages a reader follows (README and docs/, the generated ones left out)."""
    pages = {"README.md": README.read_text()}
    pages.update({f"docs/{p.name}": p.read_text() for p in sorted(DOCS.glob("*.md")) if p.name not in GENERATED})
    return pages


SYNOPSIS = re.compile(r"\[|\||\.\.\.")  # a usage synopsis (`pdtm rig [CONFIG] --link tcp|udp ...`), not a command


def _command_lines(text: str) -> list[str]:
    """`pdtm ...` invocations in the text's bash blocks (continuations joined, comments and `&` dropped, usage
    synopses left out)."""
    lines = []
    for block in re.findall(r"```bash\n(.*?)```", text, re.S):
        for line in block.replace("\\\n", " ").splitlines():
            line = line.split(" #", 1)[0].strip().rstrip("&").strip()
            for part in line.split("&&"):
                part = part.strip()
                m = re.match(r"^(?:\.venv/bin/)?pdtm\s+(.*)$", part)
                if m and not SYNOPSIS.search(m.group(1)):
                    lines.append(m.group(1))
    return lines


def test_the_generated_references_are_current():
    for path, text in _reference_script().pages().items():
        assert path.is_file(), f"{path.relative_to(ROOT)} missing: run scripts/docs_reference.py"
        assert path.read_text() == text, (f"{path.relative_to(ROOT)} is not what the code gives now: "
                                          "run .venv/bin/python scripts/docs_reference.py")


def test_every_schema_key_is_documented():
    from pdtm_ros.params.config import LAUNCH_ONLY, LAUNCHER, SCHEMA, USER

    for section, keys in SCHEMA.items():
        for key, e in keys.items():
            assert e.unit and e.doc and e.who in (USER, LAUNCHER, LAUNCH_ONLY), (section, key)


def test_readme_starts_with_the_set_up_commands_and_is_short():
    lines = README.read_text().splitlines()
    assert len(lines) <= 150, f"README.md has {len(lines)} lines (at most 150: the rest belongs in docs/)"
    first_block = lines.index("```bash")
    assert all(not ln.strip() or ln.startswith("# ") for ln in lines[:first_block]), "only the title before it"
    assert lines[first_block + 1:first_block + 4] == SETUP_COMMANDS + ["```"]


def test_every_nav_page_exists_and_every_page_is_in_the_nav():
    cfg = yaml.safe_load((ROOT / "mkdocs.yml").read_text())
    nav = _nav_pages(cfg["nav"])
    missing = [p for p in nav if not (DOCS / p).is_file()]
    assert not missing, f"mkdocs.yml's nav names pages that do not exist: {missing}"
    orphans = sorted({p.name for p in DOCS.glob("*.md")} - set(nav))
    assert not orphans, f"docs pages not in mkdocs.yml's nav: {orphans}"


def test_mkdocs_build_strict(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir",
                           str(tmp_path / "site")], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert (tmp_path / "site" / "index.html").is_file()


def test_every_command_line_parses():
    from pdtm_ros.cli import build_parser

    found = 0
    for page, text in _pages().items():
        for line in _command_lines(text):
            found += 1
            try:
                build_parser().parse_args(shlex.split(line))
            except SystemExit as exc:
                pytest.fail(f"{page}: `pdtm {line}` does not parse (exit {exc.code})")
    assert found >= 10, f"only {found} pdtm command lines found in the README and docs/"


def _schema_keys():
    from pdtm_ros.params.config import SCHEMA, SHARED

    return SHARED, SCHEMA


def _known(section: str, key: str) -> bool:
    shared, schema = _schema_keys()
    keys = schema[section]
    if key.endswith(".*"):
        return any(k.startswith(key[:-1]) for k in keys)
    brace = re.match(r"^(.*)\.\{(.*)\}$", key)
    if brace:
        return all(f"{brace.group(1)}.{k.strip()}" in keys for k in brace.group(2).split(","))
    return key in keys


def test_every_config_key_named_exists():
    shared, schema = _schema_keys()
    sections = "|".join(re.escape(s) for s in schema)
    bad = []
    for page, text in _pages().items():
        for line in _command_lines(text):
            for key in re.findall(r"--param[ =](\S+?)=", line):
                section, _, name = key.partition(".")
                if section not in schema or not _known(section, name):
                    bad.append(f"{page}: --param {key}")
        for section, key in re.findall(rf"`({sections})\.([\w.*{{}}, ]+)`", text):
            if not _known(section, key):
                bad.append(f"{page}: `{section}.{key}`")
    assert not bad, "config keys that are not in the schema:\n" + "\n".join(bad)
