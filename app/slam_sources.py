"""SLAM log uploads: recognise them, unpack a sensor-folder zip, and validate them on arrival.

Accepted (see :func:`vizloc.slam.logs.open_log`):

* a CARMEN log, ``.log`` or ``.log.gz``;
* an Intel-style raw ``.npz`` (``ranges``, ``valid``, ``odom_increment``, ``beam_angles``,
  ``max_range``), optionally with a truth CSV as the upload's second part (multipart
  ``track``) or later (``PUT /api/sources/{id}/track``): header ``raw_scan_index,x_m,y_m,
  theta_rad`` (more columns allowed, e.g. the Intel dataset's
  ``raw_scan_to_corrected_pose_matches.csv`` as it is), one pose per line for the scans it
  knows. It is stored beside the npz under that dataset name, where
  :func:`vizloc.slam.logs.read_intel_raw` finds it;
* a ``.zip`` of the seed's sensor folder: it holds a ``vehicle.toml`` (with ``lidar.csv``,
  ``encoder.csv``, ``gyro.csv`` and optionally ``truth.csv`` and ``stereo/`` beside it). A zip
  without a ``vehicle.toml`` is an image folder (app.routes.sources).

Validation streams the whole log once (every parser error names the file and line) and needs at
least one scan. The catalogue row of a log: ``kind`` ``slam``, ``frames`` = scans, ``width`` =
beams of the widest scan, ``height`` 0, ``codec`` = the log format, ``duration_s`` from the
scan times, ``track_path`` = the file that carries the truth poses (a CARMEN *corrected* log
itself, a sensor folder's ``truth.csv``), or None.
"""

from __future__ import annotations

import shutil
import zipfile
from pathlib import Path, PurePosixPath
from typing import Any

from app.limits import check_members
from vizloc.errors import InputError
from vizloc.slam.logs import MATCHES_CSV, intel_raw_info, open_log, read_truth_matches

SLAM_SUFFIXES = (".log", ".log.gz", ".npz")
VEHICLE_FILE = "vehicle.toml"
_CHUNK = 1 << 20


def is_slam_name(name: str) -> bool:
    """Whether an uploaded file name is a SLAM log by its suffix (a zip is decided later)."""
    low = name.lower()
    return any(low.endswith(s) for s in SLAM_SUFFIXES)


def _sensor_root(zf: zipfile.ZipFile) -> PurePosixPath | None:
    """The folder inside the zip that holds ``vehicle.toml`` (the shallowest), or None."""
    roots = [
        PurePosixPath(m.filename).parent
        for m in zf.infolist()
        if not m.is_dir() and PurePosixPath(m.filename).name == VEHICLE_FILE
    ]
    return min(roots, key=lambda p: len(p.parts)) if roots else None


def zip_is_sensor_folder(archive: Path) -> bool:
    """True for a zip of the seed's sensor folder (it holds a ``vehicle.toml``)."""
    try:
        with zipfile.ZipFile(archive) as zf:
            return _sensor_root(zf) is not None
    except zipfile.BadZipFile:
        return False


def unzip_sensor_folder(archive: Path, dest: Path, limit_mb: int) -> None:
    """Extract the sensor folder of ``archive`` into ``dest`` (paths below its root only).

    Symbolic links, zip bombs, more than ``limit_mb`` expanded or than the disk holds are
    refused before anything is extracted (:func:`app.limits.check_members`).
    """
    with zipfile.ZipFile(archive) as zf:
        root = _sensor_root(zf)
        if root is None:
            raise InputError(archive, f"the zip holds no {VEHICLE_FILE}")
        files = [m for m in zf.infolist() if not m.is_dir()]
        check_members(archive.name, files, limit_mb, archive.parent)
        dest.mkdir()
        for m in zf.infolist():
            p = PurePosixPath(m.filename)
            if m.is_dir() or not p.is_relative_to(root):
                continue
            rel = p.relative_to(root)
            if any(part in ("", ".", "..") for part in rel.parts) or p.is_absolute():
                raise InputError(archive, f"member {m.filename!r} is not a plain relative path")
            target = dest.joinpath(*rel.parts)
            target.parent.mkdir(parents=True, exist_ok=True)
            with zf.open(m) as src, open(target, "wb") as out:
                shutil.copyfileobj(src, out, _CHUNK)
    archive.unlink()


def probe_log(path: Path) -> dict[str, Any]:
    """Stream the whole log once; the catalogue fields of it. Raises InputError (file, line)."""
    scans, info = open_log(path)
    n = 0
    beams = 0
    t0 = t1 = 0.0
    truth = False
    for scan in scans:
        if n == 0:
            t0 = scan.t_s
        t1 = scan.t_s
        beams = max(beams, int(scan.ranges_m.shape[0]))
        truth = truth or scan.truth_pose is not None
        n += 1
    if n == 0:
        raise InputError(path, "the log holds no laser scans")
    duration = max(t1 - t0, 0.0)
    if path.is_dir():
        size = sum(p.stat().st_size for p in path.rglob("*") if p.is_file())
        truth_file = path / "truth.csv"
        track = truth_file if truth and truth_file.is_file() else None
    else:
        size = path.stat().st_size
        track = {"carmen": path, "intel_raw": path.parent / MATCHES_CSV}.get(info.kind)
        track = track if truth else None
    return {
        "kind": "slam",
        "frames": n,
        "fps": (n - 1) / duration if duration > 0 else 0.0,
        "width": beams,
        "height": 0,
        "duration_s": duration,
        "codec": info.kind,
        "bytes": size,
        "media": path,
        "track": track,
    }


def takes_truth_csv(name: str) -> bool:
    """Whether a SLAM log of this name takes its truth as a separate CSV (an Intel-style npz;
    CARMEN corrected logs and sensor folders carry their own)."""
    return name.lower().endswith(".npz")


def check_truth_csv(npz: Path, csv_path: Path) -> int:
    """Parse a truth CSV for the npz log ``npz``; the number of poses. InputError naming the
    CSV and line, or saying that it holds no pose."""
    n_scans = intel_raw_info(npz).n_scans or 0
    poses = read_truth_matches(csv_path, n_scans)
    if not poses:
        raise InputError(csv_path, "the truth CSV holds no poses (only a header)")
    return len(poses)
