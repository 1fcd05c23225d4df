"""Every relative link of a tracked Markdown file points at a file or folder of the repository.

A link is `[text](target)`; a target with a scheme (https:, mailto:) or only an anchor is not a
path and is not checked; an anchor after a path is dropped. A moved study or a renamed document
leaves its old links behind; this finds them.
"""

import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LINK = re.compile(r"\]\(([^)\s#]+)(?:#[^)]*)?\)")
SCHEME = re.compile(r"^[a-z][a-z0-9+.-]*:", re.I)


def broken_links(path: Path, text: str) -> list[str]:
    """The relative link targets of text (a Markdown file at path) that do not exist."""
    targets = (m.group(1) for m in LINK.finditer(text))
    return [t for t in targets if not SCHEME.match(t) and not (path.parent / t).exists()]


def markdown_files() -> list[Path]:
    out = subprocess.run(["git", "ls-files", "-z", "*.md"], cwd=ROOT, capture_output=True,
                         text=True, check=True).stdout
    return [ROOT / p for p in out.split("\0") if p]


def test_a_broken_link_is_found_and_a_good_one_is_not(tmp_path):
    (tmp_path / "there.md").write_text("x")
    text = "[a](there.md) [b](gone.md#part) [c](https://x.org/y) [d](#top) [e](./)"
    assert broken_links(tmp_path / "doc.md", text) == ["gone.md"]


def test_every_relative_link_resolves():
    files = markdown_files()
    assert len(files) > 50
    bad = {p.relative_to(ROOT).as_posix(): b for p in files
           if (b := broken_links(p, p.read_text()))}
    assert not bad, bad
