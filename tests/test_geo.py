"""Geo-reference tracks, WGS84 ↔ ENU and the route polyline."""

from __future__ import annotations

import math
from dataclasses import replace
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vizloc.errors import ConfigError, InputError
from vizloc.io.geo import (
    WGS84_A_M,
    WGS84_B_M,
    WGS84_E2,
    Route,
    arc_length,
    enu_to_wgs84,
    lat_lon_at,
    spaced_track,
    track_positions_at,
    wgs84_to_ecef,
    wgs84_to_enu,
)
from vizloc.io.trackio import read_track, write_track_csv, write_track_gpx


def arr(a: np.ndarray | None) -> np.ndarray:
    """The array of an optional Track field (fails the test when it is None)."""
    assert a is not None
    return a


# --------------------------------------------------------------------------- ENU
def test_ecef_of_known_points_matches_the_ellipsoid_axes() -> None:
    x, y, z = wgs84_to_ecef(np.array([0.0, 0.0, 90.0, -90.0]), np.array([0.0, 90.0, 0.0, 0.0]))
    np.testing.assert_allclose(x, [WGS84_A_M, 0.0, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(y, [0.0, WGS84_A_M, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(z, [0.0, 0.0, WGS84_B_M, -WGS84_B_M], atol=1e-6)
    assert WGS84_B_M == pytest.approx(6356752.314245, abs=1e-5)


def test_ecef_at_45_degrees_matches_the_hand_computed_value() -> None:
    # N = a / sqrt(1 - e²/2); X = Y = N/2 ; Z = N (1 - e²) / sqrt(2)   (h = 0)
    n = WGS84_A_M / math.sqrt(1 - WGS84_E2 / 2)
    x, y, z = wgs84_to_ecef(45.0, 45.0, 0.0)
    assert float(x) == pytest.approx(n / 2, abs=1e-6)
    assert float(y) == pytest.approx(n / 2, abs=1e-6)
    assert float(z) == pytest.approx(n * (1 - WGS84_E2) / math.sqrt(2), abs=1e-6)
    assert float(x) == pytest.approx(3194419.145, abs=1e-3)


def test_one_degree_of_latitude_is_110_57_km_at_the_equator_and_111_69_km_at_the_pole() -> None:
    # a small step scaled up: the ENU north of 1e-4 degrees, times 1e4
    e, n, _ = wgs84_to_enu(1e-4, 0.0, 0.0, 0.0, 0.0)
    assert float(n) * 1e4 == pytest.approx(110574.3, abs=1.0)
    assert abs(float(e)) < 1e-9
    _, n_pole, _ = wgs84_to_enu(90.0 - 1e-4, 0.0, 0.0, 90.0 - 2e-4, 0.0)
    assert float(n_pole) * 1e4 == pytest.approx(111694.0, abs=1.0)
    e_lon, _, _ = wgs84_to_enu(0.0, 1e-4, 0.0, 0.0, 0.0)
    assert float(e_lon) * 1e4 == pytest.approx(111319.49, abs=0.05)  # a·π/180


def test_enu_up_is_the_altitude_above_the_origin() -> None:
    e, n, u = wgs84_to_enu(47.0, 8.0, 123.5, 47.0, 8.0, 0.0)
    assert (float(e), float(n), float(u)) == pytest.approx((0.0, 0.0, 123.5), abs=1e-6)


@pytest.mark.parametrize("origin", [(0.0, 0.0), (47.37, 8.54), (-33.9, 151.2), (89.9, -120.0)])
def test_enu_round_trip_is_below_a_millimetre(origin: tuple[float, float]) -> None:
    rng = np.random.default_rng(1)
    e = rng.uniform(-5000, 5000, 200)
    n = rng.uniform(-5000, 5000, 200)
    u = rng.uniform(-50, 300, 200)
    lat, lon, alt = enu_to_wgs84(e, n, u, *origin, 12.0)
    e2, n2, u2 = wgs84_to_enu(lat, lon, alt, *origin, 12.0)
    err = np.sqrt((e2 - e) ** 2 + (n2 - n) ** 2 + (u2 - u) ** 2)
    assert err.max() < 1e-3


@settings(max_examples=300, deadline=None)
@given(
    lat0=st.floats(-89.99, 89.99),
    lon0=st.floats(-180.0, 180.0),
    e=st.floats(-20000.0, 20000.0),
    n=st.floats(-20000.0, 20000.0),
    u=st.floats(-500.0, 3000.0),
)
def test_enu_round_trip_holds_anywhere_on_earth(
    lat0: float, lon0: float, e: float, n: float, u: float
) -> None:
    lat, lon, alt = enu_to_wgs84(e, n, u, lat0, lon0)
    assert abs(float(lat)) <= 90.0 and abs(float(lon)) <= 180.0
    e2, n2, u2 = wgs84_to_enu(lat, lon, alt, lat0, lon0)
    assert math.dist((float(e2), float(n2), float(u2)), (e, n, u)) < 1e-3


def test_enu_distance_matches_great_circle_for_short_baselines() -> None:
    # Zürich main station → 1 km east-ish; haversine on the mean radius agrees to 0.3 %
    lat0, lon0, lat1, lon1 = 47.3779, 8.5403, 47.3779, 8.5535
    e, n, _ = wgs84_to_enu(lat1, lon1, 0.0, lat0, lon0)
    r = 6371008.8
    hav = (
        2
        * r
        * math.asin(
            math.sqrt(
                math.cos(math.radians(lat0)) ** 2 * math.sin(math.radians(lon1 - lon0) / 2) ** 2
            )
        )
    )
    assert math.hypot(float(e), float(n)) == pytest.approx(hav, rel=3e-3)
    assert float(e) > 990


# --------------------------------------------------------------------------- CSV tracks
def write(tmp_path: Path, name: str, text: str) -> Path:
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


def test_csv_lat_lon_track_is_converted_to_enu_about_the_first_point(tmp_path: Path) -> None:
    p = write(
        tmp_path,
        "t.csv",
        "t_s,lat,lon,yaw_rad\n0,47.0,8.0,0.5\n1,47.001,8.0,0.6\n2.5,47.001,8.001,0.7\n",
    )
    tr = read_track(p)
    assert tr.origin_lat_lon_deg == (47.0, 8.0)
    np.testing.assert_allclose(arr(tr.t_s), [0.0, 1.0, 2.5])
    assert tr.frame is None
    np.testing.assert_allclose(tr.xy_m[0], [0.0, 0.0], atol=1e-9)
    assert tr.xy_m[1, 1] == pytest.approx(111.2, abs=0.2)  # 0.001° north
    assert tr.xy_m[2, 0] == pytest.approx(76.0, abs=0.3)  # 0.001° east at 47° N
    np.testing.assert_allclose(arr(tr.yaw_rad), [0.5, 0.6, 0.7])
    assert not tr.xy_m.flags.writeable


def test_csv_metre_track_with_frames_keeps_its_coordinates(tmp_path: Path) -> None:
    p = write(
        tmp_path,
        "m.csv",
        "# comment\nframe,x_m,y_m,extra\n0,1.5,2.0,a\n\n10,3.5,2.0,b\n20,5.5,4.0,c\n",
    )
    tr = read_track(p)
    assert tr.lat_lon_deg is None and tr.origin_lat_lon_deg is None
    np.testing.assert_array_equal(arr(tr.frame), [0, 10, 20])
    np.testing.assert_allclose(tr.xy_m, [[1.5, 2.0], [3.5, 2.0], [5.5, 4.0]])


@pytest.mark.parametrize(
    ("text", "line", "reason"),
    [
        ("t_s,lat,lon\n0,47,8\n1,abc,8\n", 3, "'abc' is not a number"),
        ("t_s,lat,lon\n0,47,8\n1,47.1\n", 3, "expected 3 columns, found 2"),
        ("t_s,lat,lon\n0,47,8\n1,nan,8\n", 3, "not finite"),
        ("t_s,lat,lon\n0,47,8\n1,95,8\n", 3, "latitude 95.0 out of range"),
        ("t_s,lat,lon\n0,47,8\n1,47,-181\n", 3, "longitude -181.0 out of range"),
        ("t_s,lat,lon\n0,47,8\n2,47,8.1\n2,47,8.2\n", 4, "t_s must increase strictly: 2 follows 2"),
        ("frame,x_m,y_m\n0,0,0\n5,1,0\n3,2,0\n", 4, "frame must increase strictly: 3 follows 5"),
        ("frame,x_m,y_m\n0,0,0\n1.5,1,0\n", 3, "1.5 is not an integer"),
        ("lat,lon\n47,8\n47.1,8\n", 1, "needs a 't_s' or a 'frame' column"),
        ("t_s,lat\n0,47\n1,47.1\n", 1, "lacks the 'lon' column"),
        ("t_s,lat,lon,x_m,y_m\n0,47,8,0,0\n1,47,8,1,1\n", 1, "both lat/lon and x_m/y_m"),
    ],
)
def test_malformed_csv_names_the_file_line_and_reason(
    tmp_path: Path, text: str, line: int, reason: str
) -> None:
    p = write(tmp_path, "bad_track.csv", text)
    with pytest.raises(InputError) as err:
        read_track(p)
    assert err.value.line == line
    assert reason in str(err.value)
    assert str(err.value).startswith(f"{p}:{line}: ")


def test_a_track_of_one_point_is_rejected(tmp_path: Path) -> None:
    p = write(tmp_path, "one.csv", "t_s,x_m,y_m\n0,0,0\n")
    with pytest.raises(InputError, match="at least 2 points, found 1") as err:
        read_track(p)
    assert "one.csv" in str(err.value)


def test_missing_file_and_unknown_extension_are_named(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="does not exist"):
        read_track(tmp_path / "nope.csv")
    with pytest.raises(InputError, match=r"unknown track format '\.kml'"):
        read_track(write(tmp_path, "t.kml", "x"))


def test_written_csv_track_reads_back_identically(tmp_path: Path) -> None:
    lat = np.array([47.0, 47.0001, 47.0003])
    lon = np.array([8.0, 8.0002, 8.0001])
    write_track_csv(tmp_path / "w.csv", {"t_s": np.array([0.0, 0.5, 1.0]), "lat": lat, "lon": lon})
    tr = read_track(tmp_path / "w.csv")
    np.testing.assert_allclose(arr(tr.lat_lon_deg), np.stack([lat, lon], 1), atol=1e-9)
    assert not list(tmp_path.glob(".*partial"))


# --------------------------------------------------------------------------- GPX
GPX = """<?xml version="1.0" encoding="UTF-8"?>
<gpx version="1.1" creator="test" xmlns="http://www.topografix.com/GPX/1/1">
  <trk><name>x</name><trkseg>
    <trkpt lat="47.0" lon="8.0"><ele>400</ele><time>2024-05-01T10:00:00Z</time></trkpt>
    <trkpt lat="47.001" lon="8.0"><ele>401</ele><time>2024-05-01T10:00:01.5Z</time></trkpt>
  </trkseg><trkseg>
    <trkpt lat="47.001" lon="8.001"><ele>402</ele><time>2024-05-01T12:00:04+02:00</time></trkpt>
  </trkseg></trk>
</gpx>
"""


def test_gpx_track_times_are_relative_to_the_first_point_across_zones(tmp_path: Path) -> None:
    tr = read_track(write(tmp_path, "t.gpx", GPX))
    np.testing.assert_allclose(arr(tr.t_s), [0.0, 1.5, 4.0])
    np.testing.assert_allclose(arr(tr.alt_m), [400, 401, 402])
    assert tr.xy_m[1, 1] == pytest.approx(111.2, abs=0.2)
    assert tr.origin_lat_lon_deg == (47.0, 8.0)


@pytest.mark.parametrize(
    ("bad", "line", "reason"),
    [
        ('<trkpt lat="47.001" lon="8.0">', 5, None),
        ('<trkpt lat="97" lon="8.0">', 5, "latitude 97.0 out of range"),
        ('<trkpt lat="47.001">', 5, "lacks the 'lon' attribute"),
        ('<trkpt lat="x" lon="8.0">', 5, "'x' is not a number"),
    ],
)
def test_malformed_gpx_points_name_the_line(
    tmp_path: Path, bad: str, line: int, reason: str | None
) -> None:
    text = GPX.replace('<trkpt lat="47.001" lon="8.0">', bad)
    if reason is None:  # time going backwards
        text = GPX.replace("10:00:01.5Z", "09:59:59Z")
        reason = "time must increase strictly"
    with pytest.raises(InputError) as err:
        read_track(write(tmp_path, "bad.gpx", text))
    assert err.value.line == line
    assert reason in str(err.value)
    assert "bad.gpx" in str(err.value)


def test_gpx_without_time_broken_xml_and_doctype_are_rejected(tmp_path: Path) -> None:
    no_time = GPX.replace("<time>2024-05-01T10:00:01.5Z</time>", "")
    with pytest.raises(InputError, match="has no <time>") as err:
        read_track(write(tmp_path, "a.gpx", no_time))
    assert err.value.line == 5
    with pytest.raises(InputError, match="malformed XML") as err:
        read_track(write(tmp_path, "b.gpx", GPX.replace("</trkseg></trk>", "</trk>")))
    assert err.value.line == 8
    bomb = '<?xml version="1.0"?>\n<!DOCTYPE gpx [<!ENTITY a "aaaa">]>\n<gpx></gpx>\n'
    with pytest.raises(InputError, match="DOCTYPE declarations are not allowed"):
        read_track(write(tmp_path, "c.gpx", bomb))


def test_written_gpx_reads_back_with_its_times(tmp_path: Path) -> None:
    ll = np.array([[47.0, 8.0], [47.0005, 8.0005], [47.001, 8.001]])
    t = np.array([0.0, 0.25, 10.0])
    write_track_gpx(tmp_path / "w.gpx", ll, t, datetime(2026, 1, 1, tzinfo=UTC))
    tr = read_track(tmp_path / "w.gpx")
    np.testing.assert_allclose(arr(tr.t_s), t, atol=1e-6)
    np.testing.assert_allclose(arr(tr.lat_lon_deg), ll, atol=1e-9)


# --------------------------------------------------------------------------- interpolation
def test_positions_interpolate_by_frame_when_the_track_has_frames() -> None:
    tr = spaced_track(5, 2.0)  # frames 0..4 at x = 0, 2, .., 8
    xy = track_positions_at(tr, np.array([0, 1, 3]), np.array([99.0, 99.0, 99.0]))
    np.testing.assert_allclose(xy, [[0, 0], [2, 0], [6, 0]])
    xy_frac = track_positions_at(tr, np.array([2.5]), np.array([0.0]))
    np.testing.assert_allclose(xy_frac, [[5.0, 0.0]])


def test_positions_interpolate_by_time_and_outside_the_span_is_an_error_unless_clamped(
    tmp_path: Path,
) -> None:
    tr = read_track(write(tmp_path, "t.csv", "t_s,x_m,y_m\n1,0,0\n3,10,20\n"))
    xy = track_positions_at(tr, np.array([0, 1]), np.array([1.5, 2.0]))
    np.testing.assert_allclose(xy, [[2.5, 5.0], [5.0, 10.0]])
    with pytest.raises(
        InputError, match=r"frame 7 \(t=3.5 s\) is outside the track's span \[1, 3\] s"
    ) as err:
        track_positions_at(tr, np.array([0, 7]), np.array([2.0, 3.5]))
    assert "t.csv" in str(err.value)
    clamped = track_positions_at(tr, np.array([0, 7]), np.array([0.0, 3.5]), clamp=True)
    np.testing.assert_allclose(clamped, [[0, 0], [10, 20]])


def test_lat_lon_at_interpolates_across_the_antimeridian(tmp_path: Path) -> None:
    tr = read_track(write(tmp_path, "t.csv", "t_s,lat,lon\n0,10,179.9\n2,10,-179.9\n"))
    ll = lat_lon_at(tr, np.array([0, 1]), np.array([0.5, 1.5]))
    np.testing.assert_allclose(ll, [[10, 179.95], [10, -179.95]], atol=1e-9)
    with pytest.raises(InputError, match="no lat/lon"):
        lat_lon_at(spaced_track(3, 1.0), np.array([0]), np.array([0.0]))


def test_spaced_track_and_arc_length() -> None:
    tr = spaced_track(4, 2.5)
    np.testing.assert_allclose(tr.xy_m[:, 0], [0.0, 2.5, 5.0, 7.5])
    np.testing.assert_allclose(
        arc_length(np.array([[0, 0], [3, 4], [3, 4], [6, 8]])), [0, 5, 5, 10]
    )
    with pytest.raises(ConfigError, match="spacing_m"):
        spaced_track(4, 0.0)


# --------------------------------------------------------------------------- Route
def test_route_point_heading_and_clamping() -> None:
    r = Route(np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]]))
    assert r.length_m == 20.0
    np.testing.assert_allclose(
        r.point_at(np.array([-5.0, 5.0, 15.0, 99.0])), [[0, 0], [5, 0], [10, 5], [10, 10]]
    )
    np.testing.assert_allclose(
        r.heading_at(np.array([0.0, 5.0, 10.5, 30.0])), [0, 0, math.pi / 2, math.pi / 2]
    )
    with pytest.raises(AttributeError):
        setattr(r, "s_m", np.zeros(3))  # noqa: B010
    assert not r.xy_m.flags.writeable


def test_route_projection_round_trips_points_on_and_beside_the_route() -> None:
    rng = np.random.default_rng(4)
    th = np.cumsum(rng.normal(0, 0.15, 300))
    xy = np.cumsum(np.stack([np.cos(th), np.sin(th)], 1) * 2.0, axis=0)
    r = Route(xy)
    s = rng.uniform(0, r.length_m, 2000)
    np.testing.assert_allclose(r.project(r.point_at(s)), s, atol=1e-6)
    # 0.3 m to the side (less than the curve radius): same arc length back
    side = r.point_at(s) + 0.3 * np.stack([-np.sin(r.heading_at(s)), np.cos(r.heading_at(s))], 1)
    inner = (s > 5) & (s < r.length_m - 5)
    assert np.median(np.abs(r.project(side)[inner] - s[inner])) < 0.05
    np.testing.assert_allclose(r.project(r.point_at(s), chunk=1000), s, atol=1e-6)


def test_route_with_repeated_points_and_bad_input() -> None:
    r = Route(np.array([[0.0, 0.0], [0.0, 0.0], [0.0, 5.0], [0.0, 5.0]]))
    np.testing.assert_allclose(r.heading_at(np.array([0.0, 5.0])), [math.pi / 2, math.pi / 2])
    assert r.project(np.array([[1.0, 2.0]]))[0] == pytest.approx(2.0)
    with pytest.raises(ConfigError, match="zero length"):
        Route(np.zeros((3, 2)))
    with pytest.raises(ConfigError, match="K >= 2"):
        Route(np.zeros((1, 2)))


def test_csv_with_carriage_return_line_endings_keeps_line_numbers(tmp_path: Path) -> None:
    (tmp_path / "cr.csv").write_bytes(b"t_s,x_m,y_m\r0,0,0\r1,1,0\r")
    np.testing.assert_allclose(read_track(tmp_path / "cr.csv").xy_m, [[0, 0], [1, 0]])
    (tmp_path / "bad.csv").write_bytes(b"t_s,x_m,y_m\r0,0,0\r1,abc,0\r")
    with pytest.raises(InputError) as err:
        read_track(tmp_path / "bad.csv")
    assert err.value.line == 3


def test_frame_times_with_rounding_error_at_the_track_ends_are_inside() -> None:
    """299 / 10 fps is 29.900000000000002 s: still the last point of a track ending at 29.9 s."""
    track = spaced_track(2, 1.0)
    timed = replace(track, t_s=np.array([0.0, 29.9]), frame=None)
    xy = track_positions_at(timed, np.array([0, 299]), np.array([0.0, 299 / 10]))
    np.testing.assert_allclose(xy[1], [1.0, 0.0])
