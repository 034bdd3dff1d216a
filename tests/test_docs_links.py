"""Every relative link in the README and docs/ points to a file that exists (figures cite files)."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LINK = re.compile(r"\]\(([^)#\s]+)(#[^)]*)?\)")


def test_relative_links_resolve():
    pages = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
    missing = [
        f"{page.relative_to(ROOT)} -> {m.group(1)}"
        for page in pages
        for m in LINK.finditer(page.read_text())
        if not m.group(1).startswith(("http://", "https://", "mailto:"))
        and not (page.parent / m.group(1)).exists()
    ]
    assert not missing, "broken links:\n" + "\n".join(missing)
