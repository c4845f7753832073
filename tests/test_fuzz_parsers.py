"""Fuzzing the file parsers with hypothesis: any bytes give a parsed result or an InputError.

Never another exception, never a hang (each example has a deadline). Parsers: CSV and GPX
tracks (vizloc.io.trackio), CARMEN logs, the Intel npz and its truth CSV (vizloc.slam.logs), the seed's sensor
folder (vizloc.slam.sensor_csv) and its vehicle.toml (vizloc.slam.vehicle). Inputs are either
raw bytes or text assembled from the formats' own tokens (so that examples get past the header
and reach the row parsers); a valid file is the base that the folder fuzzing mutates.
``VIZLOC_FUZZ_EXAMPLES=2000`` runs a longer campaign (default 200 examples per parser).
"""

from __future__ import annotations

import gzip
import io
import os
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from vizloc.errors import InputError
from vizloc.io.trackio import read_track
from vizloc.slam.logs import intel_raw_info, read_carmen, read_intel_raw, read_truth_matches
from vizloc.slam.sensor_csv import read_sensor_log
from vizloc.slam.vehicle import VehicleParams, read_vehicle_toml, vehicle_toml_text

FUZZ = settings(
    max_examples=int(os.environ.get("VIZLOC_FUZZ_EXAMPLES", "200")),
    deadline=2000,  # ms per example: a parser that loops or blows up fails here
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)

NUMBERS = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(-(10**20), 10**20).map(str),
    st.sampled_from(["nan", "-inf", "1e309", "0x10", "1_0", "", " ", "١٢", "0.5e", "--1", "NaN"]),
)
TOKENS = st.one_of(NUMBERS, st.text(max_size=8), st.sampled_from([",", '"', "\r", "\n", "#"]))


def lines_of(
    first: st.SearchStrategy[str], sep: str, max_lines: int = 12
) -> st.SearchStrategy[str]:
    row = st.lists(TOKENS, max_size=12).map(sep.join)
    return st.tuples(first, st.lists(row, max_size=max_lines)).map(
        lambda fr: "\n".join([fr[0], *fr[1]])
    )


def encodings(text: st.SearchStrategy[str]) -> st.SearchStrategy[bytes]:
    return st.one_of(
        st.binary(max_size=600),
        text.map(lambda s: s.encode("utf-8", "surrogatepass")),
        text.map(lambda s: s.encode("utf-16")),
    )


def outcome(parse: Callable[[Path], Any], path: Path, data: bytes, in_folder: bool = False) -> Any:
    """Parse ``data`` written to ``path``: a result, or None after an InputError naming it
    (or, ``in_folder``, naming a file of its folder: a vehicle.toml may fail lidar.csv)."""
    path.write_bytes(data)
    try:
        return parse(path)
    except InputError as exc:
        named = Path(exc.path)
        assert (named.parent if in_folder else named) == (path.parent if in_folder else path), exc
        assert exc.reason
        return None


# --------------------------------------------------------------------------- tracks
CSV_HEADERS = st.lists(
    st.sampled_from(["t_s", "frame", "lat", "lon", "alt_m", "x_m", "y_m", "yaw_rad", "junk"]),
    min_size=1,
    max_size=6,
).map(",".join)


@FUZZ
@given(data=encodings(lines_of(CSV_HEADERS, ",")))
def test_any_csv_track_parses_or_is_an_input_error(tmp_path: Path, data: bytes) -> None:
    track = outcome(read_track, tmp_path / "t.csv", data)
    if track is not None:
        assert track.xy_m.shape[0] >= 2 and np.all(np.isfinite(track.xy_m))


def _gpx_point() -> st.SearchStrategy[str]:
    time = st.one_of(st.datetimes().map(lambda d: d.isoformat()), st.text(max_size=12), st.just(""))
    return st.builds(
        lambda lat, lon, t, ele: f'<trkpt lat="{lat}" lon="{lon}"><time>{t}</time>{ele}</trkpt>',
        NUMBERS,
        NUMBERS,
        time,
        st.one_of(st.just(""), NUMBERS.map(lambda e: f"<ele>{e}</ele>")),
    )


GPX = st.builds(
    lambda head, pts, tail: head + "<gpx><trk><trkseg>" + "".join(pts) + tail,
    st.sampled_from(["", '<?xml version="1.0"?>', "<!DOCTYPE gpx>", '<?xml version="9"?>']),
    st.lists(st.one_of(_gpx_point(), st.text(max_size=10)), max_size=8),
    st.sampled_from(["</trkseg></trk></gpx>", "</trkseg>", "", "</gpx>"]),
)


@FUZZ
@given(data=encodings(GPX))
def test_any_gpx_track_parses_or_is_an_input_error(tmp_path: Path, data: bytes) -> None:
    track = outcome(read_track, tmp_path / "t.gpx", data)
    if track is not None:
        assert track.t_s is not None and np.all(np.diff(track.t_s) > 0)
        assert np.all(np.isfinite(track.xy_m))


# --------------------------------------------------------------------------- CARMEN
CARMEN_FIRST = st.sampled_from(["FLASER", "ROBOTLASER1", "ODOM", "PARAM", "#", ""])
CARMEN_LINE = st.tuples(CARMEN_FIRST, st.lists(NUMBERS, max_size=16)).map(
    lambda kv: " ".join([kv[0], *kv[1]])
)
CARMEN = st.lists(CARMEN_LINE, max_size=10).map("\n".join)


def _carmen(path: Path) -> list[Any]:
    return list(read_carmen(path))


@FUZZ
@given(data=encodings(CARMEN), zipped=st.booleans())
def test_any_carmen_log_parses_or_is_an_input_error(
    tmp_path: Path, data: bytes, zipped: bool
) -> None:
    if zipped:
        data = gzip.compress(data)[: len(data) + 10]  # sometimes a truncated gzip
    scans = outcome(_carmen, tmp_path / "x.log", data)
    for s in scans or []:
        assert s.ranges_m.shape == s.angles_rad.shape == s.valid.shape
        assert np.all(np.isfinite(s.odom_increment))


# --------------------------------------------------------------------------- Intel npz
DTYPES = st.sampled_from(["f4", "f8", "u1", "i8", "?", "U3", "c8"])


def _array(draw: st.DrawFn, shape: tuple[int, ...]) -> np.ndarray:
    dtype = draw(DTYPES)
    if draw(st.booleans()):  # sometimes another shape
        shape = tuple(draw(st.lists(st.integers(0, 5), max_size=3)))
    size = int(np.prod(shape))
    if dtype == "U3":
        return np.array(
            draw(st.lists(st.text(max_size=3), min_size=size, max_size=size)), "U3"
        ).reshape(shape)
    values = draw(
        st.lists(
            st.floats(allow_nan=True, allow_infinity=True, width=32), min_size=size, max_size=size
        )
    )
    with np.errstate(invalid="ignore", over="ignore"):
        return np.array(values, dtype="f8").astype(dtype).reshape(shape)


@st.composite
def intel_npz(draw: st.DrawFn) -> bytes:
    if draw(st.integers(0, 5)) == 0:
        return draw(st.binary(max_size=300))
    t, b = draw(st.integers(0, 4)), draw(st.integers(0, 4))
    shapes = {
        "ranges": (t, b),
        "valid": (t, b),
        "odom_increment": (t, 3),
        "beam_angles": (b,),
        "max_range": (),
    }
    keys = draw(st.lists(st.sampled_from(sorted(shapes)), unique=True, min_size=3))
    buf = io.BytesIO()
    np.savez(buf, **{k: _array(draw, shapes[k]) for k in keys})
    data = buf.getvalue()
    if draw(st.booleans()):
        cut = draw(st.integers(0, len(data)))
        data = data[:cut]
    return data


def _intel(path: Path) -> list[Any]:
    intel_raw_info(path)
    return list(read_intel_raw(path, truth_csv=path.with_suffix(".none")))


@FUZZ
@given(data=intel_npz())
def test_any_intel_npz_parses_or_is_an_input_error(tmp_path: Path, data: bytes) -> None:
    scans = outcome(_intel, tmp_path / "intel.npz", data)
    for s in scans or []:
        assert s.ranges_m.shape == s.valid.shape and np.isfinite(s.max_range_m)


TRUTH_HEADERS = st.lists(
    st.sampled_from(
        ["raw_scan_index", "x_m", "y_m", "theta_rad", "corrected_flaser_index", "junk"]
    ),
    min_size=1,
    max_size=7,
).map(",".join)


@FUZZ
@given(data=encodings(lines_of(TRUTH_HEADERS, ",")))
def test_any_truth_csv_of_an_npz_parses_or_is_an_input_error(tmp_path: Path, data: bytes) -> None:
    poses = outcome(lambda p: read_truth_matches(p, 20), tmp_path / "truth.csv", data)
    for k, pose in (poses or {}).items():
        assert 0 <= k < 20 and np.all(np.isfinite(pose))


def test_an_npz_holding_a_pickled_object_is_refused(tmp_path: Path) -> None:
    p = tmp_path / "evil.npz"
    with zipfile.ZipFile(p, "w") as zf:
        buf = io.BytesIO()
        np.save(buf, np.array([{"x": 1}], dtype=object), allow_pickle=True)
        zf.writestr("ranges.npy", buf.getvalue())
    with pytest.raises(InputError, match=r"evil\.npz"):
        intel_raw_info(p)


# --------------------------------------------------------------------------- sensor folder
VEHICLE = VehicleParams(
    wheel_diameter_left_m=0.6,
    wheel_diameter_right_m=0.6,
    ticks_per_revolution=4096,
    wheel_base_m=1.5,
    lidar_x_m=0.5,
    lidar_y_m=0.0,
    lidar_yaw_rad=0.0,
    angle_start_deg=0.0,
    angle_end_deg=90.0,
    angle_step_deg=90.0,
    max_range_m=10.0,
)
VALID = {
    "vehicle.toml": vehicle_toml_text(VEHICLE),
    "encoder.csv": "t_s,left_ticks,right_ticks\n0,0,0\n0.5,100,110\n1.0,200,230\n",
    "gyro.csv": "t_s,droll_rad,dpitch_rad,dyaw_rad\n0.05,0,0,0\n0.55,0,0,0.01\n0.95,0,0,0.02\n",
    "lidar.csv": "t_s,r_0,r_1\n0.25,2.0,3.0\n0.55,2.0,11.0\n0.85,0.05,3.0\n",
    "truth.csv": "t_s,x_m,y_m,yaw_rad\n0,0,0,0\n1.0,1.0,0.1,0.2\n",
}
SENSOR_HEADERS = st.sampled_from(
    [
        "t_s,left_ticks,right_ticks",
        "t_s,droll_rad,dpitch_rad,dyaw_rad",
        "t_s,r_0,r_1",
        "t_s,x_m,y_m,yaw_rad",
        "t_s",
        "",
    ]
)
TOML = st.one_of(
    st.text(max_size=200),
    st.builds(
        lambda text, cut, junk: text[:cut] + junk,
        st.just(VALID["vehicle.toml"]),
        st.integers(0, 600),
        st.sampled_from(["", "x = 1\n", "[wheels]\nwheel_base_m = -1\n", "\0", "[lidar]\n"]),
    ),
    st.lists(NUMBERS, min_size=1, max_size=3).map(
        lambda v: VALID["vehicle.toml"].replace("4096", v[0]).replace("1.5", v[-1])
    ),
)


@FUZZ
@given(
    name=st.sampled_from(sorted(VALID)),
    csv_data=encodings(lines_of(SENSOR_HEADERS, ",", 6)),
    toml_data=encodings(TOML),
)
def test_a_sensor_folder_with_any_one_file_parses_or_is_an_input_error(
    tmp_path: Path, name: str, csv_data: bytes, toml_data: bytes
) -> None:
    for file, text in VALID.items():
        (tmp_path / file).write_text(text, encoding="utf-8")

    def read(_: Path) -> list[Any]:
        scans, info = read_sensor_log(tmp_path)
        out = list(scans)
        assert info.n_scans is None or info.n_scans >= 0
        return out

    data = toml_data if name == "vehicle.toml" else csv_data
    scans = outcome(read, tmp_path / name, data, in_folder=True)
    for s in scans or []:
        assert np.all(np.isfinite(s.odom_increment)) and s.ranges_m.shape == s.valid.shape


@FUZZ
@given(data=encodings(TOML))
def test_any_vehicle_toml_parses_or_is_an_input_error(tmp_path: Path, data: bytes) -> None:
    params = outcome(read_vehicle_toml, tmp_path / "vehicle.toml", data)
    if params is not None:
        assert params.beam_count >= 1 and params.max_range_m > 0
