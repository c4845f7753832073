"""Generalization bench: the visual localizer on cases nobody tuned it on, one configuration.

    python bench/generalize.py [--quick] [--seeds 0,1,2] [--scorers combined,patch-sad,edge-ncc]
                               [--readme README.md] [--data-dir DIR]

Cases (maps of one key frame per reference frame, frames 1 m / 1 s apart; truth is a
``frame,ref_frame`` correspondence, so reversed, subsampled and cut queries are scored right):

* Nordland summer → winter and winter → summer, 1,000-frame windows at offsets drawn from
  ``numpy.random.default_rng(WINDOW_SEED)`` in [0, 2576], always against a map of the **whole**
  route of the other season (±1 frame); and all 3,576 frames summer → winter.
* Gardens Point: all 6 ordered pairs of day_left / day_right / night_right (±2 frames).
* day_right against day_left: played backwards (199 → 0), every 2nd and every 3rd frame,
  every frame twice, starting at frame 100, and a kidnap (0–99 then 150–199).
* Off the map: 150 Nordland winter frames (every 20th) against the Gardens Point day_left map,
  and Gardens Point night_right against the Nordland summer map: the share of steps
  ``localized`` (goal ≤ 1 %).
* Another camera: day_right through gamma 0.7 and 1.3× exposure, a 10 % crop, 3° of roll, JPEG
  quality 15 and a Gaussian blur (σ = 1.5 px), against day_left (goal: within 5 points of the
  original).

For every case and scorer: the particle filter with the default configuration (only the scorer
changes) over the seeds, "within tolerance after the first ``localized`` step" (mean and worst
seed), within tolerance over all frames, and the first localized frame; beside it, the
single-frame best match and the causal SeqSLAM search on the same K. ``--quick`` runs a subset
(seed 0, the default scorer, shorter Nordland windows) in a few minutes.

Query folders are symbolic links (or, for the other camera, images written) in a temporary
folder; nothing is copied into the repository. ``--readme`` replaces the table between
``<!-- generalize:start -->`` and ``<!-- generalize:end -->``.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from vizloc.io.datasets import datasets_root
from vizloc.io.sources import IMAGE_EXTS, natural_key
from vizloc.route.baselines import seqslam, single_frame_best
from vizloc.route.engine import LocalizeConfig, localize, make_context
from vizloc.route.evaluate import replace_between_markers, score_matrix
from vizloc.route.keyframes import KeyframeMap, MapBuildConfig, build_map
from vizloc.route.truthfiles import CorrespondenceTruth

WINDOW_SEED = 2026  # offsets of the Nordland windows
README_START = "<!-- generalize:start -->"
README_END = "<!-- generalize:end -->"
NORDLAND_FRAMES = 3576
DEFAULT_SCORER = LocalizeConfig().scorer


@dataclass
class Case:
    """A query: its frames (paths into a reference folder), truth and the map it runs against."""

    name: str
    kind: str
    map_key: str
    frames: list[Path]
    ref_frames: np.ndarray | None  # (T,) reference frame of each query frame; None = off-map
    tolerance: float
    goal: str
    transform: Callable[[np.ndarray], np.ndarray] | None = None
    jump_at: int | None = None  # kidnap: the step of the jump
    results: dict[str, Any] = field(default_factory=dict)


def image_files(folder: Path) -> list[Path]:
    files = [p for p in folder.iterdir() if p.suffix.lower() in IMAGE_EXTS]
    return sorted(files, key=lambda p: natural_key(p.name))


def other_camera(image: np.ndarray) -> np.ndarray:
    """Another camera: gamma 0.7, 1.3× exposure, 10 % crop, 3° roll, JPEG q15, blur σ 1.5."""
    img = image.astype(np.float32) / 255.0
    img = np.clip(1.3 * img**0.7, 0.0, 1.0)
    h, w = img.shape[:2]
    dy, dx = int(0.05 * h), int(0.05 * w)
    img = cv2.resize(img[dy : h - dy, dx : w - dx], (w, h), interpolation=cv2.INTER_LINEAR)
    rot = cv2.getRotationMatrix2D((w / 2, h / 2), 3.0, 1.0)
    img = cv2.warpAffine(img, rot, (w, h), borderMode=cv2.BORDER_REFLECT)
    img = cv2.GaussianBlur(img, (0, 0), 1.5)
    out = (img * 255.0 + 0.5).astype(np.uint8)
    ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, 15])
    assert ok
    return cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)


def window_offsets(n: int, length: int) -> list[int]:
    rng = np.random.default_rng(WINDOW_SEED)
    return sorted(int(o) for o in rng.integers(0, NORDLAND_FRAMES - length + 1, n))


def make_cases(root: Path, quick: bool) -> list[Case]:
    gp = root / "gardens_point_walking"
    nl = root / "nordland_trimmed"
    f = {name: image_files(gp / name) for name in ("day_left", "day_right", "night_right")}
    nf = {name: image_files(nl / name) for name in ("summer", "winter")}
    idx = np.arange(200)
    cases: list[Case] = []
    length = 300 if quick else 1000
    for ref, q in (("summer", "winter"), ("winter", "summer")):
        for o in window_offsets(1 if quick else 3, length):
            sl = np.arange(o, o + length)
            cases.append(
                Case(
                    f"Nordland {ref} → {q}, window [{o}, {o + length})",
                    "nordland window",
                    f"nl_{ref}",
                    [nf[q][i] for i in sl],
                    sl,
                    1,
                    "≥ 90 %",
                )
            )
        if quick:
            break
    if not quick:
        cases.append(
            Case(
                "Nordland summer → winter, all 3,576 frames",
                "nordland all",
                "nl_summer",
                nf["winter"],
                np.arange(NORDLAND_FRAMES),
                1,
                "≥ 90 %, converged ≤ 50",
            )
        )
    pairs = [("day_left", "day_right"), ("day_right", "night_right"), ("day_left", "night_right")]
    if not quick:
        pairs += [(b, a) for a, b in pairs]
    goals = {"day_left day_right": "≥ 95 %", "day_right night_right": "≥ 90 %"}
    for ref, q in pairs:
        key = " ".join(sorted((ref, q)))
        cases.append(
            Case(
                f"Gardens Point {ref} → {q}",
                "gp pair",
                f"gp_{ref}",
                f[q],
                idx,
                2,
                goals.get(key, "≥ 70 %"),
            )
        )
    variants = [
        ("backwards (199 → 0)", idx[::-1], "≥ 90 %"),
        ("every 3rd frame", idx[::3], "≥ 90 %"),
        ("kidnap: 0–99, then 150–199", np.r_[0:100, 150:200], "back ≤ 10, wrong ≤ 3"),
    ]
    if not quick:
        variants[1:1] = [
            ("every 2nd frame", idx[::2], "≥ 90 %"),
            ("every frame twice", np.repeat(idx, 2), "≥ 90 %"),
            ("from frame 100", idx[100:], "≥ 95 %, localized ≤ 15"),
        ]
    for label, order, goal in variants:
        cases.append(
            Case(
                f"day_right {label} vs day_left",
                "variant",
                "gp_day_left",
                [f["day_right"][i] for i in order],
                order,
                2,
                goal,
                jump_at=100 if label.startswith("kidnap") else None,
            )
        )
    cases.append(
        Case(
            "day_right through another camera vs day_left",
            "camera",
            "gp_day_left",
            f["day_right"],
            idx,
            2,
            "≤ 5 pts below the original",
            transform=other_camera,
        )
    )
    cases.append(
        Case(
            "off the map: 150 Nordland winter frames vs GP day_left",
            "off-map",
            "gp_day_left",
            nf["winter"][::20][:150],
            None,
            2,
            "≤ 1 % localized",
        )
    )
    if not quick:
        cases.append(
            Case(
                "off the map: GP night_right vs Nordland summer",
                "off-map",
                "nl_summer",
                f["night_right"],
                None,
                2,
                "≤ 1 % localized",
            )
        )
    return cases


def query_folder(case: Case, work: Path) -> Path:
    """The case's frames as a folder: symbolic links, or transformed images."""
    folder = work / f"q{abs(hash(case.name)) % 10**10}"
    if folder.exists():
        return folder
    folder.mkdir()
    for i, src in enumerate(case.frames):
        dst = folder / f"{i:06d}{src.suffix.lower()}"
        if case.transform is None:
            dst.symlink_to(src.resolve())
        else:
            image = cv2.imread(str(src), cv2.IMREAD_COLOR)
            cv2.imwrite(str(dst.with_suffix(".png")), case.transform(image))
    return folder


def build_maps(root: Path, work: Path, keys: set[str]) -> dict[str, KeyframeMap]:
    folders = {
        "gp_day_left": root / "gardens_point_walking/day_left",
        "gp_day_right": root / "gardens_point_walking/day_right",
        "gp_night_right": root / "gardens_point_walking/night_right",
        "nl_summer": root / "nordland_trimmed/summer",
        "nl_winter": root / "nordland_trimmed/winter",
    }
    out = {}
    for key in sorted(keys):
        t0 = time.perf_counter()
        out[key] = build_map(
            folders[key], work / f"map_{key}", MapBuildConfig(spacing_m=1.0, keyframe_spacing_m=1.0)
        )
        print(
            f"map {key}: {out[key].size} key frames, {time.perf_counter() - t0:.1f} s",
            file=sys.stderr,
        )
    return out


def filter_run(
    case: Case, kmap: KeyframeMap, query: Path, scorer: str, seed: int
) -> dict[str, Any]:
    truth = None
    if case.ref_frames is not None:
        table = {i: np.array([int(r)]) for i, r in enumerate(case.ref_frames)}
        truth = CorrespondenceTruth(kmap, table, tolerance=case.tolerance)
    ctx = make_context(kmap, LocalizeConfig(scorer=scorer), truth)
    err, loc, outside = [], [], []
    t0 = time.perf_counter()
    for step in localize(ctx, query, seed=seed):
        err.append(np.nan if step.error is None else step.error)
        loc.append(step.localization == "localized")
        outside.append(step.outside_map)
    fps = len(err) / (time.perf_counter() - t0)
    e, localized = np.asarray(err), np.asarray(loc)
    out: dict[str, Any] = {"localized_share": float(localized.mean()), "frames_per_s": fps}
    if case.ref_frames is None:
        return out
    ok = e <= case.tolerance
    first = np.flatnonzero(localized)
    c = int(first[0]) if first.size else None
    out.update(
        after=float(ok[c:].mean()) if c is not None else 0.0,
        all=float(ok.mean()),
        converged_at=c,
        localized_wrong=int(np.sum(localized & ~ok)),
    )
    if case.jump_at is not None:
        j = case.jump_at
        back = np.flatnonzero(ok[j:])
        out["back_after"] = int(back[0]) if back.size else None
        out["localized_wrong_after_jump"] = int(np.sum(localized[j:] & ~ok[j:]))
    return out


def baseline_runs(case: Case, kmap: KeyframeMap, query: Path, scorer: str) -> dict[str, float]:
    if case.ref_frames is None:
        return {}
    scores, _ = score_matrix(kmap, scorer, query, 0, None)
    rate = kmap.nominal_speed_mps / kmap.keyframe_spacing_m
    out = {}
    for name, kf in (("single", single_frame_best(scores)), ("seqslam", seqslam(scores, rate))):
        est = kmap.frame_index[kf].astype(np.float64)
        out[name] = float(np.mean(np.abs(est - case.ref_frames) <= case.tolerance))
    return out


def _pct(v: float | None) -> str:
    return "–" if v is None else f"{100 * v:.0f}"


def summarize(runs: list[dict[str, Any]], case: Case) -> str:
    """One table cell: 'after (worst seed) / all, conv' or the off-map share or the kidnap."""
    if case.ref_frames is None:
        return f"{100 * np.mean([r['localized_share'] for r in runs]):.1f} % loc."
    after = [r["after"] for r in runs]
    cell = f"{_pct(float(np.mean(after)))} ({_pct(min(after))}) / {_pct(float(np.mean([r['all'] for r in runs])))}"
    conv = [r["converged_at"] for r in runs]
    cell += f", {max(conv) if None not in conv else 'never'}"
    if case.jump_at is not None:
        back = [r["back_after"] for r in runs]
        wrong = [r["localized_wrong_after_jump"] for r in runs]
        cell += f"; back {max(b if b is not None else 999 for b in back)}, wrong {max(wrong)}"
    return cell


def markdown(cases: list[Case], scorers: list[str], seeds: list[int], quick: bool) -> str:
    cmd = "python bench/generalize.py" + (" --quick" if quick else "")
    head = (
        f"Produced by `{cmd}` (seeds {', '.join(map(str, seeds))}; Nordland window offsets from "
        f"`default_rng({WINDOW_SEED})`). Filter cells: within tolerance after the first "
        "`localized` step, mean (worst seed) / over all frames, first localized step (worst "
        "seed); kidnap: steps from the jump until within tolerance, steps `localized` while "
        "wrong after it. Baselines: within tolerance over all frames, on the default scorer's K.\n\n"
    )
    cols = [f"filter, {s}" for s in scorers] + [
        f"single frame ({DEFAULT_SCORER})",
        f"SeqSLAM ({DEFAULT_SCORER})",
    ]
    lines = ["| case | goal | " + " | ".join(cols) + " |", "|---|---|" + "---|" * len(cols)]
    for case in cases:
        cells = [summarize(case.results[s], case) if s in case.results else "–" for s in scorers]
        base = case.results.get("baselines", {})
        cells += [_pct(base.get("single")), _pct(base.get("seqslam"))]
        tol = f" (±{case.tolerance:g})" if case.ref_frames is not None else ""
        lines.append(f"| {case.name}{tol} | {case.goal} | " + " | ".join(cells) + " |")
    return head + "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="a subset, seed 0, default scorer")
    ap.add_argument("--seeds", default=None, help="comma-separated seeds (default 0,1,2)")
    ap.add_argument("--scorers", default=None, help="comma-separated scorers (default all)")
    ap.add_argument("--readme", default=None, help="write the table between the markers here")
    ap.add_argument("--markdown", default=None, help="also write the table to this file")
    ap.add_argument("--data-dir", default=None)
    ap.add_argument("--only", default=None, help="run only cases whose name contains this")
    args = ap.parse_args(argv)
    from vizloc.route.scoring import SCORER_NAMES

    seeds = [0] if args.quick else [0, 1, 2]
    if args.seeds:
        seeds = [int(s) for s in args.seeds.split(",")]
    scorers = [DEFAULT_SCORER] if args.quick else list(SCORER_NAMES)
    if args.scorers:
        scorers = args.scorers.split(",")
    root = datasets_root(args.data_dir)
    cases = make_cases(root, args.quick)
    if args.only:
        cases = [c for c in cases if args.only in c.name]
    work = Path(tempfile.mkdtemp(prefix="vizloc-generalize-"))
    started = time.perf_counter()
    try:
        maps = build_maps(root, work, {c.map_key for c in cases})
        for case in cases:
            t0 = time.perf_counter()
            query = query_folder(case, work)
            kmap = maps[case.map_key]
            case.results["baselines"] = baseline_runs(case, kmap, query, DEFAULT_SCORER)
            for scorer in scorers:
                case.results[scorer] = [filter_run(case, kmap, query, scorer, s) for s in seeds]
            cells = " | ".join(summarize(case.results[s], case) for s in scorers)
            print(
                f"{case.name}: {cells} ({time.perf_counter() - t0:.0f} s)",
                file=sys.stderr,
                flush=True,
            )
    finally:
        shutil.rmtree(work, ignore_errors=True)
    text = markdown(cases, scorers, seeds, args.quick)
    text += f"\n({time.perf_counter() - started:.0f} s.)\n"
    print(text)
    if args.markdown:
        Path(args.markdown).write_text(text, encoding="utf-8")
    if args.readme:
        replace_between_markers(Path(args.readme), text, README_START, README_END)
    return 0


if __name__ == "__main__":
    sys.exit(main())
