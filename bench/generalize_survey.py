"""Surveys of one kind of case each, for ``bench/generalize.py --survey KIND``: many instances of
a kind the README's table shows once, so a claim about the kind rests on more than one drive.

* ``starts``: every Gardens Point ordered pair, started at frames 20, 40, …, 160 (48 queries);
  goal: the pair's accuracy (day ↔ day 95 %, day_right ↔ night_right 90 %, day_left ↔
  night_right 70 %) and ``localized`` within 15 frames.
* ``kidnaps``: 16 jumps of 40–110 frames mid-query on the Gardens Point pairs (forward and
  back, day and night, one query played backwards, one at every 2nd frame); goal: within
  tolerance again ≤ 10 frames after the jump, ≤ 3 steps ``localized`` while wrong.
* ``cameras``: every Gardens Point ordered pair through three other cameras (the README's, a
  second one and a wider one: the central 75 % of the rows), beside the pair itself; goal:
  within 5 points of the original.
* ``offmap``: queries of places a map does not hold (13): Nordland stretches of one season or
  the other against a map of another part of the same route, one dataset against the other's
  map, and trains slowing into a station against either; goal: ≤ 1 % of steps ``localized``
  on every seed.

The table (one row per case: the full table's cell, its goal, met or not) and a first line
counting the cases that meet their goal go between ``<!-- generalize-survey-KIND:start -->`` /
``end`` of ``--docs`` (docs/localization.md).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from generalize import Case, camera_b, image_files, other_camera, wide_rows
from generalize_tables import _agg, _within, cell

SURVEYS = ("starts", "kidnaps", "cameras", "offmap")
NAMES = ("day_left", "day_right", "night_right")
# the accuracy goal of a Gardens Point pair (its two names in either order)
PAIR_FLOOR = {
    frozenset(("day_left", "day_right")): 0.95,
    frozenset(("day_right", "night_right")): 0.90,
    frozenset(("day_left", "night_right")): 0.70,
}
# (query, map, query frames as ranges (start, stop, step)): the jump is where the first ends
KIDNAPS = (
    ("day_right", "day_left", ((0, 150, 1), (80, 200, 1))),
    ("day_right", "day_left", ((0, 50, 1), (100, 200, 1))),
    ("day_right", "day_left", ((0, 80, 1), (130, 200, 1))),
    ("day_right", "day_left", ((0, 120, 1), (40, 200, 1))),
    ("day_right", "day_left", ((0, 180, 1), (60, 200, 1))),
    ("day_left", "day_right", ((0, 50, 1), (100, 200, 1))),
    ("day_left", "day_right", ((0, 80, 1), (130, 200, 1))),
    ("day_left", "day_right", ((0, 120, 1), (40, 200, 1))),
    ("day_left", "day_right", ((0, 150, 1), (80, 200, 1))),
    ("day_left", "day_right", ((0, 100, 1), (150, 200, 1))),
    ("night_right", "day_right", ((0, 100, 1), (150, 200, 1))),
    ("night_right", "day_right", ((0, 120, 1), (40, 200, 1))),
    ("day_right", "night_right", ((0, 70, 1), (130, 200, 1))),
    ("day_left", "day_right", ((199, 119, -1), (60, -1, -1))),
    ("day_right", "day_left", ((30, 131, 1), (190, 200, 1))),
    ("day_right", "day_left", ((0, 99, 2), (150, 199, 2))),
)
# (query drive, its frames (start, stop, step), map): places the map does not hold. The
# Nordland maps hold part of the route; its seasons' frames are aligned, so a stretch of
# either season outside the map's frames is off it.
OFFMAP = (
    ("nl_summer", (2000, 2200, 1), "nl_summer[0:1500]"),
    ("nl_winter", (2500, 2700, 1), "nl_summer[0:1500]"),
    ("nl_winter", (1600, 1800, 1), "nl_summer[0:1500]"),
    ("nl_summer", (200, 400, 1), "nl_winter[1800:3576]"),
    ("nl_winter", (600, 800, 1), "nl_winter[1800:3576]"),
    ("nl_summer", (1000, 1300, 2), "nl_winter[1800:3576]"),
    ("gp_day_right", (0, 200, 1), "nl_winter"),
    ("gp_night_right", (0, 200, 1), "nl_summer"),
    ("nl_summer", (3000, 3576, 4), "gp_night_right"),
    # trains slowing into a station (frames differing from the one before by 0.01–0.05)
    ("nl_winter", (3100, 3400, 2), "gp_night_right"),
    ("nl_summer", (1900, 2100, 1), "gp_day_right"),
    ("nl_winter", (3150, 3400, 1), "nl_summer[0:1500]"),
    ("nl_summer", (450, 650, 1), "gp_day_left"),
)
DRIVES = {
    "gp_day_right": "gardens_point_walking/day_right",
    "gp_night_right": "gardens_point_walking/night_right",
    "nl_summer": "nordland_trimmed/summer",
    "nl_winter": "nordland_trimmed/winter",
}
CAMERAS = (
    ("another camera", other_camera),
    ("camera B", camera_b),
    ("a wider camera", wide_rows),
)


def _pairs() -> list[tuple[str, str]]:
    return [(q, r) for q in NAMES for r in NAMES if q != r]


def _ranges(parts: tuple[tuple[int, int, int], ...]) -> str:
    def one(a: int, b: int, s: int) -> str:
        last = b - s if (b - a) % s == 0 else a + s * ((b - a) // s)
        return f"{a}–{last}" + ("" if abs(s) == 1 else f" every {abs(s)}")

    return ", then ".join(one(*p) for p in parts)


def survey_cases(root: Path, kind: str) -> list[Case]:
    """The cases of survey ``kind`` (one of :data:`SURVEYS`)."""
    gp = root / "gardens_point_walking"
    f = {name: image_files(gp / name) for name in NAMES}
    idx = np.arange(200)
    cases = []
    if kind == "starts":
        for q, ref in _pairs():
            floor = PAIR_FLOOR[frozenset((q, ref))]
            for start in range(20, 180, 20):
                order = idx[start:]
                cases.append(
                    Case(
                        f"{q} from frame {start} vs {ref}",
                        "start",
                        f"gp_{ref}",
                        [f[q][i] for i in order],
                        order,
                        2,
                        f"≥ {100 * floor:.0f} %, localized ≤ 15",
                    )
                )
    elif kind == "kidnaps":
        for q, ref, parts in KIDNAPS:
            order = np.concatenate([np.arange(*p) for p in parts])
            cases.append(
                Case(
                    f"{q} {_ranges(parts)} vs {ref}",
                    "kidnap",
                    f"gp_{ref}",
                    [f[q][i] for i in order],
                    order,
                    2,
                    "back ≤ 10, wrong ≤ 3",
                    jump_at=len(np.arange(*parts[0])),
                )
            )
    elif kind == "cameras":
        for q, ref in _pairs():
            for label, transform in (("", None), *CAMERAS):
                through = f" through {label}" if label else ""
                cases.append(
                    Case(
                        f"{q}{through} vs {ref}",
                        "camera" if label else "gp pair",
                        f"gp_{ref}",
                        f[q],
                        idx,
                        2,
                        "≤ 5 pts below the original" if label else "the original",
                        transform=transform,
                    )
                )
    elif kind == "offmap":
        for drive, (a, b, step), map_key in OFFMAP:
            files = image_files(root / DRIVES[drive])[a:b:step]
            every = "" if step == 1 else f" every {step}"
            cases.append(
                Case(
                    f"{drive} {a}–{b - 1}{every} vs the {map_key} map",
                    "off-map",
                    map_key,
                    files,
                    None,
                    2,
                    "≤ 1 % localized (every seed)",
                )
            )
    else:
        raise ValueError(f"unknown survey {kind!r}; choose one of {', '.join(SURVEYS)}")
    return cases


def _met(case: Case, runs: list[dict[str, Any]], original: dict[str, float]) -> bool | None:
    """Whether ``case`` meets its goal (None: it is the original a camera is held against, or
    a camera whose original was not run)."""
    if case.kind == "kidnap":
        back = max(r["back_after"] if r["back_after"] is not None else 999 for r in runs)
        return back <= 10 and max(r["localized_wrong_after_jump"] for r in runs) <= 3
    if case.kind == "off-map":
        return max(r["localized_share"] for r in runs) <= 0.01
    mean, worst, all_ = _agg(runs)
    if case.kind == "start":
        conv = [r["converged_at"] for r in runs]
        floor = float(case.goal.split("%")[0].strip("≥ ")) / 100
        return _within(mean, worst, all_, floor) and None not in conv and max(conv) <= 15
    if case.kind == "camera":
        plain = case.name.split(" through ")[0] + " vs " + case.name.split(" vs ")[-1]
        if plain not in original:  # left out of this run (``--only``): nothing to hold it against
            return None
        return mean >= original[plain] - 0.05
    return None


def survey_table(cases: list[Case], scorer: str, cmd: str) -> str:
    """The survey's table for ``scorer``'s results, with a first line counting the cases met."""
    original = {c.name: _agg(c.results[scorer])[0] for c in cases if c.kind == "gp pair"}
    rows, met = [], []
    for case in cases:
        runs = case.results[scorer]
        ok = _met(case, runs, original)
        if ok is not None:
            met.append(ok)
        verdict = "–" if ok is None else ("yes" if ok else "**no**")
        rows.append(
            f"| {case.name} (±{case.tolerance:g}) | {case.goal} | {cell(runs, case)} | {verdict} |"
        )
    head = (
        f"Produced by `{cmd}` (`{scorer}`, the default configuration): **{sum(met)} of "
        f"{len(met)}** cases meet their goal. Cells as in the full table: within tolerance after "
        "the first `localized` step, mean (worst seed) / over all frames, first localized step "
        "(worst seed); a kidnap's steps from the jump until within tolerance and steps "
        "`localized` while wrong after it.\n\n"
        "| case | goal | filter | met |\n|---|---|---|---|\n"
    )
    return head + "\n".join(rows) + "\n"
