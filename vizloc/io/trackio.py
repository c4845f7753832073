"""Reading and writing geo-reference track files (CSV and GPX 1.1).

Track files
-----------
**CSV** (``.csv``): one header row, then one row per point. Column names (any order; unknown
columns are ignored; blank lines and lines starting with ``#`` are skipped):

=================  ===========================================================================
``t_s``            time in seconds (strictly increasing) — **or** / and
``frame``          the frame index the point belongs to (integer, strictly increasing)
``lat``, ``lon``   WGS84 degrees (|lat| ≤ 90, |lon| ≤ 180), optional ``alt_m`` (metres) — **or**
``x_m``, ``y_m``   metres in a local frame (x east / y north by convention)
``yaw_rad``        optional heading, counter-clockwise from +x
=================  ===========================================================================

**GPX 1.1** (``.gpx``): every ``<trkpt lat=".." lon="..">`` of every ``<trk>/<trkseg>`` in
document order, with ``<time>`` (ISO 8601; no zone means UTC) and optional ``<ele>``.
``t_s`` is relative to the first point. Parsed with the stdlib expat parser so errors carry
line numbers; documents with a ``<!DOCTYPE`` are refused, which rules out entity-expansion
and external-entity attacks without needing ``defusedxml``.

A track file over ``MAX_TRACK_BYTES`` (64 MiB; a day of 10 Hz fixes is ~50 MB of CSV) is refused
before it is read, which bounds the memory a hostile "billion rows" file can take.

Lat/lon tracks are converted to local ENU metres (x = east, y = north) about the first point.
"""

from __future__ import annotations

import csv
import math
import xml.parsers.expat
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from vizloc.errors import InputError
from vizloc.io.geo import Track, wgs84_to_enu

__all__ = ["MAX_TRACK_BYTES", "read_track", "write_track_csv", "write_track_gpx"]

MAX_TRACK_BYTES = 64 << 20


def _from_lat_lon(lat: np.ndarray, lon: np.ndarray, alt: np.ndarray | None) -> np.ndarray:
    """``(K, 2)`` ENU east/north about the first point (altitudes used where given)."""
    a = alt if alt is not None else np.zeros_like(lat)
    e, n, _ = wgs84_to_enu(lat, lon, a, float(lat[0]), float(lon[0]), float(a[0]))
    return np.stack([e, n], axis=1)


def _check_increasing(path: str, name: str, values: np.ndarray, lines: list[int]) -> None:
    bad = np.flatnonzero(np.diff(values) <= 0)
    if bad.size:
        k = int(bad[0]) + 1
        raise InputError(
            path,
            f"{name} must increase strictly: {values[k]:g} follows {values[k - 1]:g}",
            line=lines[k],
        )


def _check_lat_lon(path: str, lat: float, lon: float, line: int) -> None:
    if not (abs(lat) <= 90.0):  # also catches NaN
        raise InputError(path, f"latitude {lat} out of range [-90, 90]", line=line)
    if not (abs(lon) <= 180.0):
        raise InputError(path, f"longitude {lon} out of range [-180, 180]", line=line)


def read_track(path: str | Path) -> Track:
    """Read a ``.csv`` or ``.gpx`` track (formats in the module docstring)."""
    p = Path(path)
    if not p.is_file():
        raise InputError(p, "track file does not exist")
    size = p.stat().st_size
    if size > MAX_TRACK_BYTES:
        raise InputError(
            p, f"track file is {size / 2**20:.0f} MiB, the limit is {MAX_TRACK_BYTES >> 20} MiB"
        )
    ext = p.suffix.lower()
    if ext == ".csv":
        return _load_csv(p)
    if ext == ".gpx":
        return _load_gpx(p)
    raise InputError(p, f"unknown track format {ext!r}: expected .csv or .gpx")


def _parse_float(path: str, text: str, column: str, line: int) -> float:
    try:
        value = float(text)
    except ValueError:
        raise InputError(path, f"column {column!r}: {text!r} is not a number", line=line) from None
    if not math.isfinite(value):
        raise InputError(path, f"column {column!r}: {text!r} is not finite", line=line)
    return value


def _load_csv(p: Path) -> Track:
    path = str(p)
    with p.open(newline="", encoding="utf-8-sig") as fh:
        reader = csv.reader(fh)
        header: list[str] | None = None
        rows: list[tuple[int, list[str]]] = []
        try:
            for rec in reader:
                if not rec or not "".join(rec).strip() or rec[0].lstrip().startswith("#"):
                    continue
                if header is None:
                    header = [h.strip() for h in rec]
                    header_line = reader.line_num
                else:
                    rows.append((reader.line_num, rec))
        except (csv.Error, UnicodeDecodeError) as exc:
            raise InputError(path, f"not a readable CSV: {exc}", line=reader.line_num) from None
    if header is None:
        raise InputError(path, "empty file: expected a header row and at least 2 points")
    col = {name: i for i, name in enumerate(header)}
    has_time, has_frame = "t_s" in col, "frame" in col
    has_ll = "lat" in col or "lon" in col
    has_xy = "x_m" in col or "y_m" in col
    if not (has_time or has_frame):
        raise InputError(path, "header needs a 't_s' or a 'frame' column", line=header_line)
    if has_ll and has_xy:
        raise InputError(path, "header has both lat/lon and x_m/y_m: give one", line=header_line)
    pos_cols = ("lat", "lon") if has_ll else ("x_m", "y_m")
    for name in pos_cols:
        if name not in col:
            raise InputError(path, f"header lacks the {name!r} column", line=header_line)
    wanted = [c for c in ("t_s", "frame", *pos_cols, "alt_m", "yaw_rad") if c in col]
    values: dict[str, list[float]] = {c: [] for c in wanted}
    lines: list[int] = []
    for line, rec in rows:
        if len(rec) != len(header):
            raise InputError(path, f"expected {len(header)} columns, found {len(rec)}", line=line)
        for c in wanted:
            v = _parse_float(path, rec[col[c]].strip(), c, line)
            if c == "frame" and v != int(v):
                raise InputError(path, f"column 'frame': {v:g} is not an integer", line=line)
            values[c].append(v)
        if has_ll:
            _check_lat_lon(path, values["lat"][-1], values["lon"][-1], line)
        lines.append(line)
    if len(lines) < 2:
        raise InputError(path, f"a track needs at least 2 points, found {len(lines)}")
    arr = {c: np.asarray(v, dtype=np.float64) for c, v in values.items()}
    for c in ("t_s", "frame"):
        if c in arr:
            _check_increasing(path, c, arr[c], lines)
    alt = arr.get("alt_m")
    if has_ll:
        lat_lon = np.stack([arr["lat"], arr["lon"]], axis=1)
        xy = _from_lat_lon(arr["lat"], arr["lon"], alt)
        origin: tuple[float, float] | None = (float(lat_lon[0, 0]), float(lat_lon[0, 1]))
    else:
        lat_lon, origin = None, None
        xy = np.stack([arr["x_m"], arr["y_m"]], axis=1)
    return Track(
        t_s=arr.get("t_s"),
        frame=arr["frame"].astype(np.int64) if "frame" in arr else None,
        xy_m=xy,
        lat_lon_deg=lat_lon,
        yaw_rad=arr.get("yaw_rad"),
        origin_lat_lon_deg=origin,
        alt_m=alt,
        path=path,
    )


def _parse_time(path: str, text: str, line: int) -> float:
    s = text.strip()
    if s.endswith(("Z", "z")):
        s = s[:-1] + "+00:00"
    try:
        t = datetime.fromisoformat(s)
    except ValueError:
        raise InputError(path, f"<time> {text!r} is not ISO 8601", line=line) from None
    if t.tzinfo is None:
        t = t.replace(tzinfo=UTC)
    return t.timestamp()


def _load_gpx(p: Path) -> Track:
    path = str(p)
    points: list[dict[str, float]] = []
    lines: list[int] = []
    state: dict[str, object] = {"cur": None, "tag": None, "text": []}
    parser = xml.parsers.expat.ParserCreate(namespace_separator="}")

    def local(name: str) -> str:
        return name.rsplit("}", 1)[-1]

    def on_doctype(*_: object) -> None:
        raise InputError(
            path, "DOCTYPE declarations are not allowed in GPX", parser.CurrentLineNumber
        )

    def on_start(name: str, attrs: dict[str, str]) -> None:
        tag = local(name)
        line = parser.CurrentLineNumber
        if tag == "trkpt":
            pt: dict[str, float] = {}
            for a in ("lat", "lon"):
                if a not in attrs:
                    raise InputError(path, f"<trkpt> lacks the {a!r} attribute", line=line)
                pt[a] = _parse_float(path, attrs[a], a, line)
            _check_lat_lon(path, pt["lat"], pt["lon"], line)
            state["cur"] = pt
            lines.append(line)
        elif tag in ("time", "ele") and state["cur"] is not None:
            state["tag"], state["text"], state["line"] = tag, [], line

    def on_text(data: str) -> None:
        if state["tag"] is not None:
            state["text"].append(data)  # type: ignore[attr-defined]

    def on_end(name: str) -> None:
        tag = local(name)
        cur = state["cur"]
        if tag in ("time", "ele") and state["tag"] == tag and isinstance(cur, dict):
            text = "".join(state["text"])  # type: ignore[arg-type]
            line = int(state["line"])  # type: ignore[call-overload]
            if tag == "time":
                cur["t"] = _parse_time(path, text, line)
            else:
                cur["ele"] = _parse_float(path, text.strip(), "ele", line)
            state["tag"] = None
        elif tag == "trkpt" and isinstance(cur, dict):
            if "t" not in cur:
                raise InputError(path, "<trkpt> has no <time>", line=lines[-1])
            points.append(cur)
            state["cur"] = None

    parser.StartDoctypeDeclHandler = on_doctype
    parser.StartElementHandler = on_start
    parser.EndElementHandler = on_end
    parser.CharacterDataHandler = on_text
    try:
        with p.open("rb") as fh:
            parser.ParseFile(fh)
    except xml.parsers.expat.ExpatError as exc:
        raise InputError(path, f"malformed XML: {exc}", line=exc.lineno) from None
    if len(points) < 2:
        raise InputError(path, f"a track needs at least 2 <trkpt>, found {len(points)}")
    t = np.array([pt["t"] for pt in points])
    _check_increasing(path, "time", t, lines)
    lat = np.array([pt["lat"] for pt in points])
    lon = np.array([pt["lon"] for pt in points])
    has_ele = all("ele" in pt for pt in points)
    alt = np.array([pt["ele"] for pt in points]) if has_ele else None
    return Track(
        t_s=t - t[0],
        frame=None,
        xy_m=_from_lat_lon(lat, lon, alt),
        lat_lon_deg=np.stack([lat, lon], axis=1),
        origin_lat_lon_deg=(float(lat[0]), float(lon[0])),
        alt_m=alt,
        path=path,
    )


# --------------------------------------------------------------------------- writing
def write_track_csv(path: str | Path, columns: dict[str, np.ndarray]) -> None:
    """Write ``columns`` (name → ``(K,)`` array, in order) as a CSV track, atomically."""
    p = Path(path)
    tmp = p.with_name(f".{p.name}.partial")
    names = list(columns)
    data = [np.asarray(columns[c]) for c in names]
    try:
        with tmp.open("w", newline="", encoding="utf-8") as fh:
            w = csv.writer(fh, lineterminator="\n")
            w.writerow(names)
            for row in zip(*data, strict=True):
                w.writerow([_fmt(c, v) for c, v in zip(names, row, strict=True)])
        tmp.replace(p)
    finally:
        tmp.unlink(missing_ok=True)


def _fmt(column: str, v: object) -> str:
    if column == "frame":
        return str(int(v))  # type: ignore[call-overload]
    if column in ("lat", "lon"):
        return f"{float(v):.9f}"  # type: ignore[arg-type]
    return f"{float(v):.6f}"  # type: ignore[arg-type]


def write_track_gpx(
    path: str | Path,
    lat_lon_deg: np.ndarray,
    t_s: np.ndarray,
    start_utc: datetime,
    name: str = "vizloc track",
) -> None:
    """Write a GPX 1.1 track (``(K, 2)`` degrees, ``(K,)`` seconds after ``start_utc``)."""
    p = Path(path)
    tmp = p.with_name(f".{p.name}.partial")
    base = start_utc.timestamp()
    parts = [
        '<?xml version="1.0" encoding="UTF-8"?>',
        '<gpx version="1.1" creator="vizloc" xmlns="http://www.topografix.com/GPX/1/1">',
        f"  <trk><name>{name}</name><trkseg>",
    ]
    for (lat, lon), t in zip(lat_lon_deg, t_s, strict=True):
        stamp = datetime.fromtimestamp(base + float(t), tz=UTC).isoformat(timespec="milliseconds")
        stamp = stamp.replace("+00:00", "Z")
        parts.append(f'    <trkpt lat="{lat:.9f}" lon="{lon:.9f}"><time>{stamp}</time></trkpt>')
    parts += ["  </trkseg></trk>", "</gpx>", ""]
    try:
        tmp.write_text("\n".join(parts), encoding="utf-8")
        tmp.replace(p)
    finally:
        tmp.unlink(missing_ok=True)
