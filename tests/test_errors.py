"""Errors reach a user unchanged from a worker process (a sweep's pool, the describing child)."""

from __future__ import annotations

import pickle
from concurrent.futures import ProcessPoolExecutor

import pytest

from vizloc.errors import ConfigError, InputError
from vizloc.run.checkpoint import CheckpointMismatch
from vizloc.run.store import StoreCorrupt


def _raise(kind: str) -> None:
    if kind == "input":
        raise InputError("/data/track.csv", "not a number: 'x'", line=7)
    if kind == "config":
        raise ConfigError("speed_max_rel", "must be > 0")
    raise StoreCorrupt("/runs/r1", "index says 12 steps, the file holds 11")


@pytest.mark.parametrize(
    "err",
    [
        InputError("/a/b.csv", "missing column 'ref_frame'", line=3),
        InputError("/a/b.mp4", "no video stream"),
        ConfigError("n_particles", "must be >= 10"),
        StoreCorrupt("/runs/x", "truncated"),
        CheckpointMismatch("/runs/x/checkpoint.npz", "written by seed 1, this run is seed 2"),
    ],
)
def test_errors_pickle_as_themselves(err: Exception) -> None:
    back = pickle.loads(pickle.dumps(err))
    assert type(back) is type(err)
    assert str(back) == str(err)
    assert back.__dict__ == err.__dict__


@pytest.mark.parametrize(
    ("kind", "cls", "text"),
    [
        ("input", InputError, "/data/track.csv:7: not a number: 'x'"),
        ("config", ConfigError, "speed_max_rel: must be > 0"),
        ("store", StoreCorrupt, "/runs/r1: index says 12 steps, the file holds 11"),
    ],
)
def test_an_error_in_a_pool_worker_comes_back_as_itself(kind: str, cls: type, text: str) -> None:
    with ProcessPoolExecutor(1) as pool:
        future = pool.submit(_raise, kind)
        with pytest.raises(cls) as info:
            future.result(timeout=60)
    assert str(info.value) == text
