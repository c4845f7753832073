"""Fault injection against a real dashboard process: random calls, bad uploads, racing deletes,
``kill -9`` of the server and of run workers, restarts; then every result is checked.

    .venv/bin/python bench/chaos.py [--seconds 180] [--kills 24] [--max-seconds 1200]
                                    [--seed 0] [--readme FILE]

Loopback only and bounded in time: the bench starts its own server (``python -m app`` on a
free port of 127.0.0.1, viser off, checkpoints every 10 steps, a temp data folder:
:class:`app.testing.ServerProcess`) over a generated drive, and for ``--seconds`` (and until
``--kills`` kills, but at most ``--max-seconds``) makes random calls from one client:

* uploads of the drive's videos with their tracks, and of corrupt media (an image zip with an
  undecodable frame, a video cut in half, random bytes named ``.mp4``), which must be 422;
* map builds, and an upload + build + delete of the same source at once (the delete races
  the build); deletes of random sources (in use: 409);
* runs of both kinds: visual runs over the drive and PF-SLAM runs over a simulated laser log
  (random particles, seed, delay, started paused or not), pause / step / resume / cancel of
  random runs, resume of interrupted ones, reads of random steps and series;
* at random moments ``kill -9`` of the server (then a restart on the same data folder), of a
  computing run's worker process (the run becomes ``interrupted``), or of the server in the
  middle of a slow upload (the half-received file must not be catalogued).

Then every interrupted or paused run is resumed until all are finished, the server is
stopped and the data folder checked (:func:`app.testing.catalogue_problems`: nothing
half-written catalogued, no leftovers; every finished store passes its full check), and
every finished run is computed again, uninterrupted, from the same request: its
``steps.dat`` and ``trajectory.tum`` must be byte-identical. Any 5xx, any transport error
outside a kill, a corrupt upload taken, a run that cannot finish or whose bytes differ is
counted; the exit status is 1 if any count is not 0.
"""

from __future__ import annotations

import argparse
import io
import os
import random
import signal
import sys
import tempfile
import threading
import time
import zipfile
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np
from readme_table import emit

from app.testing import ServerProcess, catalogue_problems, worker_children
from vizloc.run.store import DATA_NAME, RunStore
from vizloc.slam.room import box_room, loop_poses, simulate, write_carmen
from vizloc.synth.drive import SynthConfig, generate_drive

ACTIVE = ("queued", "running", "paused")
FINAL = ("done", "failed", "interrupted", "corrupt")
SETTLE_TIMEOUT_S = 600.0
LOG_NAME = "room-corrected.log.gz"  # a simulated laser log, exact odometry: runs add noise
SLAM_PARAMS = {"grid": {"initial_size_m": 12.0, "free_ray_max_m": 12.0}}
KILLED_UPLOAD = "killed-midway.mp4"


class Chaos:
    """The client side: what exists on the server, and the counts."""

    def __init__(self, srv: ServerProcess, drive: Path, corrupt: dict[str, bytes], seed: int):
        self.srv = srv
        self.drive = drive
        self.corrupt = corrupt
        self.rng = random.Random(seed)
        self.api = httpx.Client(base_url=srv.url, timeout=60)
        self.base: dict[str, str] = {}  # map_source, query, map, log: kept for the runs
        self.extra_sources: list[str] = []
        self.maps: list[str] = []
        self.runs: dict[str, dict[str, Any]] = {}  # id -> the request body
        self.ops: Counter[str] = Counter()
        self.statuses: Counter[int] = Counter()
        self.errors: list[str] = []  # 5xx, transport errors, wrong answers
        self.kills = Counter[str]()
        self.restarts = 0
        self.corrupt_refused = 0
        self.interrupted_once: set[str] = set()  # runs seen interrupted (a kill or a cancel)

    # -- requests
    def call(self, op: str, method: str, url: str, ok: tuple[int, ...], **kw: Any) -> Any:
        """One request; a 5xx, a transport error or a status not in ``ok`` is an error."""
        self.ops[op] += 1
        try:
            r = self.api.request(method, url, **kw)
        except httpx.TransportError as exc:
            self.errors.append(f"{op} {method} {url}: {type(exc).__name__}: {exc}")
            return None
        self.statuses[r.status_code] += 1
        if r.status_code >= 500 or r.status_code not in ok:
            self.errors.append(f"{op} {method} {url}: {r.status_code} {r.text[:300]}")
        return r

    def _files(self, name: str) -> dict[str, Any]:
        stem = name.split(".")[0]
        return {
            "file": (name, (self.drive / name).read_bytes(), "video/mp4"),
            "track": (f"{stem}_track.csv", (self.drive / f"{stem}_track.csv").read_bytes()),
        }

    def upload_good(self, name: str = "map.mp4") -> str | None:
        r = self.call("upload", "POST", "/api/sources", (201,), files=self._files(name))
        return r.json()["id"] if r is not None and r.status_code == 201 else None

    def upload_raw(self, op: str, name: str, data: bytes, ok: tuple[int, ...]) -> Any:
        """A raw upload (the body is the file) named ``name``."""
        return self.call(op, "POST", "/api/sources", ok, params={"filename": name}, content=data)

    def upload_corrupt(self) -> None:
        name = self.rng.choice(sorted(self.corrupt))
        r = self.upload_raw("upload corrupt", name, self.corrupt[name], (422,))
        if r is not None and r.status_code == 422:
            self.corrupt_refused += 1

    def build(self, source_id: str) -> str | None:
        r = self.call(
            "build map", "POST", "/api/maps", (202, 404, 409), json={"source_id": source_id}
        )
        if r is not None and r.status_code == 202:
            self.maps.append(r.json()["id"])
            return str(r.json()["id"])
        return None

    def upload_build_delete(self) -> None:
        sid = self.upload_good()
        if sid is None:
            return
        self.build(sid)
        r = self.call("delete source", "DELETE", f"/api/sources/{sid}", (204, 409))
        if r is None or r.status_code != 204:
            self.extra_sources.append(sid)

    def delete_source(self) -> None:
        if not self.extra_sources:
            return
        sid = self.rng.choice(self.extra_sources)
        r = self.call("delete source", "DELETE", f"/api/sources/{sid}", (204, 404, 409))
        if r is not None and r.status_code in (204, 404):
            self.extra_sources.remove(sid)

    def done_maps(self) -> list[str]:
        r = self.call("read", "GET", "/api/maps", (200,))
        return [m["id"] for m in r.json() if m["status"] == "done"] if r is not None else []

    def start_run(self) -> None:
        listed = self.call("read", "GET", "/api/runs", (200,))
        if listed is None or sum(x["status"] in ACTIVE for x in listed.json()) >= 4:
            return
        control = {
            "seed": self.rng.randrange(2**31),
            "delay_s": self.rng.choice([0.0, 0.02, 0.05]),
            "start_paused": self.rng.random() < 0.2,
        }
        if self.rng.random() < 0.35:
            body = {
                "kind": "slam",
                "source_id": self.base["log"],
                "n_particles": self.rng.choice([6, 12, 20]),
                "odometry_noise": {"sigma_xy_m": 0.02, "sigma_yaw_rad": 0.01},
                "params": SLAM_PARAMS,
                **control,
            }
        else:
            maps = self.done_maps()
            body = {
                "map_id": self.rng.choice(maps) if maps else self.base["map"],
                "query_id": self.base["query"],
                "truth": "track",
                "n_particles": self.rng.choice([300, 1000, 2000]),
                **control,
            }
        r = self.call(
            f"start {body.get('kind', 'visual')} run",
            "POST",
            "/api/runs",
            (202, 404, 409),
            json=body,
        )
        if r is not None and r.status_code == 202:
            self.runs[r.json()["id"]] = body

    def control(self) -> None:
        if not self.runs:
            return
        rid = self.rng.choice(sorted(self.runs))
        action = self.rng.choice(["pause", "resume", "step", "cancel", "resume"])
        self.call(action, "POST", f"/api/runs/{rid}/{action}", (200, 409))

    def read(self) -> None:
        if not self.runs:
            return
        rid = self.rng.choice(sorted(self.runs))
        run = self.call("read", "GET", f"/api/runs/{rid}", (200,))
        if run is None or run.status_code != 200:
            return
        steps = run.json()["steps"]
        if self.rng.random() < 0.5 and steps:
            k = self.rng.randrange(steps)
            self.call("read", "GET", f"/api/runs/{rid}/steps/{k}", (200, 404, 409))
        else:
            self.call("read", "GET", f"/api/runs/{rid}/series", (200, 409))

    # -- faults
    def kill_server(self) -> None:
        self.srv.kill9()
        self.kills["server"] += 1
        time.sleep(self.rng.random())
        self.restart()

    def restart(self) -> None:
        self.srv.start()
        self.restarts += 1
        self.api.close()
        self.api = httpx.Client(base_url=self.srv.url, timeout=60)

    def kill_mid_upload(self) -> None:
        """``kill -9`` of the server while a slow upload is half received; after the restart
        the file must not be catalogued (checked at the end with the other corrupt names)."""
        video = (self.drive / "map.mp4").read_bytes()
        sent = threading.Event()

        def body() -> Iterator[bytes]:
            for i in range(0, len(video), 8192):
                yield video[i : i + 8192]
                if i >= len(video) // 3:
                    sent.set()
                    time.sleep(0.05)

        def upload() -> None:
            try:  # the server dies under it: a transport error is the expected end
                with httpx.Client(base_url=self.srv.url, timeout=30) as api:
                    api.post("/api/sources", params={"filename": KILLED_UPLOAD}, content=body())
            except httpx.TransportError:
                pass

        self.ops["upload killed midway"] += 1
        sender = threading.Thread(target=upload)
        sender.start()
        sent.wait(10)
        self.srv.kill9()
        self.kills["server mid-upload"] += 1
        sender.join()
        self.restart()

    def kill_worker(self) -> bool:
        children = worker_children(self.srv.pid)
        if not children:
            return False
        try:
            os.kill(self.rng.choice(children), signal.SIGKILL)
        except ProcessLookupError:  # it finished meanwhile
            return False
        self.kills["run worker"] += 1
        return True

    # -- the end
    def settle(self) -> None:
        """Resume every interrupted or paused run until all are done (or cannot be)."""
        deadline = time.monotonic() + SETTLE_TIMEOUT_S
        while True:
            rows = {r["id"]: r for r in self.api.get("/api/runs").json()}
            mine = {rid: rows[rid] for rid in self.runs if rid in rows}
            waiting = [r for r in mine.values() if r["status"] in ACTIVE]
            for r in mine.values():
                if r["status"] in ("interrupted", "paused"):
                    self.call("resume", "POST", f"/api/runs/{r['id']}/resume", (200, 409))
            if not waiting and all(
                r["status"] not in ("interrupted", "paused") for r in mine.values()
            ):
                return
            if time.monotonic() > deadline:
                raise RuntimeError(f"runs still not finished after {SETTLE_TIMEOUT_S:g} s")
            time.sleep(0.5)


def _png(seed: int) -> bytes:
    img = np.random.default_rng(seed).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    return bytes(cv2.imencode(".png", img)[1])


def corrupt_media(drive: Path) -> dict[str, bytes]:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for i in range(24):
            data = _png(i) if i != 20 else b"\x89PNG\r\n\x1a\n" + bytes(range(256)) * 8
            zf.writestr(f"f{i:03d}.png", data)
    video = (drive / "query.mp4").read_bytes()
    return {
        "garbage-frame.zip": buf.getvalue(),
        "cut-in-half.mp4": video[: len(video) // 2],
        "noise.mp4": np.random.default_rng(0).integers(0, 256, 200_000, np.uint8).tobytes(),
    }


def verify(chaos: Chaos, data: Path) -> dict[str, Any]:
    """Check the stopped data folder, then recompute every finished run uninterrupted."""
    problems = catalogue_problems(data)
    rows = {r["id"]: r for r in chaos.api.get("/api/runs").json()}
    finished = [rid for rid in chaos.runs if rows.get(rid, {}).get("status") == "done"]
    lost = [
        f"{rid} ({chaos.runs[rid].get('kind', 'visual')}): "
        + (f"{rows[rid]['status']}, {rows[rid]['error']}" if rid in rows else "not catalogued")
        for rid in chaos.runs
        if rows.get(rid, {}).get("status") != "done"
    ]
    for rid in finished:
        try:
            with RunStore.open(data / "runs" / rid / "store") as st:
                st.check(expected_steps=rows[rid]["steps"], finished=True)
        except Exception as exc:  # a damaged store is a corrupt result
            problems.append(f"run {rid}: {exc}")
    names = {s["name"] for s in chaos.api.get("/api/sources").json()}
    problems += [f"corrupt upload {n} catalogued" for n in chaos.corrupt if n in names]
    if KILLED_UPLOAD in names:
        problems.append(f"the upload killed midway ({KILLED_UPLOAD}) was catalogued")
    differ = []
    for rid in finished:
        body = {k: v for k, v in chaos.runs[rid].items() if k not in ("delay_s", "start_paused")}
        r = chaos.api.post("/api/runs", json=body)
        ref = r.json()["id"]
        while (got := chaos.api.get(f"/api/runs/{ref}").json())["status"] not in FINAL:
            time.sleep(0.2)
        if got["status"] != "done":
            differ.append(f"{rid}: the recompute {ref} is {got['status']}")
            continue
        for name in (f"store/{DATA_NAME}", "trajectory.tum"):  # both kinds write both
            a = (data / "runs" / rid / name).read_bytes()
            b = (data / "runs" / ref / name).read_bytes()
            if a != b:
                differ.append(f"{rid}: {name} differs from the uninterrupted {ref}")
    resumed = sum(1 for rid in finished if rid in chaos.interrupted_once)
    return {
        "problems": problems,
        "finished": finished,
        "lost": lost,
        "differ": differ,
        "resumed": resumed,
    }


def table(
    chaos: Chaos, result: dict[str, Any], seconds: float, kills: int, chaos_s: float, load: str
) -> list[str]:
    ops = sum(chaos.ops.values())
    by_op = ", ".join(f"{k} {v}" for k, v in sorted(chaos.ops.items()))
    codes = ", ".join(f"{k}: {v}" for k, v in sorted(chaos.statuses.items()))
    five = sum(v for k, v in chaos.statuses.items() if k >= 500)
    bad = len(result["lost"]) + len(result["differ"])
    kinds = Counter(body.get("kind", "visual") for body in chaos.runs.values())
    return [
        f"Produced by `python bench/chaos.py --seconds {seconds:g} --kills {kills} --readme FILE` "
        f"(one client; {chaos_s:.0f} s of chaos; load average {load} at the start).",
        "",
        "| what | count |",
        "|---|---:|",
        f"| operations ({by_op}) | {ops} |",
        f"| answers by status ({codes}) | {sum(chaos.statuses.values())} |",
        f"| kill -9 of the server | {chaos.kills['server']} |",
        f"| kill -9 of a run's worker process | {chaos.kills['run worker']} |",
        f"| kill -9 of the server in the middle of an upload | {chaos.kills['server mid-upload']} |",
        f"| restarts of the server | {chaos.restarts} |",
        f"| 5xx answers | {five} |",
        f"| transport errors and unexpected answers | {len(chaos.errors) - five} |",
        f"| corrupt uploads refused (422) / tried | {chaos.corrupt_refused} / {chaos.ops['upload corrupt']} |",
        f"| runs started (visual / PF-SLAM) | {len(chaos.runs)} ({kinds['visual']} / {kinds['slam']}) |",
        f"| of them interrupted at least once (kill or cancel), resumed to the end | {result['resumed']} |",
        f"| runs finished, byte-identical to an uninterrupted recompute (`steps.dat`, `trajectory.tum`) | {len(result['finished']) - len(result['differ'])} / {len(result['finished'])} |",
        f"| lost or corrupt results | {bad} |",
        f"| half-written or inconsistent things in the data folder | {len(result['problems'])} |",
    ]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=180.0, help="length of the chaos phase")
    ap.add_argument("--kills", type=int, default=24, help="go on until this many kills")
    ap.add_argument(
        "--max-seconds", type=float, default=1200.0, help="give up on --kills after this long"
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--readme", help="write the table between its bench-chaos markers")
    args = ap.parse_args()
    load = " / ".join(f"{x:.2f}" for x in os.getloadavg())
    with tempfile.TemporaryDirectory(prefix="vizloc-chaos-") as tmp:
        work = Path(tmp)
        print("generating a drive…", file=sys.stderr)
        generate_drive(
            work / "drive", SynthConfig(duration_s=20, fps=8, width_px=128, height_px=96)
        )
        poses = loop_poses(120)
        write_carmen(work / LOG_NAME, poses, simulate(poses, box_room(), n_beams=180))
        env = {"VIZLOC_CHECKPOINT_EVERY": "10", "VIZLOC_CHECKPOINT_MIN_S": "0"}
        srv = ServerProcess(work / "data", env).start()
        chaos = Chaos(srv, work / "drive", corrupt_media(work / "drive"), args.seed)
        try:
            return _run(chaos, args, load, work)
        finally:
            chaos.api.close()
            srv.stop()


def _note_interrupted(chaos: Chaos) -> None:
    try:
        rows = chaos.api.get("/api/runs").json()
    except httpx.TransportError:
        return
    for r in rows:
        if r["id"] in chaos.runs and r["status"] == "interrupted":
            chaos.interrupted_once.add(r["id"])


def _run(chaos: Chaos, args: argparse.Namespace, load: str, work: Path) -> int:
    sid = chaos.upload_good("map.mp4")
    qid = chaos.upload_good("query.mp4")
    assert sid is not None and qid is not None, chaos.errors
    log = chaos.upload_raw("upload", LOG_NAME, (work / LOG_NAME).read_bytes(), (201,))
    mid = chaos.build(sid)
    assert mid is not None and log is not None and log.status_code == 201, chaos.errors
    while chaos.api.get(f"/api/maps/{mid}").json()["status"] != "done":
        time.sleep(0.2)
    chaos.base = {"map_source": sid, "query": qid, "map": mid, "log": log.json()["id"]}
    ops: list[tuple[int, Callable[[], Any]]] = [
        (4, lambda: chaos.extra_sources.append(s) if (s := chaos.upload_good()) else None),
        (4, chaos.upload_corrupt),
        (3, lambda: chaos.build(chaos.rng.choice([sid, *chaos.extra_sources]))),
        (3, chaos.upload_build_delete),
        (3, chaos.delete_source),
        (12, chaos.start_run),
        (25, chaos.control),
        (25, chaos.read),
    ]
    weights = [w for w, _ in ops]
    started = time.monotonic()
    gap = args.seconds / max(args.kills, 1)
    next_kill = started + chaos.rng.uniform(0.3, 1.7) * gap
    print(f"chaos for {args.seconds:g} s (and {args.kills} kills)…", file=sys.stderr)
    while time.monotonic() - started < args.seconds or sum(chaos.kills.values()) < args.kills:
        if time.monotonic() - started > args.max_seconds:
            chaos.errors.append(f"fewer than {args.kills} kills within --max-seconds")
            break
        if time.monotonic() >= next_kill:
            _note_interrupted(chaos)
            if (roll := chaos.rng.random()) < 0.15:
                chaos.kill_mid_upload()
            elif roll < 0.55 or not chaos.kill_worker():
                chaos.kill_server()
            next_kill = time.monotonic() + chaos.rng.uniform(0.3, 1.7) * gap
            _note_interrupted(chaos)
            continue
        chaos.rng.choices([f for _, f in ops], weights)[0]()
        if chaos.ops.total() % 50 == 0:
            _note_interrupted(chaos)
    _note_interrupted(chaos)
    chaos_s = time.monotonic() - started
    print(f"settling: resuming every interrupted run… ({chaos_s:.0f} s of chaos)", file=sys.stderr)
    chaos.settle()
    chaos.srv.stop()  # the data folder is checked with no server on it
    problems_stopped = catalogue_problems(work / "data")
    chaos.restart()
    chaos.restarts -= 1  # a restart for the check, not a fault
    print("verifying: every finished run against an uninterrupted recompute…", file=sys.stderr)
    result = verify(chaos, work / "data")
    result["problems"] = sorted(set(result["problems"]) | set(problems_stopped))
    lines = table(chaos, result, args.seconds, args.kills, chaos_s, load)
    emit(lines, args.readme, "bench-chaos")
    for line in (
        chaos.errors[:20] + result["problems"][:20] + result["lost"][:20] + result["differ"][:20]
    ):
        print("  ", line, file=sys.stderr)
    bad = chaos.errors or result["problems"] or result["lost"] or result["differ"]
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
