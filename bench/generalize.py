"""Generalization bench: the visual localizer on cases nobody tuned it on, one configuration.

    python bench/generalize.py [--quick] [--seeds 0,1,2] [--scorers combined,patch-sad,edge-ncc]
                               [--readme README.md] [--data-dir DIR] [--only TEXT]
                               [--window-seed 2026] [--windows 3]
                               [--held-out --docs docs/localization.md] [--set KEY=VALUE ...]
                               [--survey starts|kidnaps|cameras|offmap --docs docs/localization.md]

Cases (maps of one key frame per reference frame, frames 1 m / 1 s apart; truth is a
``frame,ref_frame`` correspondence, so reversed, subsampled and cut queries are scored right):

* Nordland summer → winter and winter → summer, 1,000-frame windows at offsets drawn from
  ``numpy.random.default_rng(WINDOW_SEED)`` in [0, 2576], always against a map of the **whole**
  route of the other season (±1 frame); and all 3,576 frames summer → winter. Held-out
  windows: ``--window-seed S --windows K --only window --markdown FILE`` (the README's tables
  come from the default seed only).
* Gardens Point: all 6 ordered pairs of day_left / day_right / night_right (±2 frames).
* day_right against day_left: played backwards (199 → 0), every 2nd and every 3rd frame,
  every frame twice, stopping for 30 frames at frame 100, starting at frame 100, and a kidnap
  (0–99 then 150–199).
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

The filter runs are the trials of a sweep (:func:`vizloc.sweep.engine.run_sweep`: cases ×
scorers × seeds as Ray tasks on this machine, ``--parallel`` at a time, each an ordinary run
folder with a ``frame,ref_frame`` truth table), read back from their ``trajectory.csv``.

Query folders are symbolic links (or, for the other camera, images written) in a temporary
folder; nothing is copied into the repository. ``--set KEY=VALUE`` (repeatable, as ``vizloc
fork`` takes it: ``query_scale=0.92``) runs the filter with other parameters (the baselines
stay at the defaults); its tables go to ``--markdown`` only. ``--readme README.md`` writes the
summary (one row per goal, :mod:`generalize_tables`) between the README's
``<!-- generalize-summary:start -->``
/ ``end`` markers and the full table between ``<!-- generalize:start -->`` / ``end`` of
``docs/localization.md`` beside it (``--docs`` names another file).
"""

from __future__ import annotations

import argparse
import csv
import os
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
from generalize_tables import DOCS_MARKER, HELD_OUT_MARKER, README_MARKER, full_table, summary_table

from vizloc.cli.fork import read_params
from vizloc.configs import apply_mapping
from vizloc.errors import ConfigError
from vizloc.io.datasets import datasets_root
from vizloc.io.sources import IMAGE_EXTS, natural_key
from vizloc.route.baselines import seqslam, single_frame_best
from vizloc.route.engine import LocalizeConfig
from vizloc.route.evaluate import replace_between_markers, score_matrix
from vizloc.route.keyframes import KeyframeMap, MapBuildConfig, build_map
from vizloc.route.scorers_robust import zoomed
from vizloc.sweep.engine import run_sweep
from vizloc.sweep.spec import Case as SweepCase
from vizloc.sweep.spec import SweepSpec
from vizloc.sweep.trial import TRIALS_DIR

WINDOW_SEED = 2026  # offsets of the Nordland windows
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


def through_camera(
    image: np.ndarray,
    gamma: float,
    exposure: float,
    margin: float,
    roll_deg: float,
    blur_px: float,
    jpeg_quality: int,
) -> np.ndarray:
    """``image`` as another camera takes it: ``exposure · x^gamma``, ``margin`` of each side
    cropped off (and enlarged back), rolled, blurred, JPEG-compressed."""
    img = image.astype(np.float32) / 255.0
    img = cropped(np.clip(exposure * img**gamma, 0.0, 1.0), margin)
    h, w = img.shape[:2]
    rot = cv2.getRotationMatrix2D((w / 2, h / 2), roll_deg, 1.0)
    img = cv2.warpAffine(img, rot, (w, h), borderMode=cv2.BORDER_REFLECT)
    img = cv2.GaussianBlur(img, (0, 0), blur_px)
    out = (img * 255.0 + 0.5).astype(np.uint8)
    ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
    assert ok
    return cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)


def cropped(image: np.ndarray, margin: float) -> np.ndarray:
    """``image`` with ``margin`` of each side cut off, enlarged back to its size (a narrower
    field of view: a zoom of ``1 / (1 - 2 margin)``)."""
    h, w = image.shape[:2]
    dy, dx = int(margin * h), int(margin * w)
    return cv2.resize(image[dy : h - dy, dx : w - dx], (w, h), interpolation=cv2.INTER_LINEAR)


def uncropped(image: np.ndarray, margin: float) -> np.ndarray:
    """:func:`cropped` undone as far as it can be: shrunk about the centre by the crop's
    scale, the lost border mirrored (an oracle: the scale is known here)."""
    return zoomed(image, 1.0 - 2.0 * margin)


def other_camera(image: np.ndarray) -> np.ndarray:
    """Another camera: gamma 0.7, 1.3× exposure, 10 % crop, 3° roll, JPEG q15, blur σ 1.5."""
    return through_camera(image, 0.7, 1.3, 0.05, 3.0, 1.5, 15)


def window_offsets(n: int, length: int, seed: int = WINDOW_SEED) -> list[int]:
    rng = np.random.default_rng(seed)
    return sorted(int(o) for o in rng.integers(0, NORDLAND_FRAMES - length + 1, n))


def make_cases(
    root: Path, quick: bool, window_seed: int = WINDOW_SEED, windows: int = 3
) -> list[Case]:
    gp = root / "gardens_point_walking"
    nl = root / "nordland_trimmed"
    f = {name: image_files(gp / name) for name in ("day_left", "day_right", "night_right")}
    nf = {name: image_files(nl / name) for name in ("summer", "winter")}
    idx = np.arange(200)
    cases: list[Case] = []
    length = 300 if quick else 1000
    for ref, q in (("summer", "winter"), ("winter", "summer")):
        for o in window_offsets(1 if quick else windows, length, window_seed):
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
            ("stopping for 30 frames at frame 100", np.r_[0:101, [100] * 30, 101:200], "≥ 90 %"),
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


def camera_b(image: np.ndarray) -> np.ndarray:
    """A second camera, for the held-out set: gamma 1.3, 0.8× exposure, 8 % crop, −4° roll,
    JPEG q20, blur σ 1.0."""
    return through_camera(image, 1.3, 0.8, 0.04, -4.0, 1.0, 20)


def wide_rows(image: np.ndarray) -> np.ndarray:
    """A wider camera with the map camera's horizontal field of view: the central 75 % of the
    rows (Gardens Point's 960×540, 16:9, becomes 960×405, 2.37:1)."""
    h = image.shape[0]
    return image[h // 8 : h - h // 8]


def held_out_cases(root: Path) -> list[Case]:
    """Cases of the same kinds as the README's, on other pairs, speeds and cameras (``--held-out``:
    read from the full table; the README's summary is not written from them)."""
    gp = root / "gardens_point_walking"
    f = {name: image_files(gp / name) for name in ("day_left", "day_right", "night_right")}
    idx = np.arange(200)
    cases = [
        Case(
            "Gardens Point day_right → day_left",
            "gp pair",
            "gp_day_right",
            f["day_left"],
            idx,
            2,
            "≥ 95 %",
        )
    ]
    variants = [
        ("day_left", "day_right", "every 4th frame", idx[::4], "≥ 90 %", None),
        ("day_left", "day_right", "each frame three times", np.repeat(idx, 3), "≥ 90 %", None),
        ("day_left", "day_right", "backwards, every 2nd frame", idx[::-2], "≥ 90 %", None),
        (
            "day_right",
            "night_right",
            "stopping for 60 frames at frame 50",
            np.r_[0:51, [50] * 60, 51:200],
            "≥ 90 %",
            None,
        ),
        ("day_right", "night_right", "backwards (199 → 0)", idx[::-1], "≥ 90 %", None),
        ("day_right", "day_left", "from frame 60", idx[60:], "≥ 95 %, localized ≤ 15", None),
        # a start in front of a weak stretch (frames 85–95) and a night start
        ("day_right", "day_left", "from frame 80", idx[80:], "≥ 95 %, localized ≤ 15", None),
        ("day_left", "night_right", "from frame 100", idx[100:], "≥ 70 %, localized ≤ 15", None),
        (
            "day_left",
            "day_right",
            "at 2.5× (frames 0, 2.5, 5, … rounded)",
            np.round(np.arange(0, 199.5, 2.5)).astype(int),
            "≥ 90 %",
            None,
        ),
        (
            "day_right",
            "day_left",
            "kidnap back: 100–199, then 20–99",
            np.r_[100:200, 20:100],
            "back ≤ 10, wrong ≤ 3",
            100,
        ),
        (
            "day_left",
            "day_right",
            "kidnap back: 0–149, then 80–199",
            np.r_[0:150, 80:200],
            "back ≤ 10, wrong ≤ 3",
            150,
        ),
        (
            "day_left",
            "day_right",
            "every 2nd frame, kidnap: 0–98, then 150–198",
            np.r_[0:100:2, 150:200:2],
            "back ≤ 10, wrong ≤ 3",
            50,
        ),
        # kidnaps onto a map whose plainer half held the old mode (RouteFilterConfig
        # alternative_z): forward and back, both ways, and onto a night query
        (
            "day_right",
            "day_left",
            "kidnap: 0–49, then 100–199",
            np.r_[0:50, 100:200],
            "back ≤ 10, wrong ≤ 3",
            50,
        ),
        (
            "day_left",
            "day_right",
            "kidnap back: 0–179, then 60–199",
            np.r_[0:180, 60:200],
            "back ≤ 10, wrong ≤ 3",
            180,
        ),
        (
            "day_right",
            "day_left",
            "kidnap: 0–79, then 130–199",
            np.r_[0:80, 130:200],
            "back ≤ 10, wrong ≤ 3",
            80,
        ),
        (
            "night_right",
            "day_right",
            "kidnap: 0–69, then 130–199",
            np.r_[0:70, 130:200],
            "back ≤ 10, wrong ≤ 3",
            70,
        ),
    ]
    for ref, q, label, order, goal, jump in variants:
        cases.append(
            Case(
                f"{q} {label} vs {ref}",
                "variant",
                f"gp_{ref}",
                [f[q][i] for i in order],
                order,
                2,
                goal,
                jump_at=jump,
            )
        )
    nf = {name: image_files(root / "nordland_trimmed" / name) for name in ("summer", "winter")}
    backwards = np.arange(2900, 2300, -1)  # through the snowed-in plain, 2680-2830
    cases.append(
        Case(
            "Nordland summer backwards 2900 → 2300 vs the winter map",
            "variant",
            "nl_winter",
            [nf["summer"][i] for i in backwards],
            backwards,
            1,
            "≥ 90 %",
        )
    )
    for label, transform in (
        ("an 8 % crop", lambda im: cropped(im, 0.04)),
        ("an 8 % crop, its scale undone (oracle)", lambda im: uncropped(cropped(im, 0.04), 0.04)),
    ):
        cases.append(
            Case(
                f"day_left through {label} vs day_right",
                "camera",
                "gp_day_right",
                f["day_left"],
                idx,
                2,
                "≤ 5 pts below the original",
                transform=transform,
            )
        )
    for q, ref, label, transform in (
        ("day_left", "day_right", "camera B", camera_b),
        ("night_right", "day_left", "camera B", camera_b),
        ("day_left", "day_right", "a wider camera (the central 75 % of rows)", wide_rows),
    ):
        cases.append(
            Case(
                f"{q} through {label} vs {ref}",
                "camera",
                f"gp_{ref}",
                f[q],
                idx,
                2,
                "≤ 5 pts below the original",
                transform=transform,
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


def linked_frames(files: list[Path], folder: Path) -> Path:
    """``folder`` of symbolic links to ``files``, numbered in their order."""
    folder.mkdir(parents=True, exist_ok=True)
    for i, src in enumerate(files):
        (folder / f"{i:06d}{src.suffix.lower()}").symlink_to(src.resolve())
    return folder


def build_maps(root: Path, work: Path, keys: set[str]) -> dict[str, KeyframeMap]:
    """The maps of ``keys``: a drive's name (``folders`` below) for its whole route, or the
    name and a slice of its frames (``"nl_summer[0:1500]"``) for a map of part of it."""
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
        name, _, part = key.partition("[")
        source = folders[name]
        if part:  # "nl_summer[0:1500]": a map of those frames of the drive only
            start, stop = (int(v) for v in part.rstrip("]").split(":"))
            source = linked_frames(image_files(source)[start:stop], work / f"src_{key}")
        out[key] = build_map(
            source, work / f"map_{key}", MapBuildConfig(spacing_m=1.0, keyframe_spacing_m=1.0)
        )
        print(
            f"map {key}: {out[key].size} key frames, {time.perf_counter() - t0:.1f} s",
            file=sys.stderr,
        )
    return out


def run_stats(case: Case, trajectory: Path) -> dict[str, Any]:
    """The figures of one filter run of ``case`` from its ``trajectory.csv``."""
    with trajectory.open(encoding="utf-8", newline="") as fh:
        rows = list(csv.DictReader(fh))
    e = np.array([float(r["error"]) for r in rows])
    localized = np.array([r["localization"] == "localized" for r in rows])
    out: dict[str, Any] = {"localized_share": float(localized.mean())}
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


def filter_runs(
    cases: list[Case],
    queries: list[Path],
    work: Path,
    scorers: list[str],
    seeds: list[int],
    parallel: int,
    base: dict[str, Any] | None = None,
) -> None:
    """Every case × scorer × seed as the trials of one sweep; each case's ``results``;
    ``base``: parameters over the defaults of every run (nested like ``LocalizeConfig``)."""
    trial_cases = []
    for i, (case, query) in enumerate(zip(cases, queries, strict=True)):
        truth = None
        if case.ref_frames is not None:
            truth = work / f"truth-{i:02d}.csv"
            rows = "".join(f"{k},{int(r)}\n" for k, r in enumerate(case.ref_frames))
            truth.write_text("frame,ref_frame\n" + rows, encoding="utf-8")
        trial_cases.append(
            SweepCase(
                name=f"case{i:02d}",
                kind="visual",
                query=query,
                map_dir=work / f"map_{case.map_key}",
                truth=None if truth is None else str(truth),
                tolerance=case.tolerance,
            )
        )
    spec = SweepSpec(
        path=work / "generalize.toml",
        seeds=seeds,
        cases=trial_cases,
        base=dict(base or {}),
        param_sets=[{"scorer": s} for s in scorers],
        keys=["scorer"],
        goal=None,
    )
    sweep_dir = work / "sweep"
    rows = run_sweep(spec, sweep_dir, max_parallel=parallel)
    failed = [r for r in rows if r["status"] != "ok"]
    if failed:
        raise SystemExit(f"{len(failed)} trials failed, the first: {failed[0]['error']}")
    for t in spec.trials():
        case = cases[int(t.case.name[4:])]
        stats = run_stats(case, sweep_dir / TRIALS_DIR / t.id / "trajectory.csv")
        case.results.setdefault(t.params["scorer"], []).append(stats)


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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="a subset, seed 0, default scorer")
    ap.add_argument("--seeds", default=None, help="comma-separated seeds (default 0,1,2)")
    ap.add_argument("--scorers", default=None, help="comma-separated scorers (default all)")
    ap.add_argument("--readme", default=None, help="write the summary between its markers")
    ap.add_argument("--docs", default=None, help="the full table's file (docs/localization.md)")
    ap.add_argument("--markdown", default=None, help="also write the full table to this file")
    ap.add_argument("--parallel", type=int, default=os.cpu_count() or 1, help="trials at once")
    ap.add_argument("--data-dir", default=None)
    ap.add_argument("--only", default=None, help="run only cases whose name contains this")
    ap.add_argument(
        "--window-seed",
        type=int,
        default=WINDOW_SEED,
        help=f"seed of the Nordland window offsets (default {WINDOW_SEED}; another draws held-out windows)",
    )
    ap.add_argument("--windows", type=int, default=3, help="Nordland windows per direction")
    ap.add_argument(
        "--held-out",
        action="store_true",
        help="other pairs, speeds and a second camera instead (with --markdown; no README summary)",
    )
    ap.add_argument(
        "--survey",
        default=None,
        metavar="KIND",
        help="many cases of one kind instead (starts, kidnaps, cameras, offmap: bench/generalize_survey.py)",
    )
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a parameter of every filter run, as vizloc fork takes it (query_scale=0.92, "
        "filter.n_particles=500; with --markdown only: the tables are the defaults')",
    )
    args = ap.parse_args(argv)
    import generalize_survey  # it builds on this module's cases (a cycle at the top)

    if args.set and (args.readme or args.docs):
        ap.error("--set writes no README or docs table (they are the defaults'): use --markdown")
    try:
        base = read_params(None, args.set)
        apply_mapping(LocalizeConfig(), base)  # a wrong key or value stops here, before any work
    except ConfigError as exc:
        ap.error(str(exc))
    if args.windows < 1:
        ap.error("--windows must be >= 1")
    if args.held_out and args.readme:
        ap.error("--held-out writes no README table: use --docs FILE or --markdown FILE")
    if args.survey is not None and (args.readme or args.held_out):
        ap.error("--survey writes no README table and is no held-out run: use --docs or --markdown")
    if args.survey is not None and args.survey not in generalize_survey.SURVEYS:
        ap.error(f"--survey takes one of {', '.join(generalize_survey.SURVEYS)}")
    from vizloc.route.scoring import SCORER_NAMES

    seeds = [0] if args.quick else [0, 1, 2]
    if args.seeds:
        seeds = [int(s) for s in args.seeds.split(",")]
    scorers = [DEFAULT_SCORER] if args.quick else list(SCORER_NAMES)
    if args.scorers:
        scorers = args.scorers.split(",")
    root = datasets_root(args.data_dir)
    if args.survey is not None:
        cases = generalize_survey.survey_cases(root, args.survey)
    elif args.held_out:
        cases = held_out_cases(root)
    else:
        cases = make_cases(root, args.quick, args.window_seed, args.windows)
    if args.only:
        cases = [c for c in cases if args.only in c.name]
    work = Path(tempfile.mkdtemp(prefix="vizloc-generalize-"))
    started = time.perf_counter()
    try:
        maps = build_maps(root, work, {c.map_key for c in cases})
        queries = [query_folder(case, work) for case in cases]
        for case, query in zip(cases, queries, strict=True):
            if args.survey is None:  # a survey's table shows the filter only
                case.results["baselines"] = baseline_runs(
                    case, maps[case.map_key], query, DEFAULT_SCORER
                )
        filter_runs(cases, queries, work, scorers, seeds, args.parallel, base)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    cmd = " ".join(["python bench/generalize.py", *(sys.argv[1:] if argv is None else argv)])
    if args.survey is not None:
        text = generalize_survey.survey_table(cases, scorers[0], cmd)
        text += f"\n({time.perf_counter() - started:.0f} s, {args.parallel} trials at a time.)\n"
        print(text)
        if args.markdown:
            Path(args.markdown).write_text(text, encoding="utf-8")
        if args.docs:
            mark = f"generalize-survey-{args.survey}"
            replace_between_markers(
                Path(args.docs), text, f"<!-- {mark}:start -->", f"<!-- {mark}:end -->"
            )
        return 0
    text = full_table(cases, scorers, seeds, cmd, DEFAULT_SCORER, args.window_seed)
    text += f"\n({time.perf_counter() - started:.0f} s, {args.parallel} trials at a time.)\n"
    default_cases = scorers[0] == DEFAULT_SCORER and not args.held_out
    summary = summary_table(cases, scorers[0], cmd) if default_cases else ""
    print(summary + "\n" + text)
    if args.markdown:
        Path(args.markdown).write_text(text, encoding="utf-8")
    if args.held_out and args.docs:
        marks = (f"<!-- {HELD_OUT_MARKER}:start -->", f"<!-- {HELD_OUT_MARKER}:end -->")
        replace_between_markers(Path(args.docs), text, *marks)
    if args.readme:
        readme = Path(args.readme)
        docs = Path(args.docs) if args.docs else readme.parent / "docs" / "localization.md"
        marks = (f"<!-- {DOCS_MARKER}:start -->", f"<!-- {DOCS_MARKER}:end -->")
        replace_between_markers(docs, text, *marks)
        if summary:
            marks = (f"<!-- {README_MARKER}:start -->", f"<!-- {README_MARKER}:end -->")
            replace_between_markers(readme, summary, *marks)
    return 0


if __name__ == "__main__":
    sys.exit(main())
