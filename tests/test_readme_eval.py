"""The accuracy tables are what `vizloc eval` gives now: the full one in docs/performance.md and
the README's short one (rebuild both with `vizloc eval --readme README.md --readme
docs/performance.md` when a change moves the numbers).

Every pair is recomputed (about a minute on an idle machine).
"""

from __future__ import annotations

import tempfile
from pathlib import Path

from vizloc.route.evaluate import (
    README_END,
    README_START,
    SUMMARY_END,
    SUMMARY_START,
    evaluate_pair,
    markdown_table,
    pairs,
    summary_table,
)

ROOT = Path(__file__).resolve().parents[1]


def table_rows(text: str, prefix: str) -> list[str]:
    return [line for line in text.splitlines() if line.startswith(f"| {prefix}")]


def test_the_readme_eval_table_is_what_vizloc_eval_gives(data_root):
    rows = []
    with tempfile.TemporaryDirectory(prefix="vizloc-eval-test-") as work:
        for pair in pairs():
            rows.extend(evaluate_pair(pair, data_root, Path(work), seed=0))
    for page, table, start, end in (
        ("docs/performance.md", markdown_table(rows), README_START, README_END),
        ("README.md", summary_table(rows), SUMMARY_START, SUMMARY_END),
    ):
        got = table_rows(table, "")
        text = (ROOT / page).read_text(encoding="utf-8")
        want = table_rows(text.split(start, 1)[1].split(end, 1)[0], "")
        assert len(want) > 2, f"no table between {page}'s markers"
        diff = [f"{page}: {w}\nnow:    {g}" for w, g in zip(want, got, strict=False) if w != g]
        assert len(got) == len(want) and not diff, (
            "\n".join(diff) or f"{len(want)} vs {len(got)} rows"
        )
