"""The README's accuracy table is what `vizloc eval` gives now (rebuild it with
`vizloc eval --readme README.md` when a change moves the numbers)."""

from __future__ import annotations

import tempfile
from pathlib import Path

from vizloc.evaluate import README_END, README_START, evaluate_pair, markdown_table, pairs

README = Path(__file__).resolve().parents[1] / "README.md"


def readme_table() -> list[str]:
    text = README.read_text(encoding="utf-8")
    body = text.split(README_START, 1)[1].split(README_END, 1)[0]
    return [line for line in body.splitlines() if line.startswith("|")]


def test_the_readme_eval_table_is_what_vizloc_eval_gives(data_root):
    rows = []
    with tempfile.TemporaryDirectory(prefix="vizloc-eval-test-") as work:
        for pair in pairs():
            rows.extend(evaluate_pair(pair, data_root, Path(work), seed=0))
    got = [line for line in markdown_table(rows).splitlines() if line.startswith("|")]
    want = readme_table()
    diff = [f"README: {w}\nnow:    {g}" for w, g in zip(want, got, strict=False) if w != g]
    assert len(got) == len(want) and not diff, "\n".join(diff) or f"{len(want)} vs {len(got)} rows"
