"""The repository's documents hold together: every relative link resolves, every anchor exists.

Two checks, both over the files git tracks (so a clean clone sees what CI sees):

* every relative link of every Markdown file (inline ``[text](target)``, reference
  definitions ``[label]: target``, HTML ``href``/``src``) names a file or folder that exists
  and, with ``#fragment``, a heading (GitHub's anchor of it) or an explicit ``id`` in that file;
* every reference to the design document in code and tests (``docs/design.md#<anchor>``) names
  an anchor that exists, and no file cites a design document outside the repository.
"""

from __future__ import annotations

import re
import subprocess
import unicodedata
from functools import cache
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
DESIGN = "docs/design.md"

_FENCE = re.compile(r"^\s*(```|~~~)")
_HEADING = re.compile(r"^\s{0,3}(#{1,6})\s+(.*?)\s*#*\s*$")
_INLINE_LINK = re.compile(
    r"!?\[(?:[^\[\]]|\[[^\]]*\])*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)"
)
_REFERENCE_DEF = re.compile(r"^\s{0,3}\[[^\]]+\]:\s*<?(\S+?)>?(?:\s+.*)?$")
_HTML_LINK = re.compile(r"""<(?:a|img)\b[^>]*?\b(?:href|src)\s*=\s*["']([^"']+)["']""")
_HTML_ID = re.compile(r"""<[a-z]+\b[^>]*?\b(?:id|name)\s*=\s*["']([^"']+)["']""")
_CODE_SPAN = re.compile(r"(`+)(.+?)\1")
_DESIGN_REF = re.compile(r"docs/design\.md(#[A-Za-z0-9_-]+)?")
#: A design document that is not the repository's: the upper-case DESIGN.md, or a path out of
#: the checkout into the notes folder that sits beside it on the development machines.
_OUTSIDE_DESIGN = re.compile(r"DESIGN\.md|(?:\.\.|/work)/+shared\b")


def tracked(*patterns: str) -> list[Path]:
    """Files git tracks under the repository, matching ``patterns``."""
    out = subprocess.run(
        ["git", "ls-files", "-z", "--", *patterns],
        cwd=REPO,
        capture_output=True,
        check=True,
    ).stdout.decode()
    return [REPO / p for p in out.split("\0") if p and (REPO / p).is_file()]


def github_anchor(heading: str) -> str:
    """Return the anchor GitHub gives a heading: markup dropped, lower case, no punctuation."""
    text = _CODE_SPAN.sub(lambda m: m.group(2), heading)
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", text)
    text = re.sub(r"<[^>]+>", "", text).strip().lower()
    kept = (
        ch
        for ch in text
        if ch in " -_" or unicodedata.category(ch)[0] in "LNM"  # letters, numbers, marks
    )
    return "".join(kept).replace(" ", "-")


def prose_lines(path: Path) -> list[tuple[int, str]]:
    """(line number, text) of the lines outside fenced code blocks."""
    lines, fenced = [], False
    for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        if _FENCE.match(line):
            fenced = not fenced
            continue
        if not fenced:
            lines.append((number, line))
    return lines


@cache
def anchors(path: Path) -> frozenset[str]:
    """Every fragment a link into ``path`` may name (duplicates numbered as GitHub does)."""
    seen: dict[str, int] = {}
    found = set()
    for _, line in prose_lines(path):
        found.update(_HTML_ID.findall(line))
        match = _HEADING.match(line)
        if match:
            base = github_anchor(match.group(2))
            count = seen.get(base, 0)
            seen[base] = count + 1
            found.add(base if count == 0 else f"{base}-{count}")
    return frozenset(found)


def links(path: Path) -> list[tuple[int, str]]:
    """(line number, target) of every link in the prose of a Markdown file."""
    out = []
    for number, line in prose_lines(path):
        definition = _REFERENCE_DEF.match(line)
        if definition:
            out.append((number, definition.group(1)))
            continue
        text = _CODE_SPAN.sub("", line)
        out += [(number, t) for t in _INLINE_LINK.findall(text) + _HTML_LINK.findall(text)]
    return out


def broken(source: Path, target: str) -> str | None:
    """Why ``target`` (a link in ``source``) does not resolve, or ``None`` when it does."""
    if re.match(r"^[a-z][a-z0-9+.-]*:", target, re.IGNORECASE):  # http:, mailto:, ...
        return None
    path_part, _, fragment = target.partition("#")
    resolved = (source.parent / path_part).resolve() if path_part else source
    if REPO not in (resolved, *resolved.parents):
        return f"{target} leaves the repository"
    if not resolved.exists():
        return f"{target}: no such file"
    if fragment:
        if resolved.suffix != ".md":
            return f"{target}: a fragment into a file that is not Markdown"
        if fragment not in anchors(resolved):
            return f"{target}: {resolved.relative_to(REPO)} has no heading or id {fragment!r}"
    return None


def test_the_anchor_rule_matches_github():
    assert github_anchor("3. Wire contract") == "3-wire-contract"
    assert github_anchor("Semantics of `rank`") == "semantics-of-rank"
    assert github_anchor("AMF-NN: loss-gradient embeddings") == "amf-nn-loss-gradient-embeddings"
    assert github_anchor("Trust model (one host, one user)") == "trust-model-one-host-one-user"
    assert github_anchor("κ and σ_p²") == "κ-and-σ_p²"


def test_the_checker_finds_broken_links(tmp_path):
    doc = REPO / "README.md"
    assert broken(doc, "docs/design.md#3-wire-contract") is None
    assert broken(doc, "https://example.org/nowhere") is None
    assert "no such file" in broken(doc, "docs/no-such-file.md")
    assert "no heading" in broken(doc, "docs/design.md#no-such-section")
    assert "leaves the repository" in broken(doc, "../outside/notes.md")
    assert _OUTSIDE_DESIGN.search("semantics: DESIGN.md §3")
    assert not _OUTSIDE_DESIGN.search("semantics: docs/design.md#3-wire-contract")
    sample = tmp_path / "x.md"
    sample.write_text("# A\n```\n[fenced](nowhere.md)\n```\n[b](nowhere.md) `[c](x.md)`\n")
    assert [t for _, t in links(sample)] == ["nowhere.md"]


MARKDOWN = tracked("*.md")


@pytest.mark.parametrize("path", MARKDOWN, ids=lambda p: str(p.relative_to(REPO)))
def test_every_relative_link_resolves(path: Path):
    problems = [f"line {n}: {why}" for n, t in links(path) if (why := broken(path, t))]
    assert not problems, "\n".join(problems)


def test_the_design_document_exists_with_the_cited_sections():
    design = REPO / DESIGN
    assert design.is_file(), f"{DESIGN} is missing"
    for number, title in [(1, "method"), (2, "architecture"), (3, "wire-contract")]:
        assert f"{number}-{title}" in anchors(design), f"{DESIGN} lost §{number} ({title})"


def test_code_references_to_the_design_name_existing_sections():
    problems = []
    sources = tracked("*.rs", "*.py", "*.sh", "*.toml", "*.md")
    this_file = Path(__file__).resolve()
    for path in sources:
        text = path.read_text(encoding="utf-8", errors="replace")
        itself = path.resolve() == this_file  # it names bad references on purpose
        name = path.relative_to(REPO)
        for number, line in enumerate(text.splitlines(), 1):
            where = f"{name}:{number}"
            if not itself and _OUTSIDE_DESIGN.search(line):
                problems.append(f"{where}: cites a design document outside the repository")
            for fragment in [] if itself else _DESIGN_REF.findall(line):
                if fragment and fragment[1:] not in anchors(REPO / DESIGN):
                    problems.append(f"{where}: {DESIGN}{fragment} names no section")
    assert not problems, "\n".join(problems)


ENGINE = REPO / "selector" / "src" / "engine"
_MAP_ENTRY = re.compile(r"^//!\s+(?:\d+\.\s+Hooks:\s+|-\s+)`([a-z_]+)`")
_ENGINE_IMPORT = re.compile(r"\b(?:super|crate::engine)::([a-z_]+)")


def engine_module_map() -> list[str]:
    """Return the module names of the map at the top of ``engine/mod.rs``, in their order."""
    lines = (ENGINE / "mod.rs").read_text(encoding="utf-8").splitlines()
    return [m.group(1) for line in lines if (m := _MAP_ENTRY.match(line))]


def engine_modules() -> set[str]:
    """Return the engine's modules: its files and folders, without ``mod.rs``."""
    files = {p.stem for p in ENGINE.glob("*.rs")} - {"mod"}
    return files | {p.name for p in ENGINE.iterdir() if p.is_dir()}


def engine_imports(module: str) -> set[str]:
    """Engine modules that ``module``'s non-test code refers to (comments left out)."""
    files = [ENGINE / f"{module}.rs"] if (ENGINE / f"{module}.rs").is_file() else []
    files += sorted((ENGINE / module).glob("*.rs"))
    found: set[str] = set()
    for path in files:
        code = path.read_text(encoding="utf-8").split("#[cfg(test)]")[0]
        code = "\n".join(line.split("//")[0] for line in code.splitlines())
        found |= set(_ENGINE_IMPORT.findall(code))
    return (found & engine_modules()) - {module}


def test_the_engine_module_map_lists_every_module_below_its_users():
    order = engine_module_map()
    assert sorted(order) == sorted(engine_modules()), "engine/mod.rs's map is not the module list"
    upward = [
        f"{module} imports {used}, which the map lists after it"
        for i, module in enumerate(order)
        if module != "bench"  # the hooks on top may use anything
        for used in sorted(engine_imports(module))
        if order.index(used) > i
    ]
    assert not upward, "\n".join(upward)


def test_the_documents_name_the_current_protocol_version():
    """Every "wire protocol N" / "now N" the README and the design document print is current."""
    from amf_selector import PROTOCOL_VERSION

    stated = []
    for name in ("README.md", DESIGN):
        text = (REPO / name).read_text(encoding="utf-8")
        stated += [(name, int(n)) for n in re.findall(r"wire protocol (\d+)\)", text)]
        stated += [(name, int(n)) for n in re.findall(r"`PROTOCOL_VERSION` \(now (\d+)\)", text)]
    assert stated, "the README's --version example and the design's PROTOCOL_VERSION are gone"
    assert [s for s in stated if s[1] != PROTOCOL_VERSION] == []
