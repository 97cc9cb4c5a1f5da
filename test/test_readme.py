"""The README stays short, its figures come from the committed reports, and no doc links to nothing."""

from __future__ import annotations

import importlib.util
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "readme_tables.py"
README = ROOT / "README.md"
MAX_README_BYTES = 10 * 1024
# what the generated blocks read; copied into a temporary root to change a report without touching ours
SOURCES = (
    "results/main/results.json",
    "results/disturb_push/results.json",
    "models/full/metrics.json",
    "models/reflector/metrics.json",
    "bench/soak.json",
    "bench/parallel_main.json",
    "bench/perception.json",
    "bench/perception_depth_noise.json",
)


def _load_generator() -> ModuleType:
    spec = importlib.util.spec_from_file_location("readme_tables", SCRIPT)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["readme_tables"] = module
    spec.loader.exec_module(module)
    return module


gen = _load_generator()


def _check(readme: Path, root: Path = ROOT, *extra: str) -> subprocess.CompletedProcess[str]:
    cmd = [sys.executable, str(SCRIPT), "--readme", str(readme), "--root", str(root), *extra]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=60, check=False)


def _block(text: str, name: str) -> str:
    bodies: list[str] = [m.group("body") for m in gen.BLOCK_RE.finditer(text) if m.group("name") == name]
    assert len(bodies) == 1, f"expected one generated block {name!r} in the README, found {len(bodies)}"
    return bodies[0]


def test_readme_is_at_most_10_kb() -> None:
    size = len(README.read_bytes())
    assert size <= MAX_README_BYTES, (
        f"README.md is {size} bytes, more than {MAX_README_BYTES}: move detail into docs/ and link it"
    )


def test_readme_figures_match_the_committed_reports() -> None:
    out = _check(README, ROOT, "--check")
    assert out.returncode == 0, f"expected README.md's generated blocks to match the reports:\n{out.stderr}"
    text = README.read_text()
    table = _block(text, "results/main")
    assert "[results/main/report.md](results/main/report.md)" in table
    assert json.loads((ROOT / "results/main/results.json").read_text())["command"] in table
    rows = [ln for ln in table.splitlines() if ln.startswith("|")]
    assert len(rows) == 2 + 6, f"expected a header, a rule and six rows (five variants and the expert): {rows}"


def test_check_fails_on_a_hand_edited_table_and_the_rewrite_restores_it(tmp_path: Path) -> None:
    original = README.read_text()
    table = _block(original, "results/main")
    full_row = next(ln for ln in table.splitlines() if ln.startswith("| **full**"))
    edited_row = full_row.replace("**71.8", "**75.0", 1) if "**71.8" in full_row else full_row + " edited"
    readme = tmp_path / "README.md"
    readme.write_text(original.replace(full_row, edited_row, 1))

    out = _check(readme, ROOT, "--check")
    assert out.returncode == 1, f"expected --check to fail on a hand-edited table, got rc {out.returncode}"
    assert "results/main" in out.stderr and "make readme" in out.stderr, out.stderr
    assert "-" + edited_row in out.stderr and "+" + full_row in out.stderr, "the diff shows both rows"

    out = _check(readme, ROOT)
    assert out.returncode == 0, out.stderr
    assert readme.read_text() == original, "rewriting the block restores what the report says"


def test_check_fails_when_the_report_changes_under_the_readme(tmp_path: Path) -> None:
    for rel in SOURCES:
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(ROOT / rel, tmp_path / rel)
    readme = tmp_path / "README.md"
    shutil.copy(README, readme)
    assert _check(readme, tmp_path, "--check").returncode == 0

    path = tmp_path / "results/disturb_push/results.json"
    data = json.loads(path.read_text())
    data["results"]["success"]["full"]["average"]["rate"] = 0.5
    path.write_text(json.dumps(data))
    out = _check(readme, tmp_path, "--check")
    assert out.returncode == 1 and "status" in out.stderr, out.stderr
    assert "full 50.0%" in gen.render_readme(readme.read_text(), tmp_path)


def test_blocks_that_cannot_be_rendered_are_refused_by_name(tmp_path: Path) -> None:
    with pytest.raises(gen.ReadmeError, match="unknown generated block 'nonsense'"):
        gen.render_readme("<!-- generated: nonsense -->\n<!-- end generated -->\n", ROOT)
    with pytest.raises(gen.ReadmeError, match="end generated"):
        gen.render_readme("<!-- generated: results/main -->\nno end marker\n", ROOT)
    with pytest.raises(gen.ReadmeError, match=re.escape("results/absent/results.json: not found")):
        gen.render_readme("<!-- generated: results/absent -->\n<!-- end generated -->\n", ROOT)
    readme = tmp_path / "README.md"
    readme.write_text("# no blocks\n")
    out = _check(readme, ROOT, "--check")
    assert out.returncode == 2 and "no '<!-- generated" in out.stderr, out.stderr


def test_no_hand_typed_percentages_or_intervals_outside_the_generated_blocks() -> None:
    text = gen.BLOCK_RE.sub("", README.read_text())
    text = re.sub(r"```.*?```", "", text, flags=re.S)
    typed = re.findall(r"[^\n]*(?:\d\s*%|\[[+-]?\d+(?:\.\d+)?, [+-]?\d)[^\n]*", text)
    assert not typed, f"figures typed into README.md instead of generated from a report: {typed}"


# --- links ---------------------------------------------------------------------------------------

LINK_RE = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")


def _slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"[`*]", "", heading.strip().lower())
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", text)
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


def _anchors(path: Path) -> set[str]:
    text = re.sub(r"```.*?```", "", path.read_text(), flags=re.S)
    return {_slug(m.group(1)) for m in re.finditer(r"(?m)^#{1,6}\s+(.+?)\s*$", text)}


def _links(path: Path) -> list[str]:
    text = re.sub(r"```.*?```", "", path.read_text(), flags=re.S)
    text = re.sub(r"`[^`\n]*`", "", text)
    return LINK_RE.findall(text)


DOCS = [README, *sorted((ROOT / "docs").glob("*.md"))]


def _broken_links(doc: Path, root: Path = ROOT) -> list[str]:
    broken = []
    for target in _links(doc):
        if re.match(r"[a-z][a-z0-9+.-]*:", target):  # http:, https:, mailto:
            continue
        rel, _, anchor = target.partition("#")
        dest = (doc.parent / rel).resolve() if rel else doc
        if not dest.is_relative_to(root) or not dest.exists():
            broken.append(f"{target} (no file {dest})")
        elif anchor and dest.suffix == ".md" and anchor not in _anchors(dest):
            broken.append(f"{target} (no heading #{anchor} in {dest.relative_to(root)})")
    return broken


@pytest.mark.parametrize("doc", DOCS, ids=[str(p.relative_to(ROOT)) for p in DOCS])
def test_every_relative_link_resolves_to_a_file_in_the_repo(doc: Path) -> None:
    broken = _broken_links(doc)
    assert not broken, f"{doc.relative_to(ROOT)} links to nothing: {broken}"


def test_the_link_check_sees_broken_links(tmp_path: Path) -> None:
    (tmp_path / "docs").mkdir()
    (tmp_path / "other.md").write_text("# Other\n")
    doc = tmp_path / "docs" / "doc.md"
    doc.write_text(
        "[ok](#a-heading) [ok](../other.md#other) [gone](missing.md) [no anchor](../other.md#nope) "
        "[outside](../../x.md) [web](https://example.org) `[code](not-a-link.md)`\n\n## A heading\n"
    )
    broken = _broken_links(doc, tmp_path)
    assert [b.split(" ")[0] for b in broken] == ["missing.md", "../other.md#nope", "../../x.md"], broken
    assert _slug("Thresholds and the tools that measure a verifier") == (
        "thresholds-and-the-tools-that-measure-a-verifier"
    )
    assert _slug("Under pushes ([results/disturb_push](../results/disturb_push/report.md))") == (
        "under-pushes-resultsdisturb_push"
    )


def test_camera_doc_figures_match_the_committed_benchmarks() -> None:
    out = _check(ROOT / "docs" / "camera.md", ROOT, "--check")
    assert out.returncode == 0, f"docs/camera.md's table differs from bench/perception*.json:\n{out.stderr}"
    table = _block((ROOT / "docs" / "camera.md").read_text(), "perception")
    rows = [ln for ln in table.splitlines() if ln.startswith("| ")]
    assert len(rows) == 1 + 5, f"expected a header and five task rows: {rows}"
