"""The documentation a newcomer reads stays short and its cross-references resolve."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SOURCES = sorted((ROOT / "mwmjax").rglob("*.py")) + [ROOT / "README.md", ROOT / "docs" / "library.md"]


def test_every_section_reference_resolves():
    sections = set(re.findall(r"^## (§\d+)", (ROOT / "docs" / "design.md").read_text(), re.M))
    refs = {(p.relative_to(ROOT), m) for p in SOURCES for m in re.findall(r"§\d+", p.read_text())}
    assert refs, "no § reference found: the scan is broken"
    missing = sorted(f"{p}: {m}" for p, m in refs if m not in sections)
    assert not missing, "references to sections docs/design.md does not have:\n" + "\n".join(missing)


def test_references_point_into_the_repository():
    bad = [str(p.relative_to(ROOT)) for p in SOURCES if "DESIGN" in p.read_text()]
    assert not bad, f"these cite a design document outside the repository: {bad}"


def test_readme_is_short_and_starts_with_install_and_test():
    text = (ROOT / "README.md").read_text()
    assert len(text.encode()) <= 25 * 1024, f"README is {len(text.encode())} bytes"
    first_block = text[text.index("```bash"):text.index("```", text.index("```bash") + 3)]
    assert 'pip install -e ".[test]"' in first_block and "pytest -q" in first_block
    for link in re.findall(r"\]\(((?:docs/)[^)#]+)", text):
        assert (ROOT / link).exists(), link
