"""The documents (issue 11, section 3): README.md is the front door (at most 12 kB) and links
every page of docs/; every relative link in README.md and docs/*.md resolves to a file, and an
anchor (``page.md#heading``) to a heading of that page."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
PAGES = sorted((ROOT / "docs").glob("*.md"))
README_MAX_BYTES = 12 * 1024

# [text](target) and ![alt](target), outside code spans and fenced blocks
LINK = re.compile(r"!?\[(?:[^\]`]|`[^`]*`)*\]\(([^)\s]+)\)")
FENCE = re.compile(r"^```.*?^```", re.S | re.M)
CODE_SPAN = re.compile(r"`[^`\n]*`")


def _links(text: str) -> list[str]:
    """Link targets; brackets inside code spans (`[x](y)` shown as code) are no links."""
    text = FENCE.sub("", text)
    text = CODE_SPAN.sub(lambda m: re.sub(r"[\[\]()]", "", m.group(0)), text)
    return [m.group(1) for m in LINK.finditer(text)]


def _anchors(path: Path) -> set[str]:
    """GitHub's heading anchors: lower case, punctuation dropped, spaces to hyphens."""
    out = set()
    for line in FENCE.sub("", path.read_text(encoding="utf-8")).splitlines():
        m = re.match(r"^#{1,6} (.+)$", line)
        if m:
            slug = re.sub(r"[^\w\- ]", "", m.group(1).strip().lower()).replace(" ", "-")
            out.add(slug)
    return out


def test_readme_is_at_most_12_kb():
    size = len(README.read_bytes())
    assert size <= README_MAX_BYTES, (
        f"README.md is {size} bytes, more than {README_MAX_BYTES}: it is the front door, move "
        "the detail into a page of docs/")


def test_every_docs_page_is_linked_from_the_readme():
    assert PAGES, "no docs/*.md"
    linked = {(README.parent / t.split("#", 1)[0]).resolve() for t in _links(README.read_text())
              if not re.match(r"^[a-z]+:", t)}
    missing = [p.name for p in PAGES if p.resolve() not in linked]
    assert not missing, f"docs pages not linked from README.md: {missing}"


def test_every_relative_link_resolves():
    broken = []
    for doc in [README, *PAGES]:
        for target in _links(doc.read_text(encoding="utf-8")):
            if re.match(r"^[a-z][a-z0-9+.-]*:", target):  # http:, https:, mailto:
                continue
            file, _, anchor = target.partition("#")
            dest = (doc.parent / file).resolve() if file else doc
            if not dest.exists():
                broken.append(f"{doc.relative_to(ROOT)}: {target} (no such file)")
            elif anchor and dest.suffix == ".md" and anchor not in _anchors(dest):
                broken.append(f"{doc.relative_to(ROOT)}: {target} (no such heading)")
    assert not broken, "broken links:\n" + "\n".join(broken)


def test_link_finder_sees_links_and_skips_code():
    text = ("see [a](a.md) and ![p](p.png), [`x`](x.md#h)\n`[no](no.md)`\n"
            "```text\n[no](fence.md)\n```\n")
    assert _links(text) == ["a.md", "p.png", "x.md#h"]


def _power_text(v: float) -> str:
    """A bound as the documents write it: 5, 12.5, 0.1, 1, 10 or a power of ten (10⁻³, 10²)."""
    import math

    if v in (0.0, 0.1, 1.0, 10.0) or not math.log10(abs(v)).is_integer():
        return f"{v:g}"
    n = int(math.log10(v))
    sup = str.maketrans("-0123456789", "⁻⁰¹²³⁴⁵⁶⁷⁸⁹")
    return "10" + str(n).translate(sup)


def test_the_documents_state_the_tunables_table():
    """Bounds the documents write out are the table's (estimator_core/tunables.py), so a bound
    changed there and not in the text fails here."""
    from estimator_core.tunables import TUNABLES, box

    def interval(name: str) -> str:
        lo, hi = box(name)
        return f"[{_power_text(lo)}, {_power_text(hi)}]"

    read = {name: (ROOT / "docs" / name).read_text() for name in
            ("http-api.md", "cli.md", "controller.md")}
    expected = {
        "http-api.md": [f"`{n}` {interval(n)}" for n in
                        ("P", "D", "K", "gauge_hz", "return_frequency_hz", "sigma_m",
                         "q_position", "q_velocity", "q_offset", "sigma_kappa")],
        "cli.md": [f"P ∈ {interval('P')}", f"D ∈ {interval('D')}", f"in {interval('K')}"],
        "controller.md": [f"P ∈ {interval('P')}", f"D ∈ {interval('D')}",
                          f"K ∈ {interval('K')}"],
    }
    missing = [f"{doc}: {text}" for doc, texts in expected.items() for text in texts
               if text not in read[doc]]
    assert not missing, "documents disagree with estimator_core/tunables.py:\n" + "\n".join(
        missing)
    assert set(TUNABLES) >= {"P", "D", "K", "sigma_m"}
