"""The docs: the site builds under --strict (no broken link, anchor or repository path; the
command reference generated), the README stays short and its links resolve, and nothing
cites a design document outside the repository."""

import os
import pathlib
import re
import subprocess
import sys

REPO = pathlib.Path(__file__).resolve().parents[1]
README_MAX_LINES = 200
# The manifest field that committed exports hash (export.build_manifest's action_meaning):
# changing its words would make `export --rehash` refuse those exports.
KEPT_CITATIONS = ("joint angle (SPEC section 5), one action per 40 ms (25 Hz)",)


def test_docs_build_strict_with_every_command(tmp_path):
    site = tmp_path / "site"
    result = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(site)],
        cwd=REPO,
        capture_output=True,
        text=True,
        env={**os.environ, "NO_MKDOCS_2_WARNING": "1"},
        timeout=600,
    )
    assert result.returncode == 0, result.stderr[-4000:]
    assert "WARNING" not in result.stderr, result.stderr[-4000:]
    commands = (site / "commands" / "index.html").read_text()
    for command in ("lehpa_mjx.train", "lehpa_mjx.eval", "lehpa_mjx.export", "lehpa_mjx.sim.model"):
        assert f"usage: python -m {command} " in commands, command


def test_readme_is_short_and_its_links_resolve():
    text = (REPO / "README.md").read_text()
    assert len(text.splitlines()) <= README_MAX_LINES
    links = re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", text)
    assert links
    missing = [link for link in links if "://" not in link and not (REPO / link).exists()]
    assert not missing, missing


def test_no_citation_of_a_design_document_outside_the_repository():
    files = [REPO / "README.md", *REPO.glob("docs/**/*.md"), *REPO.glob("experiments/**/README.md")]
    files += [*REPO.glob("models/**/README.md"), *REPO.glob("lehpa_mjx/**/*.py"), *REPO.glob("tests/*.py")]
    files += [*REPO.glob("experiments/scripts/*.py"), *REPO.glob("docs/hooks/*.py")]
    cited = []
    for path in files:
        if path == pathlib.Path(__file__).resolve():
            continue
        for number, line in enumerate(path.read_text().splitlines(), 1):
            if re.search(r"\bSPEC\b|STYLE\.md", line) and not any(kept in line for kept in KEPT_CITATIONS):
                cited.append(f"{path.relative_to(REPO)}:{number}: {line.strip()}")
    assert not cited, "\n".join(cited)
