"""The README and docs/: every relative link resolves (files, and #anchors to headings of markdown files), the
README stays short, docs/configuration.md is what the typed config generates, and nothing cites files outside
the repository."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
LINK = re.compile(r"!?\[(?:[^\[\]]|\[[^\]]*\])*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
FENCE = re.compile(r"^(```|~~~).*?^\1", re.DOTALL | re.MULTILINE)
CODE = re.compile(r"`[^`\n]*`")


def markdown_files(root: Path = ROOT) -> list[Path]:
    return [root / "README.md", *sorted((root / "docs").rglob("*.md"))]


def _prose(text: str) -> str:
    """The text outside fenced code blocks and inline code, where a link is a link."""
    return CODE.sub("", FENCE.sub("", text))


def slug(heading: str) -> str:
    """GitHub's anchor for a heading's text: inline code and links reduced to their text, lower case,
    punctuation dropped, spaces to hyphens."""
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", heading.strip())
    text = text.replace("`", "").replace("*", "").lower()
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def anchors(path: Path) -> set[str]:
    """Every heading anchor of a markdown file (a repeated heading gets -1, -2, ... as on GitHub)."""
    seen: dict[str, int] = {}
    out = set()
    for line in FENCE.sub("", path.read_text(encoding="utf-8")).splitlines():
        m = re.match(r"^#{1,6}\s+(.*?)\s*#*\s*$", line)
        if m:
            s = slug(m.group(1))
            n = seen.get(s, 0)
            seen[s] = n + 1
            out.add(s if n == 0 else f"{s}-{n}")
    return out


def broken_links(files: list[Path], root: Path = ROOT) -> list[str]:
    """``file: target (why)`` for every relative link in ``files`` that does not resolve."""
    bad = []
    for f in files:
        for target in LINK.findall(_prose(f.read_text(encoding="utf-8"))):
            if re.match(r"^[a-z][a-z0-9+.-]*:", target, re.IGNORECASE):  # http:, https:, mailto:, ...
                continue
            path_part, _, anchor = target.partition("#")
            dest = (f.parent / path_part).resolve() if path_part else f
            where = f"{f.relative_to(root)}: {target}"
            if not dest.exists():
                bad.append(f"{where} (no such file)")
            elif root.resolve() not in dest.parents and dest != root.resolve():
                bad.append(f"{where} (outside the repository)")
            elif anchor and dest.suffix == ".md" and anchor not in anchors(dest):
                bad.append(f"{where} (no heading with that anchor)")
    return bad


def test_every_relative_link_in_readme_and_docs_resolves():
    files = markdown_files()
    assert len(files) > 10
    assert broken_links(files) == []


def test_the_link_checker_finds_a_missing_file_a_missing_anchor_and_skips_code(tmp_path):
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "a.md").write_text("# Title\n\n## The `[x.y]` section\n\ntext\n", encoding="utf-8")
    (tmp_path / "README.md").write_text(
        "[ok](docs/a.md) [ok](docs/a.md#the-xy-section) ![img](docs/missing.png) [gone](docs/b.md)\n"
        "[bad anchor](docs/a.md#nowhere) [web](https://example.org/x.md) `[code](not/a/link.md)`\n"
        "```\n[fenced](not/a/link.md)\n```\n[self](#title-here)\n", encoding="utf-8")
    bad = broken_links(markdown_files(tmp_path), tmp_path)
    assert bad == ["README.md: docs/missing.png (no such file)", "README.md: docs/b.md (no such file)",
                   "README.md: docs/a.md#nowhere (no heading with that anchor)",
                   "README.md: #title-here (no heading with that anchor)"]


def test_readme_has_at_most_200_lines_and_opens_with_the_two_commands():
    lines = (ROOT / "README.md").read_text(encoding="utf-8").splitlines()
    assert len(lines) <= 200, len(lines)
    assert lines[3].startswith("bash scripts/rehearse.sh      # ") and lines[4].startswith("bash scripts/test.sh  ")


def test_configuration_md_is_what_the_typed_config_generates():
    from mapcal.config import Config
    from mapcal.config_doc import DOC, render

    text = render()
    assert DOC.read_text(encoding="utf-8") == text, "docs/configuration.md is out of date: python -m mapcal.config_doc"
    # every section and key of the typed config is documented, with its default
    for name in Config.model_fields:
        assert f"## `[{name}]`" in text
        section = getattr(Config(), name)
        for key in type(section).model_fields:
            assert f"| `{key}` |" in text, (name, key)
    assert "| `step_deg` | float | `5.0` | > 0, ≤ 30 |" in text
    assert '| `robust_loss` | str | `"linear"` | one of "linear", "soft_l1", "huber", "cauchy" |' in text


def test_no_file_cites_the_missing_interfaces_doc_or_files_outside_the_repository():
    banned = ("interfaces" + ".md", "../" + "shared")
    try:
        listed = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard"], cwd=ROOT,
                                capture_output=True, text=True, check=True).stdout.splitlines()
        files = [ROOT / p for p in listed]
    except (OSError, subprocess.CalledProcessError):
        files = [p for p in ROOT.rglob("*") if ".git" not in p.parts]
    hits = []
    for f in files:
        if not f.is_file() or f.suffix in {".png", ".npz", ".rrd", ".mha", ".gz", ".whl"}:
            continue
        try:
            text = f.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            continue
        hits += [f"{f.relative_to(ROOT)}: {b}" for b in banned if b in text]
    assert hits == []
