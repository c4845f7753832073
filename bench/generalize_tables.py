"""The tables of ``bench/generalize.py``: the full one (every case, every scorer, both
baselines) for docs/localization.md, and the README's summary (one row per goal of issue #12,
the worst case of each kind, and whether it is met), both computed from the same results.

A case's results are per scorer a list over seeds of dicts: ``after`` (within tolerance after
the first ``localized`` step), ``all`` (over all frames), ``converged_at`` (first localized
step or None), ``localized_share``, and for a kidnap ``back_after`` / ``localized_wrong_after_jump``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

README_MARKER = "generalize-summary"
DOCS_MARKER = "generalize"
HELD_OUT_MARKER = "generalize-held-out"  # the --held-out table in docs/localization.md


def _pct(v: float | None) -> str:
    return "–" if v is None else f"{100 * v:.0f}"


def cell(runs: list[dict[str, Any]], case: Any) -> str:
    """One cell of the full table: 'after (worst seed) / all, first localized' (or the
    off-map share, or the kidnap's recovery)."""
    if case.ref_frames is None:
        return f"{100 * np.mean([r['localized_share'] for r in runs]):.1f} % loc."
    after = [r["after"] for r in runs]
    text = f"{_pct(float(np.mean(after)))} ({_pct(min(after))}) / {_pct(float(np.mean([r['all'] for r in runs])))}"
    conv = [r["converged_at"] for r in runs]
    text += f", {max(conv) if None not in conv else 'never'}"
    if case.jump_at is not None:
        back = [r["back_after"] for r in runs]
        wrong = [r["localized_wrong_after_jump"] for r in runs]
        text += f"; back {max(b if b is not None else 999 for b in back)}, wrong {max(wrong)}"
    return text


def full_table(
    cases: list[Any], scorers: list[str], seeds: list[int], cmd: str, default: str, seed: int
) -> str:
    head = (
        f"Produced by `{cmd}` (seeds {', '.join(map(str, seeds))}; Nordland window offsets from "
        f"`default_rng({seed})`). Filter cells: within tolerance after the first "
        "`localized` step, mean (worst seed) / over all frames, first localized step (worst "
        "seed); kidnap: steps from the jump until within tolerance, steps `localized` while "
        "wrong after it. Baselines: within tolerance over all frames, on the default scorer's K.\n\n"
    )
    cols = [f"filter, {s}" for s in scorers] + [f"single frame ({default})", f"SeqSLAM ({default})"]
    lines = ["| case | goal | " + " | ".join(cols) + " |", "|---|---|" + "---|" * len(cols)]
    for case in cases:
        cells = [cell(case.results[s], case) if s in case.results else "–" for s in scorers]
        base = case.results.get("baselines", {})
        cells += [_pct(base.get("single")), _pct(base.get("seqslam"))]
        tol = f" (±{case.tolerance:g})" if case.ref_frames is not None else ""
        lines.append(f"| {case.name}{tol} | {case.goal} | " + " | ".join(cells) + " |")
    return head + "\n".join(lines) + "\n"


def _agg(runs: list[dict[str, Any]]) -> tuple[float, float, float]:
    """``(mean after, worst seed's after, mean all)`` over seeds."""
    after = [r["after"] for r in runs]
    return float(np.mean(after)), float(min(after)), float(np.mean([r["all"] for r in runs]))


def _row(label: str, goal: str, figure: str, met: bool) -> str:
    return f"| {label} | {goal} | {figure} | {'yes' if met else '**no**'} |"


def _within(mean: float, worst: float, all_: float, floor: float) -> bool:
    """The issue's rule: mean ≥ floor, no seed 5 points below it, all frames ≤ 5 points lower."""
    return mean >= floor and worst >= floor - 0.05 and all_ >= mean - 0.05


def _accuracy_row(label: str, goal: str, floor: float, cases: list[Any], s: str) -> str:
    """The worst case of a kind (lowest mean after localization) against ``floor``."""
    aggs = [(c, *_agg(c.results[s])) for c in cases]
    case, mean, worst, all_ = min(aggs, key=lambda a: a[1])
    met = all(_within(m, w, a, floor) for _, m, w, a in aggs)
    figure = (
        f"{_pct(mean)} % (worst seed {_pct(worst)}, all frames {_pct(all_)}) at its worst of "
        f"{len(cases)}: {case.name}"
    )
    return _row(label, goal, figure, met)


def summary_table(cases: list[Any], s: str, cmd: str) -> str:
    """The README's rows, one per goal, from the default scorer's results ``s``."""
    by_kind: dict[str, list[Any]] = {}
    for c in cases:
        if s in c.results:
            by_kind.setdefault(c.kind, []).append(c)
    lines = [
        f"Produced by `{cmd}` with the default configuration (`{s}`; the full table with every "
        "case and both baselines is in [docs/localization.md](docs/localization.md#generalization)). "
        "Within tolerance after the first `localized` step, mean over the seeds; met = the "
        "mean reaches the goal, no seed is 5 points below it and all frames are no more than "
        "5 points lower.\n",
        "| case | goal | measured (the worst case of its kind) | met |",
        "|---|---|---|---|",
    ]
    if "nordland window" in by_kind:
        lines.append(
            _accuracy_row(
                "Nordland, 1,000-frame windows at drawn offsets, both seasons, whole route's map (±1)",
                "≥ 90 %",
                0.90,
                by_kind["nordland window"],
                s,
            )
        )
    if "nordland all" in by_kind:
        c = by_kind["nordland all"][0]
        mean, worst, all_ = _agg(c.results[s])
        conv = [r["converged_at"] for r in c.results[s]]
        first = max(conv) if None not in conv else None
        lines.append(
            _row(
                "Nordland summer → winter, all 3,576 frames (±1)",
                "≥ 90 %, localized ≤ 50",
                f"{_pct(mean)} % (worst seed {_pct(worst)}, all frames {_pct(all_)}), localized at step {first}",
                _within(mean, worst, all_, 0.90) and first is not None and first <= 50,
            )
        )
    gp = by_kind.get("gp pair", [])
    for label, floor, keys in (
        ("Gardens Point day ↔ day (±2)", 0.95, ("day_left → day_right", "day_right → day_left")),
        (
            "Gardens Point day_right ↔ night_right (±2)",
            0.90,
            ("day_right → night_right", "night_right → day_right"),
        ),
        (
            "Gardens Point day_left ↔ night_right (±2)",
            0.70,
            ("day_left → night_right", "night_right → day_left"),
        ),
    ):
        mine = [c for c in gp if any(k in c.name for k in keys)]
        if mine:
            lines.append(_accuracy_row(label, f"≥ {100 * floor:.0f} %", floor, mine, s))
    variants = by_kind.get("variant", [])
    for label, goal, keys in (
        ("played backwards", "≥ 90 %", ("backwards",)),
        ("every 2nd / 3rd frame, every frame twice, a stop", "≥ 90 %", ("every", "stopping")),
    ):
        mine = [c for c in variants if any(k in c.name for k in keys)]
        if mine:
            lines.append(_accuracy_row(f"day_right vs day_left, {label} (±2)", goal, 0.90, mine, s))
    start = [c for c in variants if "from frame" in c.name]
    if start:
        c = start[0]
        mean, worst, all_ = _agg(c.results[s])
        conv = [r["converged_at"] for r in c.results[s]]
        first = max(conv) if None not in conv else None
        lines.append(
            _row(
                f"{c.name} (±2)",
                "≥ 95 %, localized ≤ 15",
                f"{_pct(mean)} % (worst seed {_pct(worst)}, all frames {_pct(all_)}), localized at step {first}",
                _within(mean, worst, all_, 0.95) and first is not None and first <= 15,
            )
        )
    kidnap = [c for c in variants if c.jump_at is not None]
    if kidnap:
        runs = kidnap[0].results[s]
        back = max(r["back_after"] if r["back_after"] is not None else 999 for r in runs)
        wrong = max(r["localized_wrong_after_jump"] for r in runs)
        lines.append(
            _row(
                f"{kidnap[0].name}",
                "back ≤ 10 frames, ≤ 3 steps localized while wrong",
                f"back within tolerance {back} frames after the jump, localized while wrong {wrong} steps (worst seed)",
                back <= 10 and wrong <= 3,
            )
        )
    off = by_kind.get("off-map", [])
    if off:
        share = max(float(np.mean([r["localized_share"] for r in c.results[s]])) for c in off)
        lines.append(
            _row(
                f"off the map ({len(off)} queries of another place)",
                "≤ 1 % of steps localized",
                f"{100 * share:.1f} % at most",
                share <= 0.01,
            )
        )
    camera = by_kind.get("camera", [])
    pair = [c for c in gp if c.name.endswith("day_left → day_right")]
    if camera and pair:
        cam, ref = _agg(camera[0].results[s])[0], _agg(pair[0].results[s])[0]
        lines.append(
            _row(
                "day_right through another camera vs day_left (±2)",
                "within 5 points of the original",
                f"{100 * cam:.1f} % vs {100 * ref:.1f} % ({100 * (cam - ref):+.1f} points)",
                cam >= ref - 0.05,
            )
        )
    return "\n".join(lines) + "\n"
