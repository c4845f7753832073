"""The generalization bench's surveys (bench/generalize_survey.py): which cases each kind holds
and how a case is judged against its goal."""

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "bench"))
import generalize_survey as gs


@pytest.fixture
def gp_root(tmp_path):
    for name in gs.NAMES:
        folder = tmp_path / "gardens_point_walking" / name
        folder.mkdir(parents=True)
        for i in range(200):
            (folder / f"Image{i:03d}.jpg").touch()
    return tmp_path


def test_the_starts_survey_starts_every_pair_at_every_20th_frame(gp_root):
    cases = gs.survey_cases(gp_root, "starts")
    assert len(cases) == 6 * 8 and len({c.name for c in cases}) == 48
    case = next(c for c in cases if c.name == "day_left from frame 80 vs night_right")
    assert case.map_key == "gp_night_right" and case.goal == "≥ 70 %, localized ≤ 15"
    assert case.ref_frames[0] == 80 and case.frames[0].name == "Image080.jpg"
    assert len(case.frames) == len(case.ref_frames) == 120


def test_every_kidnap_jumps_at_least_40_frames_where_the_case_says(gp_root):
    cases = gs.survey_cases(gp_root, "kidnaps")
    assert len(cases) == 16
    for c in cases:
        jump = abs(int(c.ref_frames[c.jump_at]) - int(c.ref_frames[c.jump_at - 1]))
        assert jump >= 40, c.name
        steps = np.abs(np.diff(c.ref_frames))
        assert np.count_nonzero(steps > 2) == 1, c.name  # one jump, elsewhere 1-2 frames a step
    names = {c.name for c in cases}
    assert "day_left 199–120, then 60–0 vs day_right" in names
    assert "day_right 0–98 every 2, then 150–198 every 2 vs day_left" in names


def test_the_cameras_survey_holds_each_pair_beside_its_cameras(gp_root):
    cases = gs.survey_cases(gp_root, "cameras")
    assert len(cases) == 6 * 4
    originals = [c for c in cases if c.kind == "gp pair"]
    assert len(originals) == 6 and all(c.transform is None for c in originals)
    assert all(c.transform is not None for c in cases if c.kind == "camera")
    with pytest.raises(ValueError, match="unknown survey"):
        gs.survey_cases(gp_root, "weather")


def test_the_offmap_survey_holds_places_its_maps_do_not(tmp_path):
    for name in ("summer", "winter"):
        folder = tmp_path / "nordland_trimmed" / name
        folder.mkdir(parents=True)
        for i in range(3576):
            (folder / f"images-{i:05d}.png").touch()
    for name in gs.NAMES:
        folder = tmp_path / "gardens_point_walking" / name
        folder.mkdir(parents=True)
        for i in range(200):
            (folder / f"Image{i:03d}.jpg").touch()
    cases = gs.survey_cases(tmp_path, "offmap")
    assert len(cases) == 13 and all(c.kind == "off-map" and c.ref_frames is None for c in cases)
    for c in cases:
        name, _, part = c.map_key.partition("[")
        if part and c.name.startswith("nl_"):  # a map of a slice: the query lies outside it
            start, stop = (int(v) for v in part.rstrip("]").split(":"))
            shown = [int(f.stem.split("-")[1]) for f in c.frames]
            assert all(not start <= i < stop for i in shown), c.name
        else:  # the other dataset's map
            assert c.name[:2] != c.map_key[:2], c.name


def test_off_the_map_is_judged_by_the_worst_seed_and_a_camera_needs_its_original(gp_root):
    off = gs.survey_cases(gp_root, "cameras")[:2]  # a pair and one of its cameras
    for c, shares in zip(off, ([0.0, 0.0], [0.0, 0.02]), strict=True):
        c.kind = "off-map"
        c.ref_frames = None
        c.results["combined"] = [{"localized_share": s} for s in shares]
    assert [gs._met(c, c.results["combined"], {}) for c in off] == [True, False]
    camera = gs.survey_cases(gp_root, "cameras")[1]
    assert gs._met(camera, _runs([0.9], 0.9, 4), {}) is None  # its original left out (--only)


def _runs(after, all_, first, back=None, wrong=0):
    return [
        {
            "after": a,
            "all": all_,
            "converged_at": first,
            "localized_share": 0.9,
            "back_after": back,
            "localized_wrong_after_jump": wrong,
        }
        for a in after
    ]


def test_a_case_is_met_only_when_every_part_of_its_goal_is(gp_root):
    starts = gs.survey_cases(gp_root, "starts")[:4]  # day_left from 20..80 vs day_right (95 %)
    starts[0].results["combined"] = _runs([1.0, 0.98], 0.97, 12)  # met
    starts[1].results["combined"] = _runs([1.0, 1.0], 0.97, 16)  # localized too late
    starts[2].results["combined"] = _runs([0.99, 0.89], 0.95, 5)  # a seed 6 points below
    starts[3].results["combined"] = _runs([0.99, 0.99], 0.90, 5)  # all frames 9 points lower
    kidnaps = gs.survey_cases(gp_root, "kidnaps")[:3]
    kidnaps[0].results["combined"] = _runs([0.9], 0.9, 3, back=10, wrong=3)  # met
    kidnaps[1].results["combined"] = _runs([0.9], 0.9, 3, back=11, wrong=0)
    kidnaps[2].results["combined"] = _runs([0.9], 0.9, 3, back=None, wrong=0)  # never back
    cams = gs.survey_cases(gp_root, "cameras")[:4]  # day_left vs day_right, then its cameras
    cams[0].results["combined"] = _runs([1.0], 1.0, 4)
    cams[1].results["combined"] = _runs([0.95], 0.95, 4)  # 5 points below: met
    cams[2].results["combined"] = _runs([0.94], 0.94, 4)
    cams[3].results["combined"] = _runs([0.99], 0.99, 4)
    text = gs.survey_table(starts + kidnaps + cams, "combined", "python bench/generalize.py")
    assert "**4 of 10** cases meet their goal" in text
    verdicts = [
        line.rsplit("|", 2)[1].strip() for line in text.splitlines()[4:] if line.startswith("| ")
    ]
    starts_met = ["yes", "**no**", "**no**", "**no**"]
    kidnaps_met = ["yes", "**no**", "**no**"]
    assert verdicts == [*starts_met, *kidnaps_met, "–", "yes", "**no**", "yes"]
