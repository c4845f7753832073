"""Decode and describe query frames in a child process, so the filter has a core of its own.

Decoding (PyAV) and describing (OpenCV) each release the GIL only inside their C calls; run
on a thread beside a filter that makes many small NumPy calls, they spend most of their time
waiting for the GIL (measured: a Python loop on another thread cuts PyAV's decode rate by
3–5×). A child process has its own interpreter, so decode + describe and the filter really
run side by side on two cores.

The child is ``python -m vizloc.describe_process``: it reads a pickled :class:`_Job` on stdin
and writes, per frame, a fixed header (frame index, t_s, payload length) and the descriptor's
float32 bytes on stdout; a negative index ends the stream (done, or an error as JSON). The
parent reads with blocking ``read`` calls, which release the GIL; the pipe buffer is the
read-ahead queue. Errors in the child come back as the same :class:`InputError` or
:class:`ConfigError`, with the same message; closing the iterator early kills the child.
"""

from __future__ import annotations

import json
import os
import pickle
import struct
import subprocess
import sys
import tempfile
from collections.abc import Generator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np

from vizloc.errors import ConfigError, InputError, VizlocError
from vizloc.scorers import Scorer, make_scorer
from vizloc.sources import Frame, open_source

_HEADER = struct.Struct("<qdI")  # frame index (or a negative code), t_s, payload bytes
_DONE = -1
_ERROR = -2
_SHAPE = -3  # the descriptor shape (h, w), sent once before the first frame
_PIPE_BYTES = 1 << 20  # read-ahead of ~200 patch-sad descriptors
_F_SETPIPE_SZ = 1031  # Linux fcntl; elsewhere the default pipe size is kept
# Placeholder image of the frames this module yields: the pixels stay in the child.
NO_PIXELS = np.zeros((0, 0, 3), np.uint8)
NO_PIXELS.flags.writeable = False


@dataclass(frozen=True)
class _Job:
    path: str
    fps: float | None
    start: int
    stop: int | None
    stride: int
    scorer_name: str
    scorer_cfg: Any  # the scorer's config dataclass (not the scorer: it caches map arrays)


def described_frames(
    path: str | Path,
    scorer: Scorer,
    *,
    fps: float | None = None,
    start: int = 0,
    stop: int | None = None,
    stride: int = 1,
) -> Generator[tuple[Frame, np.ndarray], None, None]:
    """``(frame, scorer.describe(frame.image))`` for each frame, computed in a child process.

    The yielded frames carry :data:`NO_PIXELS` instead of their image. The descriptors are
    the ones the parent would compute (same code, same libraries).
    """
    stop_i = None if stop is None else int(stop)
    job = _Job(str(path), fps, int(start), stop_i, stride, scorer.name, scorer.cfg)
    env = dict(os.environ)
    package_root = str(Path(__file__).resolve().parent.parent)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (package_root, env.get("PYTHONPATH")) if p)
    with tempfile.TemporaryFile() as err:
        proc = subprocess.Popen(
            [sys.executable, "-m", "vizloc.describe_process"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=err,
            env=env,
        )
        assert proc.stdin is not None and proc.stdout is not None
        try:
            _widen_pipe(proc.stdout)
            proc.stdin.write(pickle.dumps(job))
            proc.stdin.close()
            yield from _read_stream(proc.stdout, proc, err)
        finally:
            if proc.poll() is None:
                proc.kill()
            proc.wait()
            proc.stdout.close()
            if not proc.stdin.closed:
                proc.stdin.close()


def _widen_pipe(stream: IO[bytes]) -> None:
    try:
        import fcntl

        fcntl.fcntl(stream.fileno(), _F_SETPIPE_SZ, _PIPE_BYTES)
    except (ImportError, OSError):  # not Linux, or above /proc/sys/fs/pipe-max-size
        pass


def _read_exact(stream: IO[bytes], n: int) -> bytes | None:
    data = stream.read(n)
    return data if data is not None and len(data) == n else None


def _read_stream(
    stream: IO[bytes], proc: subprocess.Popen[bytes], err: IO[bytes]
) -> Generator[tuple[Frame, np.ndarray], None, None]:
    shape: tuple[int, int] | None = None
    while True:
        head = _read_exact(stream, _HEADER.size)
        if head is None:
            raise VizlocError(_died(proc, err))
        index, t_s, nbytes = _HEADER.unpack(head)
        payload = _read_exact(stream, nbytes) if nbytes else b""
        if payload is None:
            raise VizlocError(_died(proc, err))
        if index == _DONE:
            return
        if index == _ERROR:
            raise _error_from(json.loads(payload))
        if index == _SHAPE:
            h, w = struct.unpack("<II", payload)
            shape = (h, w)
            continue
        assert shape is not None
        desc = np.frombuffer(payload, np.float32).reshape(shape)
        yield Frame(index=int(index), t_s=float(t_s), image=NO_PIXELS), desc


def _died(proc: subprocess.Popen[bytes], err: IO[bytes]) -> str:
    code = proc.wait()
    err.seek(0)
    tail = err.read()[-2000:].decode("utf-8", "replace").strip()
    return f"the frame-describing process ended unexpectedly (exit code {code})" + (
        f": {tail}" if tail else ""
    )


def _error_from(info: dict[str, Any]) -> VizlocError:
    if info["kind"] == "input":
        return InputError(info["path"], info["reason"], info.get("line"))
    if info["kind"] == "config":
        return ConfigError(info["field"], info["reason"])
    return VizlocError(info["message"])


def _error_info(exc: BaseException) -> dict[str, Any]:
    if isinstance(exc, InputError):
        return {"kind": "input", "path": exc.path, "reason": exc.reason, "line": exc.line}
    if isinstance(exc, ConfigError):
        return {"kind": "config", "field": exc.field, "reason": exc.reason}
    return {"kind": "other", "message": f"{type(exc).__name__}: {exc}"}


def _child(stdin: IO[bytes], stdout: IO[bytes]) -> int:
    job: _Job = pickle.loads(stdin.read())
    scorer = make_scorer(job.scorer_name, job.scorer_cfg)
    h, w = scorer.shape_hw
    stdout.write(_HEADER.pack(_SHAPE, 0.0, 8) + struct.pack("<II", h, w))
    try:
        with open_source(job.path, fps=job.fps) as src:
            for frame in src.frames(start=job.start, stop=job.stop, stride=job.stride):
                desc = np.ascontiguousarray(scorer.describe(frame.image), np.float32)
                stdout.write(_HEADER.pack(frame.index, frame.t_s, desc.nbytes))
                stdout.write(desc.tobytes())
    except Exception as exc:  # handed to the parent, which raises it
        payload = json.dumps(_error_info(exc)).encode()
        stdout.write(_HEADER.pack(_ERROR, 0.0, len(payload)) + payload)
    else:
        stdout.write(_HEADER.pack(_DONE, 0.0, 0))
    try:
        stdout.flush()
    except BrokenPipeError:  # the parent stopped reading (closed the iterator early)
        pass
    return 0


if __name__ == "__main__":
    try:
        sys.exit(_child(sys.stdin.buffer, sys.stdout.buffer))
    except BrokenPipeError:
        sys.exit(0)
