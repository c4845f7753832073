"""Correspondence truth: frame,ref_frame CSV tables and VPR-Bench .npy, and their bad rows."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from vizloc.cli.main import main
from vizloc.errors import InputError
from vizloc.io.sources import open_source
from vizloc.route.truthfiles import (
    CorrespondenceTruth,
    is_correspondence_csv,
    read_correspondence_csv,
    read_vprbench_npy,
)

MAP_FRAMES = np.arange(0, 50)


class _Map:
    frames_index = MAP_FRAMES

    def s_of_frame(self, f: np.ndarray) -> np.ndarray:
        return 2.0 * np.asarray(f, dtype=float)  # frames 2 m apart


def write(tmp_path: Path, text: str, name: str = "truth.csv") -> Path:
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


def test_a_reversed_query_table_gives_the_reference_frame_and_its_error(tmp_path):
    rows = "".join(f"{i},{49 - i}\n" for i in range(50))
    p = write(tmp_path, "frame,ref_frame\n" + rows)
    assert is_correspondence_csv(p)
    table = read_correspondence_csv(p, query_frames=50, map_frames=MAP_FRAMES)
    assert table[0].tolist() == [49] and table[49].tolist() == [0]
    truth = CorrespondenceTruth(_Map(), table, tolerance=2.0)
    assert truth.at(10, 0.0) == (78.0, 39.0)
    assert truth.error(0.0, 41.5, truth.at(10, 0.0), 10) == 2.5
    assert np.isnan(truth.at(99, 0.0)[1])  # an unlisted frame has no truth


@pytest.mark.parametrize(
    ("text", "line", "words"),
    [
        ("frame,ref\n0,1\n", 1, "ref_frame"),
        ("frame,ref_frame\n0,1\n1,x\n", 3, "not an integer"),
        ("frame,ref_frame\n0,1\n1.5,2\n", 3, "not an integer"),
        ("frame,ref_frame\n0,1\n80,2\n", 3, "outside the query"),
        ("frame,ref_frame\n0,1\n1,50\n", 3, "outside the map"),
        ("frame,ref_frame\n0,1\n1,2\n0,3\n", 4, "listed twice"),
        ("frame,ref_frame\n0,1\n2\n", 3, "columns"),
    ],
)
def test_bad_rows_name_the_file_and_line(tmp_path, text, line, words):
    p = write(tmp_path, text)
    with pytest.raises(InputError, match=words) as err:
        read_correspondence_csv(p, query_frames=60, map_frames=MAP_FRAMES)
    assert err.value.line == line and err.value.path == str(p)
    assert f"{p}:{line}:" in str(err.value)


def test_vprbench_npy_lists_several_correct_frames_and_drops_those_off_the_map(tmp_path):
    rows = np.empty((50, 2), dtype=object)
    for i in range(50):
        rows[i, 0] = i
        rows[i, 1] = [i - 2, i - 1, i, i + 1, i + 2]
    p = tmp_path / "gt.npy"
    np.save(p, rows, allow_pickle=True)
    table = read_vprbench_npy(p, query_frames=50, map_frames=MAP_FRAMES)
    assert table[49].tolist() == [47, 48, 49]  # 50 and 51 are not in the map
    truth = CorrespondenceTruth(_Map(), table, tolerance=0.5)
    assert truth.error(0.0, 12.0, truth.at(10, 0.0), 10) == 0.0
    assert truth.error(0.0, 15.0, truth.at(10, 0.0), 10) == 3.0


def test_vprbench_npy_bad_rows_name_the_row(tmp_path):
    rows = np.empty((3, 2), dtype=object)
    rows[:, 0] = [0, 1, 1]
    rows[:, 1] = [[0], [1], [2]]
    p = tmp_path / "gt.npy"
    np.save(p, rows, allow_pickle=True)
    with pytest.raises(InputError, match="listed twice") as err:
        read_vprbench_npy(p, query_frames=10, map_frames=MAP_FRAMES)
    assert err.value.line == 3
    rows[:, 0] = [0, 1, 2]
    rows[2, 1] = ["a"]
    np.save(p, rows, allow_pickle=True)
    with pytest.raises(InputError, match="integers"):
        read_vprbench_npy(p)


def test_the_gardens_point_vprbench_file_reads(data_root):
    p = data_root / "gardens_point_walking" / "ground_truth_new.npy"
    table = read_vprbench_npy(p, query_frames=200, map_frames=np.arange(200))
    assert len(table) == 200 and table[100].tolist() == [98, 99, 100, 101, 102]


def test_localize_with_a_bad_table_fails_naming_the_line_and_writes_nothing(
    route_map, route_folders, tmp_path, capsys
):
    _, query = route_folders
    bad = write(tmp_path, "frame,ref_frame\n0,0\n1,zz\n")
    out = tmp_path / "run"
    args = ["localize", "--map", str(route_map.path), str(query), "--truth", str(bad)]
    assert main([*args, "-o", str(out)]) == 2
    assert f"{bad}:3:" in capsys.readouterr().err
    assert not out.exists() and not any(p.name.endswith(".partial") for p in tmp_path.iterdir())


def test_localize_scores_a_reversed_query_against_a_table(route_map, route_folders, tmp_path):
    _, query = route_folders
    with open_source(query, fps=1.0) as src:
        frames = [f.image for f in src.frames()]
    n = len(frames)
    reversed_dir = tmp_path / "rev"
    reversed_dir.mkdir()
    for i, img in enumerate(reversed(frames)):
        cv2.imwrite(str(reversed_dir / f"f{i:04d}.png"), img)
    table = write(tmp_path, "frame,ref_frame\n" + "".join(f"{i},{n - 1 - i}\n" for i in range(n)))
    out = tmp_path / "run"
    args = ["localize", "--map", str(route_map.path), str(reversed_dir), "--truth", str(table)]
    assert main([*args, "-o", str(out)]) == 0
    m = json.loads((out / "metrics.json").read_text())
    print(
        "reversed query within tolerance after convergence:",
        m["fraction_within_tolerance_after_convergence"],
    )
    assert m["fraction_within_tolerance_after_convergence"] >= 0.85
    header = (out / "trajectory.csv").read_text().splitlines()[0]
    assert "localization" in header and "outside_map" in header
