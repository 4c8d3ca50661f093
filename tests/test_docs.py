"""The documentation a clone carries: every document the code and the README cite is in the repository."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TEXT_SUFFIXES = {".py", ".md", ".toml", ".txt", ".cfg", ".sumocfg", ".xml", ".sh", ""}
#: A document named in prose or code: a path of words ending in .md (README.md, docs/ARCHITECTURE.md).
CITED_DOCUMENT = re.compile(r"(?<![\w/.-])((?:[\w.-]+/)*[\w.-]+\.md)\b")
SKIP_DIRS = {".git", ".venv", "__pycache__", ".pytest_cache", "build", "dist"}


def repository_text_files():
    for path in sorted(ROOT.rglob("*")):
        if path.is_file() and not SKIP_DIRS.intersection(path.relative_to(ROOT).parts) and path.suffix in TEXT_SUFFIXES:
            if path.stat().st_size < 1_000_000:
                yield path


def test_every_cited_markdown_document_is_in_the_repository():
    """E.g. a docstring citing a design document that lived beside the repository, not in it."""
    missing = []
    for path in repository_text_files():
        text = path.read_text(encoding="utf-8", errors="replace")
        for i, line in enumerate(text.splitlines(), 1):
            for cited in CITED_DOCUMENT.findall(line):
                # A cited document resolves from the repository root, from the citing file's folder, or
                # (a bare name like README.md) is some file of that name in the repository.
                candidates = [ROOT / cited, path.parent / cited]
                found = any(c.is_file() for c in candidates) or ("/" not in cited and any(ROOT.rglob(cited)))
                if not found:
                    missing.append(f"{path.relative_to(ROOT)}:{i}: {cited}")
    assert not missing, "documents cited but not in the repository:\n" + "\n".join(missing)


def test_no_reference_to_design_md():
    offenders = [f"{p.relative_to(ROOT)}:{i}" for p in repository_text_files()
                 for i, line in enumerate(p.read_text(encoding="utf-8", errors="replace").splitlines(), 1)
                 if ("DESIGN" + ".md") in line]
    assert not offenders, offenders


def test_architecture_document_covers_the_code():
    """docs/ARCHITECTURE.md names every command of the CLI, every column of the table contract
    and every module of the package."""
    from driverstyle.cli import build_parser
    from driverstyle.types import OPTIONAL_COLUMNS, REQUIRED_COLUMNS

    doc = (ROOT / "docs" / "ARCHITECTURE.md").read_text(encoding="utf-8")
    parser = build_parser()
    commands = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction").choices
    assert [c for c in commands if f"driverstyle {c}" not in doc] == []
    assert [c for c in (*REQUIRED_COLUMNS, *OPTIONAL_COLUMNS) if f"| `{c}` |" not in doc] == []
    modules = [p for p in (ROOT / "driverstyle").rglob("*.py") if p.name != "__init__.py"]
    assert [str(p.relative_to(ROOT)) for p in modules if p.stem not in doc] == []
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    assert "docs/ARCHITECTURE.md" in readme
