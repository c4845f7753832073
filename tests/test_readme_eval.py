"""The README's accuracy table is what `vizloc eval` gives now (rebuild it with
`vizloc eval --readme README.md` when a change moves the numbers).

Every pair is recomputed (about a minute on an idle machine).
"""

from __future__ import annotations

import tempfile
from pathlib import Path

from vizloc.evaluate import README_END, README_START, evaluate_pair, markdown_table, pairs

README = Path(__file__).resolve().parents[1] / "README.md"


def table_rows(text: str, prefix: str) -> list[str]:
    return [line for line in text.splitlines() if line.startswith(f"| {prefix}")]


def test_the_readme_eval_table_is_what_vizloc_eval_gives(data_root):
    rows = []
    with tempfile.TemporaryDirectory(prefix="vizloc-eval-test-") as work:
        for pair in pairs():
            rows.extend(evaluate_pair(pair, data_root, Path(work), seed=0))
    got = table_rows(markdown_table(rows), "")
    text = README.read_text(encoding="utf-8")
    want = table_rows(text.split(README_START, 1)[1].split(README_END, 1)[0], "")
    assert len(want) > 2, "no table between the README's eval markers"
    diff = [f"README: {w}\nnow:    {g}" for w, g in zip(want, got, strict=False) if w != g]
    assert len(got) == len(want) and not diff, "\n".join(diff) or f"{len(want)} vs {len(got)} rows"
