"""Run a generator in a child Python process and iterate over its items in the parent.

Work that makes many small NumPy calls holds the GIL most of the time, so two such loops on
threads of one process (a filter and a video decoder, or two filter runs beside a web server)
take turns instead of using two cores. A child process has its own interpreter.

``iterate_in_child("pkg.module:function", *args)`` starts ``python -m vizloc.run.child_iter``,
sends it the function's name and its (pickled) arguments on stdin; the child calls
``function(*args)`` and writes each item it yields, pickled, on stdout, each behind a fixed
header (kind, length). The parent reads with blocking ``read`` calls (they release the GIL);
the pipe buffer is the read-ahead, so a parent that stops reading parks the child. An
exception in the child comes back as the same :class:`InputError` or :class:`ConfigError`
(same message), anything else as a :class:`VizlocError` naming its type; a child killed by a
signal is a :class:`WorkerKilled` (an interruption: the run resumes); closing the iterator
early kills the child, at once or, with ``grace_s``, after asking it to stop (``SIGTERM``: the
child's generator is closed, its ``finally`` blocks run) and waiting that long for it to end.
Items and arguments must be picklable.
"""

from __future__ import annotations

import contextlib
import importlib
import json
import os
import pickle
import signal
import struct
import subprocess
import sys
import tempfile
from collections.abc import Generator, Iterable, Iterator
from pathlib import Path
from typing import IO, Any

from vizloc.errors import ConfigError, InputError, VizlocError
from vizloc.io.prefetch import prefetch

_HEADER = struct.Struct("<bQ")  # kind, payload bytes
_ITEM, _DONE, _ERROR = 0, 1, 2
_PIPE_BYTES = 1 << 20
_F_SETPIPE_SZ = 1031  # Linux fcntl; elsewhere the default pipe size is kept


def iterate_in_child(
    target: str, *args: Any, grace_s: float = 0.0, read_ahead: int = 0
) -> Generator[Any, None, None]:
    """The items of ``module.function(*args)`` (``target`` = ``"module:function"``), computed
    in a child process; closed early, the child has ``grace_s`` to clean up before it is
    killed. ``read_ahead``: up to this many items are read from the pipe on a thread and kept
    (:func:`~vizloc.io.prefetch.prefetch`; its reads release the GIL), so a child whose items
    are large is not parked by the pipe's buffer while the parent is busy; when the queue is
    full the pipe fills and parks the child again. 0 = the pipe's buffer is the read-ahead."""
    env = dict(os.environ)
    package_root = str(Path(__file__).resolve().parent.parent)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (package_root, env.get("PYTHONPATH")) if p)
    with tempfile.TemporaryFile() as err:
        proc = subprocess.Popen(
            [sys.executable, "-m", "vizloc.run.child_iter"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=err,
            env=env,
        )
        assert proc.stdin is not None and proc.stdout is not None
        messages: Iterator[tuple[int, bytes] | None] = iter(())
        try:
            _widen_pipe(proc.stdout)
            try:
                proc.stdin.write(pickle.dumps((target, args), protocol=pickle.HIGHEST_PROTOCOL))
                proc.stdin.close()
            except BrokenPipeError:  # the child died before it had read its task
                raise _died(proc, err) from None
            messages = _messages(proc.stdout)
            if read_ahead > 0:
                messages = prefetch(messages, read_ahead)
            yield from _read_items(messages, proc, err)
        finally:
            _stop(proc, grace_s)
            close = getattr(messages, "close", None)
            if close is not None:  # after the child: a read-ahead's last read ends with its pipe
                close()
            proc.stdout.close()
            with contextlib.suppress(BrokenPipeError):  # unflushed bytes for a dead child
                proc.stdin.close()


def _stop(proc: subprocess.Popen[bytes], grace_s: float) -> None:
    if proc.poll() is None and grace_s > 0:
        proc.terminate()
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(grace_s)
    if proc.poll() is None:
        proc.kill()
    proc.wait()


def _widen_pipe(stream: IO[bytes]) -> None:
    try:
        import fcntl

        fcntl.fcntl(stream.fileno(), _F_SETPIPE_SZ, _PIPE_BYTES)
    except (ImportError, OSError):  # not Linux, or above /proc/sys/fs/pipe-max-size
        pass


def _read_exact(stream: IO[bytes], n: int) -> bytes | None:
    data = stream.read(n) if n else b""
    return data if data is not None and len(data) == n else None


def _messages(stream: IO[bytes]) -> Iterator[tuple[int, bytes] | None]:
    """The child's messages ``(kind, payload)`` as they are read; None: the pipe ended early."""
    while True:
        head = _read_exact(stream, _HEADER.size)
        payload = None if head is None else _read_exact(stream, _HEADER.unpack(head)[1])
        if head is None or payload is None:
            yield None
            return
        kind = _HEADER.unpack(head)[0]
        yield kind, payload
        if kind != _ITEM:
            return


def _read_items(
    messages: Iterable[tuple[int, bytes] | None], proc: subprocess.Popen[bytes], err: IO[bytes]
) -> Generator[Any, None, None]:
    for message in messages:
        if message is None:
            raise _died(proc, err)
        kind, payload = message
        if kind == _DONE:
            return
        if kind == _ERROR:
            raise _error_from(json.loads(payload))
        yield pickle.loads(payload)
    raise _died(proc, err)


class WorkerKilled(VizlocError):
    """The child process was killed by a signal (``kill -9``, the OOM killer): an interruption,
    not a failure of the work; a run of it resumes from its last checkpoint."""

    def __init__(self, signal_number: int) -> None:
        self.signal_number = signal_number
        super().__init__(
            f"the worker process was killed (signal {signal_number}); "
            "the run can be resumed from its last checkpoint"
        )


def _died(proc: subprocess.Popen[bytes], err: IO[bytes]) -> VizlocError:
    code = proc.wait()
    if code < 0:
        return WorkerKilled(-code)
    err.seek(0)
    tail = err.read()[-2000:].decode("utf-8", "replace").strip()
    return VizlocError(
        f"the worker process ended unexpectedly (exit code {code})" + (f": {tail}" if tail else "")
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
    if isinstance(exc, VizlocError):
        return {"kind": "other", "message": str(exc)}
    return {"kind": "other", "message": f"{type(exc).__name__}: {exc}"}


def _write_all(stream: IO[bytes], data: bytes) -> None:
    """Write every byte of ``data``.

    ``sys.stdout.buffer`` is a raw ``FileIO`` under ``PYTHONUNBUFFERED=1`` (``python -u``):
    its ``write`` is one ``write(2)``, which a signal (a debugger or profiler stopping the
    process, ``kill -STOP``/``-CONT``) can cut short on a full pipe; the rest must follow.
    """
    view = memoryview(data)
    while view:
        n = stream.write(view)
        if n is None:  # a non-blocking stream that is full: not what a child is given
            raise BlockingIOError("the parent's pipe is non-blocking")
        view = view[n:]


def _child(stdin: IO[bytes], stdout: IO[bytes]) -> int:
    target, args = pickle.loads(stdin.read())
    module, _, name = target.partition(":")
    func = getattr(importlib.import_module(module), name)
    items: Iterable[Any] = ()
    try:
        items = func(*args)
        for item in items:
            payload = pickle.dumps(item, protocol=pickle.HIGHEST_PROTOCOL)
            _write_all(stdout, _HEADER.pack(_ITEM, len(payload)))
            _write_all(stdout, payload)
    except Exception as exc:  # handed to the parent, which raises it
        payload = json.dumps(_error_info(exc)).encode()
        _write_all(stdout, _HEADER.pack(_ERROR, len(payload)) + payload)
    else:
        _write_all(stdout, _HEADER.pack(_DONE, 0))
    finally:  # a generator left early (SIGTERM, a broken pipe) runs its `finally` blocks now
        close = getattr(items, "close", None)
        if close is not None:
            close()
    stdout.flush()
    return 0


class _Terminated(BaseException):
    """``SIGTERM`` arrived: unwinds the generator (its ``finally`` blocks run)."""


def _terminated(signum: int, frame: Any) -> None:
    raise _Terminated


if __name__ == "__main__":
    signal.signal(signal.SIGTERM, _terminated)
    try:
        sys.exit(_child(sys.stdin.buffer, sys.stdout.buffer))
    except BrokenPipeError:  # the parent stopped reading (closed the iterator early)
        sys.exit(0)
    except _Terminated:  # cleaned up; end as a terminated process does (WorkerKilled)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        os.kill(os.getpid(), signal.SIGTERM)
