"""The generated demo drive: files, determinism, and two different yet corresponding traversals."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from vizloc.cli import synth as cli_synth
from vizloc.errors import ConfigError, InputError
from vizloc.io.geo import Route, Track, wgs84_to_enu
from vizloc.io.sources import open_source, probe
from vizloc.io.trackio import read_track
from vizloc.synth.drive import SynthConfig, generate_drive, plan_drives

TINY = SynthConfig(seed=7, duration_s=8.0, fps=5.0, width_px=96, height_px=72)
FILES = [
    "manifest.json",
    "map.mp4",
    "map_track.csv",
    "map_track.gpx",
    "query.mp4",
    "query_track.csv",
]


@pytest.fixture(scope="module")
def drive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("drive") / "a"
    generate_drive(out, TINY)
    return out


def manifest(folder: Path) -> dict[str, Any]:
    return json.loads((folder / "manifest.json").read_text())


def enu_xy(track: Track, origin: list[float]) -> np.ndarray:
    """``(K, 2)`` east/north of a lat/lon track about the drive's origin."""
    assert track.lat_lon_deg is not None
    e, n, _ = wgs84_to_enu(track.lat_lon_deg[:, 0], track.lat_lon_deg[:, 1], 0.0, *origin)
    return np.stack([e, n], axis=1)


def test_every_output_is_written_and_no_temporary_file_is_left(drive: Path) -> None:
    assert sorted(p.name for p in drive.iterdir()) == sorted(FILES)


def test_manifest_describes_the_videos_and_tracks(drive: Path) -> None:
    m = manifest(drive)
    assert (m["seed"], m["fps"], m["width_px"], m["height_px"]) == (7, 5.0, 96, 72)
    assert m["map"]["frames"] == 40
    assert m["route_length_m"] == pytest.approx(8.0 * 7.0, rel=0.08)
    assert m["query"]["lateral_offset_m"] == 1.5
    assert m["query"]["light"]["gamma"] == TINY.light.gamma
    for part in ("map", "query"):
        meta = probe(drive / m[part]["video"])
        assert (meta.codec, meta.frames, meta.width, meta.height) == (
            "h264",
            m[part]["frames"],
            96,
            72,
        )
        assert meta.fps == 5.0
    csv_track = read_track(drive / "map_track.csv")
    assert len(csv_track) == m["map"]["frames"]
    assert len(read_track(drive / "query_track.csv")) == m["query"]["frames"]


def test_map_track_csv_and_gpx_agree(drive: Path) -> None:
    csv_track, gpx_track = read_track(drive / "map_track.csv"), read_track(drive / "map_track.gpx")
    assert csv_track.t_s is not None and gpx_track.t_s is not None and csv_track.yaw_rad is not None
    np.testing.assert_allclose(gpx_track.t_s, csv_track.t_s, atol=1e-3)
    np.testing.assert_allclose(gpx_track.xy_m, csv_track.xy_m, atol=1e-3)
    np.testing.assert_allclose(csv_track.t_s, np.arange(40) / 5.0, atol=1e-6)


def test_same_seed_gives_identical_tracks_and_frames_and_another_seed_differs(
    drive: Path, tmp_path: Path
) -> None:
    generate_drive(tmp_path / "b", TINY)
    for name in ("map_track.csv", "map_track.gpx", "query_track.csv"):
        assert (tmp_path / "b" / name).read_bytes() == (drive / name).read_bytes(), name
    with open_source(drive / "query.mp4") as a, open_source(tmp_path / "b" / "query.mp4") as b:
        np.testing.assert_array_equal(a.read(17).image, b.read(17).image)
    other = plan_drives(SynthConfig(seed=8, duration_s=8.0, fps=5.0), np.random.default_rng(8))
    same = plan_drives(TINY, np.random.default_rng(7))
    assert not np.allclose(other[4][: len(same[4])][:10], same[4][:10])


def test_query_ground_truth_covers_the_map_route_at_the_lateral_offset(drive: Path) -> None:
    origin = manifest(drive)["origin_lat_lon_deg"]
    map_xy = enu_xy(read_track(drive / "map_track.csv"), origin)
    q_xy = enu_xy(read_track(drive / "query_track.csv"), origin)
    route = Route(map_xy)
    s_q = route.project(q_xy)
    assert s_q[0] == pytest.approx(0.0, abs=0.3)
    assert s_q[-1] == pytest.approx(route.length_m, abs=0.3)
    assert (np.diff(s_q) > -0.05).all()  # the query moves forward along the route
    lateral = np.linalg.norm(q_xy - route.point_at(s_q), axis=1)
    assert np.median(lateral) == pytest.approx(1.5, abs=0.35)
    assert lateral.max() < 2.2


def test_query_speed_varies_unlike_the_map_speed(drive: Path) -> None:
    origin = manifest(drive)["origin_lat_lon_deg"]
    map_v = (
        np.linalg.norm(np.diff(enu_xy(read_track(drive / "map_track.csv"), origin), axis=0), axis=1)
        * 5.0
    )
    q_v = (
        np.linalg.norm(
            np.diff(enu_xy(read_track(drive / "query_track.csv"), origin), axis=0), axis=1
        )
        * 5.0
    )
    assert map_v.std() / map_v.mean() < 0.08
    assert q_v[:-1].std() / q_v[:-1].mean() > 0.15  # the last step stops at the route's end
    assert manifest(drive)["query"]["frames"] != manifest(drive)["map"]["frames"]


def _grey(img: np.ndarray) -> np.ndarray:
    g = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY).astype(np.float64)
    return ((g - g.mean()) / (g.std() + 1e-9)).ravel()


def test_query_frames_are_darker_and_warmer_yet_show_the_same_places(drive: Path) -> None:
    origin = manifest(drive)["origin_lat_lon_deg"]
    map_track = read_track(drive / "map_track.csv")
    route = Route(enu_xy(map_track, origin))
    s_q = route.project(enu_xy(read_track(drive / "query_track.csv"), origin))
    with open_source(drive / "map.mp4") as ms, open_source(drive / "query.mp4") as qs:
        maps = [f.image for f in ms.frames()]
        queries = [f.image for f in qs.frames()]
    m_all, q_all = np.stack(maps).astype(float), np.stack(queries).astype(float)
    assert q_all.mean() < 0.8 * m_all.mean()  # darker
    assert (
        q_all[..., 2].mean() / q_all[..., 0].mean()
        > 1.2 * m_all[..., 2].mean() / m_all[..., 0].mean()
    )
    same, far = [], []
    for k in range(0, len(queries), 3):
        i_same = int(np.argmin(np.abs(route.s_m - s_q[k])))
        i_far = int(np.argmin(np.abs(route.s_m - ((s_q[k] + 25.0) % route.length_m))))
        g = _grey(queries[k])
        same.append(g @ _grey(maps[i_same]) / g.size)
        far.append(g @ _grey(maps[i_far]) / g.size)
    # measured for this seed: 0.57 vs 0.42, and 73 % of the query frames
    assert np.mean(same) > np.mean(far) + 0.08
    assert np.mean(np.array(same) > np.array(far)) >= 0.6


def test_an_output_path_that_is_a_file_is_refused(tmp_path: Path) -> None:
    (tmp_path / "f").write_text("x")
    with pytest.raises(InputError, match="exists and is not a folder") as err:
        generate_drive(tmp_path / "f", TINY)
    assert err.value.path.endswith("f")


def test_bad_config_names_the_parameter() -> None:
    with pytest.raises(ConfigError, match="fps"):
        SynthConfig(fps=0)
    with pytest.raises(ConfigError, match="width_px"):
        SynthConfig(width_px=641)
    with pytest.raises(ConfigError, match="lateral_offset_m"):
        SynthConfig(lateral_offset_m=12.0)


def _cli(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="vizloc")
    cli_synth.add_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(argv)
    return int(args.func(args))


def test_cli_synth_writes_a_drive_and_reports_bad_sizes(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code = _cli(
        ["synth", "-o", str(tmp_path / "d"), "--seed", "2", "--duration-s", "2", "--size", "64x48"]
    )
    assert code == 0
    assert sorted(p.name for p in (tmp_path / "d").iterdir()) == sorted([*FILES, "slam"])
    assert (tmp_path / "d" / "slam" / "lidar.csv").is_file()
    assert (tmp_path / "d" / "slam" / "truth.csv").is_file()
    m = manifest(tmp_path / "d")
    assert (m["seed"], m["width_px"], m["height_px"], m["map"]["frames"]) == (2, 64, 48, 24)
    assert "wrote" in capsys.readouterr().out
    assert _cli(["synth", "-o", str(tmp_path / "e"), "--size", "64by48"]) == 2
    assert "--size: '64by48' is not WIDTHxHEIGHT" in capsys.readouterr().err
    assert _cli(["synth", "-o", str(tmp_path / "e"), "--size", "65x48"]) == 2
    assert "width_px" in capsys.readouterr().err
    assert not (tmp_path / "e").exists()
