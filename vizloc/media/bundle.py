"""The shareable offline bundle of a run: one zip, one folder, a player that needs no server.

The zip holds one folder ``NAME/``::

    index.html        the offline player: open it from the file system (file://) in a browser
    player.js         its script (a classic script: browsers load no ES module from file://)
    data/run.js       the run as ``window.VIZLOC_RUN = {...}``: kind, step count, the clip's
                      frame rate, every step's numbers as the run player shows them
                      (:func:`vizloc.run.kinds.step_numbers`) — a script, because a page
                      opened from file:// may not fetch() files next to it
    clip.mp4          every step, one H.264 frame each (:mod:`vizloc.media.clip`, layout
                      ``present``): the player seeks it to the step on the slider
    recording.viser   the 3-D scene's recording for viser's player, when a recorder is given
                      (the dashboard's, :mod:`app.recording`; the library has no viser)
    metrics.json, trajectory.csv, trajectory.tum, report.html   the run's exports, if made
    manifest.json     format, run, vizloc version and git commit, configuration and seed, every
                      input file (by role and name, never a server path) with its size and
                      sha256, every other file of the bundle with its size and sha256, the
                      clip's range, the recording's frames (or why it is absent), the metrics

The offline page draws no step itself: the frames are the clip's, painted by the run kind's
frame painter — the same drawing as ``vizloc clip`` and ``GET …/clip.mp4`` — and the numbers
beside them are formatted by the run player's rule (``fmt``: fixed decimals, ``–`` when
unknown) from the same values the step API serves. So the bundle and the live player cannot
drift apart in what they show of a step.

The zip is written under a temporary name beside the destination and renamed when complete; the
clip is encoded straight into its zip entry (no temporary video, memory flat in the length).
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
import math
import os
import subprocess
import tempfile
import threading
import zipfile
from collections.abc import Callable, Iterator
from importlib import resources
from pathlib import Path
from typing import Any

from vizloc import __version__
from vizloc.errors import ConfigError, InputError
from vizloc.media.clip import DEFAULT_FPS, ClipCancelled, clip_range, stream_clip
from vizloc.run.kinds import step_numbers
from vizloc.run.store import RunStore

FORMAT = "vizloc-bundle/1"
EXPORTS = ("metrics.json", "trajectory.csv", "trajectory.tum", "report.html")
PLAYER_FILES = ("index.html", "player.js")
Recorder = Callable[[RunStore, Path], int | None]  # writes a .viser recording; its frames
_CHUNK = 1 << 20


def sha256_file(path: Path) -> tuple[str, int]:
    """``(hex sha256, size in bytes)`` of a file, read in 1 MiB chunks."""
    h = hashlib.sha256()
    size = 0
    with open(path, "rb") as fh:
        while chunk := fh.read(_CHUNK):
            h.update(chunk)
            size += len(chunk)
    return h.hexdigest(), size


def input_files(meta: dict[str, Any]) -> dict[str, Any]:
    """Every input of a run (its store's ``meta["inputs"]``: map, query, truth, log …) with the
    size and sha256 of each of its files; a folder lists its files by relative name. Values
    that are no path (``"index"``, a tolerance) are kept as they are; a path that no longer
    exists says so."""
    out: dict[str, Any] = {}
    for role, value in sorted((meta.get("inputs") or {}).items()):
        if not isinstance(value, str) or not value.startswith("/"):
            out[role] = {"value": value}
            continue
        p = Path(value)
        if p.is_file():
            digest, size = sha256_file(p)
            out[role] = {
                "name": p.name,
                "files": [{"name": p.name, "bytes": size, "sha256": digest}],
            }
        elif p.is_dir():
            files = []
            for f in sorted(q for q in p.rglob("*") if q.is_file()):
                digest, size = sha256_file(f)
                files.append({"name": f.relative_to(p).as_posix(), "bytes": size, "sha256": digest})
            out[role] = {"name": p.name, "folder": True, "files": files}
        else:
            out[role] = {"name": p.name, "missing": True}
    return out


def git_commit() -> str | None:
    """The commit of the checkout vizloc runs from, when it is one (None otherwise)."""
    here = Path(__file__).resolve().parent
    try:
        out = subprocess.run(
            ["git", "-C", str(here), "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            timeout=5,
            check=False,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    commit = out.stdout.strip()
    return commit if out.returncode == 0 and len(commit) == 40 else None


def _clean(value: Any) -> Any:
    """JSON-ready: NaN and infinities become None (JSON has no NaN), tuples lists."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_clean(v) for v in value]
    return value


def run_data(store: RunStore, name: str, fps: float) -> dict[str, Any]:
    """``window.VIZLOC_RUN`` of the offline page."""
    numbers = step_numbers(store)
    return _clean(
        {
            "name": name,
            "kind": store.meta.get("kind", "visual"),
            "steps": len(store),
            "fps": fps,
            "clip": "clip.mp4",
            "fields": [
                {"label": label, "key": key, "format": form, "digits": digits}
                for label, key, form, digits in numbers["fields"]
            ],
            "columns": numbers["columns"],
            "unit": numbers.get("unit", ""),
            "n_particles": numbers.get("n_particles"),
        }
    )


class _Hashed:
    """Writes zip entries and keeps the size and sha256 of each."""

    def __init__(self, zf: zipfile.ZipFile, root: str) -> None:
        self.zf, self.root = zf, root
        self.files: dict[str, dict[str, Any]] = {}

    def write_bytes(self, name: str, data: bytes, compress: bool = True) -> None:
        self.write_chunks(name, iter([data]), compress)

    def write_chunks(self, name: str, chunks: Iterator[bytes], compress: bool = False) -> None:
        h, size = hashlib.sha256(), 0
        info = zipfile.ZipInfo(f"{self.root}/{name}", date_time=_now_tuple())
        info.compress_type = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
        info.external_attr = 0o644 << 16
        with self.zf.open(info, "w", force_zip64=True) as fh:
            for chunk in chunks:
                fh.write(chunk)
                h.update(chunk)
                size += len(chunk)
        self.files[name] = {"bytes": size, "sha256": h.hexdigest()}

    def write_file(self, name: str, path: Path, compress: bool = True) -> None:
        def chunks() -> Iterator[bytes]:
            with open(path, "rb") as fh:
                while chunk := fh.read(_CHUNK):
                    yield chunk

        self.write_chunks(name, chunks(), compress)


def _now_tuple() -> tuple[int, int, int, int, int, int]:
    t = dt.datetime.now(dt.UTC)
    return (t.year, t.month, t.day, t.hour, t.minute, t.second)


def _stage(stage: Callable[[str], None] | None, name: str, cancel: threading.Event | None) -> None:
    if cancel is not None and cancel.is_set():
        raise ClipCancelled(f"the bundle was cancelled before its {name}")
    if stage is not None:
        stage(name)


def write_bundle(
    store: RunStore,
    out: str | Path,
    name: str,
    exports_dir: Path | None = None,
    recorder: Recorder | None = None,
    recorder_absent: str = "no 3-D recorder: the dashboard (app) is not installed",
    fps: float = DEFAULT_FPS,
    progress: Callable[[int], None] | None = None,
    cancel: threading.Event | None = None,
    stage: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Write the bundle of the run in ``store`` to the zip ``out`` (atomically); the manifest.

    ``name``: the folder inside the zip (the run's name); ``exports_dir``: where the run's
    exports are (:data:`EXPORTS`; the run folder); ``recorder``: writes the ``.viser``
    recording (``recorder_absent`` says in the manifest why there is none); ``progress(i)``:
    after each clip frame; ``stage(name)``: as each part begins (``clip``, ``recording``,
    ``exports``); ``cancel``: set, it stops the bundle between two clip frames or two parts
    (:class:`vizloc.media.clip.ClipCancelled`; no zip is left).
    """
    p = Path(out)
    if p.suffix.lower() != ".zip":
        raise ConfigError("-o", f"the bundle is a zip file: name it *.zip, got {p.name}")
    if not p.parent.is_dir():
        raise InputError(p, "destination folder does not exist")
    if not name or "/" in name or name.startswith("."):
        raise ConfigError("name", f"a bundle folder name is one plain name, got {name!r}")
    clip = clip_range(len(store), fps=fps)
    tmp = p.with_name(f".{p.stem}.partial.zip")
    try:
        with zipfile.ZipFile(tmp, "w") as zf:
            w = _Hashed(zf, name)
            for fname in PLAYER_FILES:
                w.write_bytes(
                    fname, resources.files("vizloc.media").joinpath("offline", fname).read_bytes()
                )
            data = json.dumps(
                run_data(store, name, clip.fps), separators=(",", ":"), allow_nan=False
            )
            w.write_bytes("data/run.js", f"window.VIZLOC_RUN = {data};\n".encode())
            _stage(stage, "clip", cancel)
            w.write_chunks("clip.mp4", stream_clip(store, clip, progress, cancel))
            recording: dict[str, Any] = {"absent": recorder_absent}
            if recorder is not None:
                _stage(stage, "recording", cancel)
                with tempfile.TemporaryDirectory(dir=p.parent, prefix=f".{p.stem}.rec-") as td:
                    rec_path = Path(td) / "recording.viser"
                    frames = recorder(store, rec_path)
                    w.write_file("recording.viser", rec_path, compress=False)
                    recording = {"file": "recording.viser", "frames": frames}
            metrics = None
            _stage(stage, "exports", cancel)
            for export in EXPORTS:
                src = None if exports_dir is None else exports_dir / export
                if src is not None and src.is_file():
                    w.write_file(export, src)
                    if export == "metrics.json":
                        metrics = json.loads(src.read_text(encoding="utf-8"))
            manifest = _clean(
                {
                    "format": FORMAT,
                    "created_utc": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
                    "vizloc_version": __version__,
                    "git_commit": git_commit(),
                    "run": {
                        "name": name,
                        "kind": store.meta.get("kind", "visual"),
                        "steps": len(store),
                        "status": store.meta.get("status"),
                    },
                    "seed": store.meta.get("seed"),
                    "config": store.meta.get("config"),
                    "inputs": input_files(store.meta),
                    "clip": {
                        "file": "clip.mp4",
                        "from": clip.first,
                        "to": clip.last,
                        "fps": clip.fps,
                        "layout": clip.layout,
                        "frames": clip.frames,
                    },
                    "recording": recording,
                    "metrics": metrics,
                    "files": w.files,
                }
            )
            text = json.dumps(manifest, indent=1, sort_keys=True, allow_nan=False)
            w.write_bytes("manifest.json", text.encode())
        os.replace(tmp, p)
    finally:
        tmp.unlink(missing_ok=True)
    return dict(manifest)
