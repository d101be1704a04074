"""The README's figures come from committed files: its images and those of the docs pages
exist, and the quick sweep's numbers it quotes are those of the kept run (``results/quick``)."""

import json
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def local_links(text: str) -> list[str]:
    """The targets of a markdown page's images and links that are paths, not addresses."""
    return [t for t in re.findall(r"\]\(([^)#]+)\)", text) if not re.match(r"[a-z]+://", t)]


def test_every_image_and_link_of_the_readme_is_in_the_repository():
    local = local_links(README)
    assert local, "the README links nothing"
    missing = [t for t in local if not (ROOT / t).exists()]
    assert not missing, missing


def test_every_image_and_link_of_the_docs_pages_is_in_the_repository():
    missing = [
        f"{page.name}: {t}"
        for page in sorted((ROOT / "docs").glob("*.md"))
        for t in local_links(page.read_text())
        if not (page.parent / t).exists()
    ]
    assert not missing, missing


def test_the_quick_sweeps_numbers_are_the_kept_runs():
    quoted = re.search(
        r"DQN ([0-9.]+) / ([0-9.]+) / ([0-9.]+), EIDP-G ([0-9.]+) / ([0-9.]+) / ([0-9.]+)", README
    )
    assert quoted, "the README quotes no per-seed figures of the quick sweep"
    kept = {}
    for path in (ROOT / "results" / "quick").glob("*/summary.json"):
        summary = json.loads(path.read_text())
        seeds = summary["best_by_seed"]
        kept[summary["row"]["method"]] = [f"{seeds[str(s)]:.3f}" for s in range(len(seeds))]
    assert list(quoted.groups()) == kept["none"] + kept["eidp"]
