"""The documentation holds together: every link in README.md and docs/ resolves to a file of the repository,
every section the code cites (``docs/method.md §7.2``) exists, and the code cites nothing outside the
repository (no citation of an outside specification, no issue numbers, no ``shared/`` path).
"""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CODE = ("hoi", "render", "train", "bench", "configs", "assets", "tests", "tasks.py")
LINK = re.compile(r"(?<!!)\[[^\]]*\]\(([^)\s]+)\)|!\[[^\]]*\]\(([^)\s]+)\)")
CITED = re.compile(
    r"docs/(method|datasets)\.md`*\s*§(\d+(?:\.\d+)*)((?:(?:,\s*|\s+and\s+|\s*/\s*|–)§?\d+(?:\.\d+)*)*)"
)
HEADING = re.compile(r"^#+\s+(\d+(?:\.\d+)*)\.?\s", re.M)


def _tracked(*patterns: str) -> list[Path]:
    out = subprocess.run(["git", "ls-files", *patterns], cwd=ROOT, capture_output=True, text=True, check=True)
    return [ROOT / p for p in out.stdout.split() if (ROOT / p).is_file()]


def markdown_links(text: str) -> list[str]:
    """The targets of the inline links and images in a markdown text, code spans and blocks left out."""
    text = re.sub(r"```.*?```", "", text, flags=re.S)
    text = re.sub(r"`[^`\n]*`", "", text)
    return [a or b for a, b in LINK.findall(text)]


def broken_links(path: Path) -> list[str]:
    """Relative links of ``path`` whose file does not exist (web links and pure anchors are not checked)."""
    broken = []
    for target in markdown_links(path.read_text()):
        if re.match(r"[a-z]+:", target) or target.startswith("#"):
            continue
        file = target.split("#", 1)[0]
        if not (path.parent / file).exists():
            broken.append(f"{path.relative_to(ROOT)}: {target}")
    return broken


def cited_sections(text: str) -> set[tuple[str, str]]:
    """(doc, section number) for each ``docs/X.md §N`` (and ``§N, M``, ``§N and M``) in a text."""
    found = set()
    for doc, first, rest in CITED.findall(text.replace("\\u00a7", "§")):
        for number in [first, *re.findall(r"\d+(?:\.\d+)*", rest)]:
            found.add((f"docs/{doc}.md", number))
    return found


def test_the_link_checker_finds_a_broken_link_and_skips_code(tmp_path):
    (tmp_path / "a.md").write_text(
        "[ok](b.md) [gone](c.md#x) ![img](d.png) `[not](e.md)` [web](https://x.org)\n"
    )
    (tmp_path / "b.md").write_text("")
    assert markdown_links((tmp_path / "a.md").read_text()) == ["b.md", "c.md#x", "d.png", "https://x.org"]
    global ROOT
    saved, ROOT = ROOT, tmp_path
    try:
        assert broken_links(tmp_path / "a.md") == ["a.md: c.md#x", "a.md: d.png"]
    finally:
        ROOT = saved


def test_the_citation_reader_reads_lists_of_sections():
    text = "see docs/method.md §7.2, §8 and 9.1; ``docs/datasets.md`` §3.5"
    assert cited_sections(text) == {
        ("docs/method.md", "7.2"), ("docs/method.md", "8"), ("docs/method.md", "9.1"), ("docs/datasets.md", "3.5")
    }  # fmt: skip


@pytest.mark.parametrize("name", ["README.md", "CHANGELOG.md", "docs"])
def test_every_link_resolves_to_a_file_in_the_repository(name):
    paths = sorted((ROOT / name).glob("*.md")) if (ROOT / name).is_dir() else [ROOT / name]
    assert paths, f"{name}: nothing to check"
    assert [b for p in paths for b in broken_links(p)] == []


def test_every_cited_section_exists():
    headings = {
        doc: set(HEADING.findall((ROOT / doc).read_text())) for doc in ("docs/method.md", "docs/datasets.md")
    }
    cited = set()
    for path in _tracked("*.py", "*.yaml", "*.json"):
        cited |= cited_sections(path.read_text())
    assert len(cited) > 30  # the code does cite them
    assert sorted(c for c in cited if c[1] not in headings[c[0]]) == []


def test_the_code_cites_nothing_outside_the_repository():
    # built from pieces, so that this line does not match itself
    word = "spec"
    pieces = (
        word + " §",
        word + "'s",
        word + " docs",
        r"stackflow\.md",
        r"\bissue \d",
        "shared/" + word,
        r"\.\./shared",
    )
    pattern = re.compile("|".join(pieces), re.IGNORECASE)
    hits = [
        f"{p.relative_to(ROOT)}:{i}: {line.strip()}"
        for p in _tracked(*[c if c.endswith(".py") else f"{c}/*" for c in CODE])
        if p.suffix in (".py", ".md", ".yaml", ".json", ".txt")
        for i, line in enumerate(p.read_text().splitlines(), 1)
        if pattern.search(line)
    ]
    assert hits == []


def named_paths(text: str) -> set[str]:
    """The repository paths (``train/fit/trainer.py``) and modules (``train.fit.trainer``) a text names in code
    spans, placeholders (``SUITE``, ``<name>``, ``*``) left out."""
    paths = set(re.findall(r"`((?:hoi|render|train|bench|tests|configs|assets)/[\w/.\-]*\w)`", text))
    paths = {p for p in paths if not re.search(r"[A-Z]{3,}|[*<{]", p)}
    modules = set(re.findall(r"`((?:hoi|render|train)(?:\.\w+)+)`", text))
    modules = {m for m in modules if m.rsplit(".", 1)[1] not in ("json", "yaml", "jsonl", "md")}  # files
    return paths | {m.replace(".", "/") for m in modules}


def _exists(name: str) -> bool:
    """A path (a file name must exist as written), or a module path: a package, or a module followed by
    attributes (``train/fit/trainer/Trainer/fit``)."""
    if (ROOT / name).exists():
        return True
    if re.search(r"\.[a-z]+$", name):  # a file (``.py``, ``.yaml``, …) that is not there
        return False
    parts = name.split("/")
    return any((ROOT / Path(*parts[:i])).with_suffix(".py").is_file() for i in range(len(parts) - 1, 1, -1))


def test_the_name_checker_refuses_stale_modules_and_files():
    assert (
        _exists("train/fit/trainer.py") and _exists("train/fit") and _exists("train/fit/trainer/Trainer/fit")
    )
    assert not _exists("train/fit/gone.py") and not _exists("train/eval/detect")
    assert not _exists("hoi/jobs/nothere") and not _exists("train/data/wds_source.py")


def test_every_file_and_module_the_docs_name_exists():
    # datasets.md and method.md name the datasets' files and the official code's keys, not this repository's.
    pages = [ROOT / "README.md", ROOT / "assets" / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
    missing = [
        f"{page.relative_to(ROOT)}: {name}"
        for page in pages
        if page.name not in ("datasets.md", "method.md")
        for name in sorted(named_paths(page.read_text()))
        if not _exists(name)
    ]
    assert missing == []
