"""The catalogue's in-memory run rows follow every write made through it."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from app.catalog import Catalog


def _add(cat: Catalog, rid: str, status: str = "running") -> None:
    cat.add_source(
        id="src-1", name="q.mp4", kind="video", path="/x/q.mp4", frames=10, fps=8.0, width=16,
        height=16, duration_s=1.25, codec="h264", bytes=1,
    )  # fmt: skip
    cat.add_run(id=rid, query_id="src-1", status=status, path="/x", seed=0, config={"a": 1})


def test_run_rows_are_served_from_memory_and_follow_every_write(tmp_path: Path) -> None:
    cat = Catalog(tmp_path / "catalog.sqlite")
    _add(cat, "run-1")
    assert cat.peek_run("run-1") is None  # nothing read yet
    assert cat.get_run("run-1")["status"] == "running"
    cached = cat.peek_run("run-1")
    assert cached is not None and cached["config"] == {"a": 1}
    cached["config"]["a"] = 2  # a caller changing its copy changes nothing else
    assert cat.get_run("run-1")["config"] == {"a": 1}
    cat.update_run("run-1", status="done", steps=7)
    assert cat.peek_run("run-1") is None
    assert cat.get_run("run-1")["steps"] == 7
    assert cat.claim_run("run-1", "done", status="queued")
    assert cat.get_run("run-1")["status"] == "queued"
    assert cat.mark_interrupted() == 1
    assert cat.get_run("run-1")["status"] == "interrupted"
    assert cat.get_run("run-2") is None and cat.peek_run("run-2") is None
    # another catalogue object on the same file (a later server process) reads the same rows
    assert Catalog(tmp_path / "catalog.sqlite").get_run("run-1") == cat.get_run("run-1")


class _WriteDuringRead(Catalog):
    """Commits a write of run-1 right after the next read's SELECT, before it is kept."""

    armed = False

    @contextmanager
    def _tx(self) -> Iterator[Any]:
        with super()._tx() as db:
            yield db
        if self.armed:
            self.armed = False
            self.update_run("run-1", status="done")


def test_a_read_that_raced_a_write_is_not_kept(tmp_path: Path) -> None:
    cat = _WriteDuringRead(tmp_path / "catalog.sqlite")
    _add(cat, "run-1")
    cat.armed = True
    assert cat.get_run("run-1")["status"] == "running"  # read before the write
    assert cat.peek_run("run-1") is None  # …so it was not kept
    assert cat.get_run("run-1")["status"] == "done"
    assert cat.peek_run("run-1")["status"] == "done"
