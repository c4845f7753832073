"""``vizloc eval``: the accuracy table on the public datasets, every method side by side.

Pairs (reference drive → query drive, ground truth = same frame index):

* Gardens Point walking ``day_left`` → ``day_right`` (±2 frames) and ``day_right`` →
  ``night_right`` (±2 frames), 200 frames each;
* Nordland ``summer`` → ``winter``, trimmed positions 1000–1999 (±1 frame).

Methods: single-frame best match (argmax K(t)) and SeqSLAM-style sequence search for each
scorer, and the route particle filter with each scorer, from a uniform prior (no initial guess).
Maps are built with one key frame per frame (frames 1 m apart, 1 frame/s).
"""

from __future__ import annotations

import shutil
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vizloc.blas import one_blas_thread
from vizloc.errors import VizlocError
from vizloc.io.datasets import datasets_root
from vizloc.io.sources import open_source
from vizloc.route.baselines import seqslam, single_frame_best
from vizloc.route.describe import describe_at
from vizloc.route.engine import LocalizeConfig, localize, make_context
from vizloc.route.keyframes import KeyframeMap, MapBuildConfig, build_map
from vizloc.route.scoring import SCORER_NAMES, make_scorer
from vizloc.route.truth import IndexTruth
from vizloc.run import metrics as mx

README_START = "<!-- eval:start -->"
README_END = "<!-- eval:end -->"
SUMMARY_START = "<!-- eval-summary:start -->"
SUMMARY_END = "<!-- eval-summary:end -->"
_MARKERS = ((README_START, README_END), (SUMMARY_START, SUMMARY_END))


@dataclass(frozen=True)
class Pair:
    """One reference → query pair with frame-index ground truth."""

    name: str
    reference: str  # folder below the datasets root
    query: str
    tolerance: float
    start: int = 0
    stop: int | None = None


def pairs(quick: bool = False) -> list[Pair]:
    """The evaluated pairs (``quick`` shortens Nordland for a fast check)."""
    n_nord = 300 if quick else 1000
    return [
        Pair(
            "Gardens Point day_left → day_right",
            "gardens_point_walking/day_left",
            "gardens_point_walking/day_right",
            2,
        ),
        Pair(
            "Gardens Point day_right → night_right",
            "gardens_point_walking/day_right",
            "gardens_point_walking/night_right",
            2,
        ),
        Pair(
            f"Nordland summer → winter [1000, {1000 + n_nord})",
            "nordland_trimmed/summer",
            "nordland_trimmed/winter",
            1,
            1000,
            1000 + n_nord,
        ),
    ]


def score_matrix(
    kmap: KeyframeMap, scorer_name: str, query: Path, start: int, stop: int | None
) -> tuple[np.ndarray, np.ndarray]:
    """``(T, M)`` K of every query frame against every key frame, and the frame indices ``(T,)``;
    the frames described as a run describes them at the default ``query_aspect`` (fitted to
    the map's aspect ratio)."""
    scorer = make_scorer(scorer_name)
    aspect = kmap.frame_aspect
    refs = np.ascontiguousarray(kmap.descriptors(scorer_name))
    rows = []
    index = []
    with open_source(query) as src, one_blas_thread():  # small products: see vizloc.blas
        for frame in src.frames(start=start, stop=stop, color=False):
            rows.append(scorer.score(describe_at(scorer, frame.gray_image(), 1.0, aspect), refs))
            index.append(frame.index)
    return np.stack(rows), np.asarray(index)


def _baseline_rows(
    pair: Pair, kmap: KeyframeMap, scorer_name: str, query: Path
) -> Iterator[dict[str, Any]]:
    scores, frame_index = score_matrix(kmap, scorer_name, query, pair.start, pair.stop)
    truth = frame_index.astype(np.float64)
    rate = kmap.nominal_speed_mps * 1.0 / kmap.keyframe_spacing_m  # 1 frame/s query
    for method, kf in (
        ("single-frame best match", single_frame_best(scores)),
        ("SeqSLAM sequence search", seqslam(scores, rate)),
    ):
        est_frame = kmap.frame_index[kf].astype(np.float64)
        summary = mx.single_frame_summary(np.abs(est_frame - truth), pair.tolerance, "frames")
        yield {"pair": pair.name, "method": method, "scorer": scorer_name, **summary}


def _filter_row(
    pair: Pair, kmap: KeyframeMap, scorer_name: str, query: Path, seed: int
) -> dict[str, Any]:
    cfg = LocalizeConfig(scorer=scorer_name, start=pair.start, stop=pair.stop)
    ctx = make_context(kmap, cfg, IndexTruth(kmap, tolerance=pair.tolerance))
    errors, converged = [], []
    started = time.perf_counter()
    for step in localize(ctx, query, seed=seed):
        errors.append(np.nan if step.error is None else step.error)
        converged.append(step.converged)
    elapsed = time.perf_counter() - started
    summary = mx.summarize_visual(
        np.asarray(errors), np.asarray(converged), pair.tolerance, "frames"
    )
    return {
        "pair": pair.name,
        "method": "particle filter",
        "scorer": scorer_name,
        "frames_per_s": len(errors) / elapsed,
        **summary,
    }


def evaluate_pair(pair: Pair, root: Path, work: Path, seed: int = 0) -> list[dict[str, Any]]:
    """Every method on one pair (the map is built in ``work``)."""
    ref, query = root / pair.reference, root / pair.query
    map_dir = work / f"map-{abs(hash(pair.name))}"
    kmap = build_map(
        ref,
        map_dir,
        MapBuildConfig(spacing_m=1.0, keyframe_spacing_m=1.0, start=pair.start, stop=pair.stop),
    )
    rows: list[dict[str, Any]] = []
    for scorer_name in SCORER_NAMES:
        rows.extend(_baseline_rows(pair, kmap, scorer_name, query))
        rows.append(_filter_row(pair, kmap, scorer_name, query, seed))
    return rows


def _pct(v: Any) -> str:
    return "–" if v is None else f"{100 * float(v):.1f} %"


def markdown_table(rows: list[dict[str, Any]]) -> str:
    """The accuracy table as Markdown."""
    head = (
        "| pair | method | scorer | frames | converged at frame | within tol. (after conv.) | within tol. (all) | median error |\n"
        "|---|---|---|---:|---:|---:|---:|---:|\n"
    )
    lines = []
    for r in rows:
        conv = r.get("converged_at_frame")
        lines.append(
            f"| {r['pair']} (±{r['tolerance']:g}) | {r['method']} | {r['scorer']} | {r['frames']} | "
            f"{'never' if conv is None else conv} | {_pct(r.get('fraction_within_tolerance_after_convergence'))} | "
            f"{_pct(r.get('fraction_within_tolerance'))} | "
            f"{'–' if r.get('median_error') is None else format(r['median_error'], '.2f')} {r['error_unit']} |"
        )
    return head + "\n".join(lines) + "\n"


def summary_table(rows: list[dict[str, Any]]) -> str:
    """The short accuracy table (the README's): per pair, the particle filter's share of all
    frames within tolerance with each scorer, and the best baseline."""
    scorers = list(dict.fromkeys(r["scorer"] for r in rows))
    head = "| pair (tolerance) | " + " | ".join(f"particle filter, {s}" for s in scorers)
    head += " | best baseline |\n|---|" + "---:|" * (len(scorers) + 1) + "\n"
    lines = []
    for pair in dict.fromkeys(r["pair"] for r in rows):
        mine = [r for r in rows if r["pair"] == pair]
        pf = {r["scorer"]: r for r in mine if r["method"] == "particle filter"}
        base = [r for r in mine if r["method"] != "particle filter"]
        best = max(base, key=lambda r: r.get("fraction_within_tolerance") or 0.0, default=None)
        cells = [_pct(pf[s].get("fraction_within_tolerance")) if s in pf else "–" for s in scorers]
        best_text = "–" if best is None else (
            f"{_pct(best.get('fraction_within_tolerance'))} ({best['method'].split()[0]}, {best['scorer']})"
        )  # fmt: skip
        tol = mine[0]["tolerance"]
        lines.append(
            f"| {pair} (±{tol:g} {mine[0]['error_unit']}) | "
            + " | ".join(cells)
            + f" | {best_text} |"
        )
    return head + "\n".join(lines) + "\n"


def replace_between_markers(
    path: Path, text: str, start: str = README_START, end: str = README_END
) -> None:
    """Put ``text`` between two marker comments of a README (atomically)."""
    content = path.read_text(encoding="utf-8")
    if start not in content or end not in content:
        raise VizlocError(f"{path}: markers {start} / {end} not found")
    head, rest = content.split(start, 1)
    _, tail = rest.split(end, 1)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(f"{head}{start}\n{text}{end}{tail}", encoding="utf-8")
    tmp.replace(path)


def run_eval(
    data_dir: str | Path | None = None,
    quick: bool = False,
    markdown: str | Path | None = None,
    readme: str | Path | list[str | Path] | None = None,
    seed: int = 0,
) -> list[dict[str, Any]]:
    """Evaluate every pair; print the table and write it where asked: ``markdown`` gets the
    table; each file of ``readme`` gets the full table between its ``eval`` markers and the
    short one (:func:`summary_table`) between its ``eval-summary`` markers, whichever it has."""
    root = datasets_root(data_dir)
    readmes = [readme] if isinstance(readme, str | Path) else readme or []
    for path in readmes:  # checked before a minute of evaluation, not after
        content = Path(path).read_text(encoding="utf-8")
        if not any(a in content and b in content for a, b in _MARKERS):
            raise VizlocError(f"{path}: neither the eval nor the eval-summary markers are there")
    work = Path(tempfile.mkdtemp(prefix="vizloc-eval-"))
    rows: list[dict[str, Any]] = []
    try:
        for pair in pairs(quick):
            t0 = time.perf_counter()
            rows.extend(evaluate_pair(pair, root, work, seed))
            print(f"eval: {pair.name} done in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    table = markdown_table(rows)
    command = "vizloc eval" + (" --quick" if quick else "")
    text = f"Produced by `{command}` (seed {seed}).\n\n{table}"
    print(text)
    if markdown:
        Path(markdown).write_text(text, encoding="utf-8")
    summary = (
        f"Produced by `{command}` (seed {seed}); share of all frames within the tolerance.\n\n"
    )
    summary += summary_table(rows)
    for path in readmes:
        content = Path(path).read_text(encoding="utf-8")
        blocks = [(text, README_START, README_END), (summary, SUMMARY_START, SUMMARY_END)]
        found = [b for b in blocks if b[1] in content and b[2] in content]
        if not found:
            raise VizlocError(f"{path}: neither the eval nor the eval-summary markers are there")
        for block, start, end in found:
            replace_between_markers(Path(path), block, start, end)
    return rows


__all__ = ["Pair", "evaluate_pair", "markdown_table", "pairs", "run_eval", "score_matrix"]
