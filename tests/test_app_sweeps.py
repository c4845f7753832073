"""Sweeps in the dashboard (a real server, a real local Ray): ``POST /api/sweeps`` with the spec
of ``vizloc sweep`` naming the dashboard's own map and query by id and a drive of the datasets
folder by path; live progress; every trial a catalogued run that the run and compare routes
serve, the same bytes as the library's trial; a bad spec is a 422 naming the key before
anything is made; a cancelled sweep stops."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from helpers import map_and_query, poll, upload

from app.settings import Settings
from app.testing import LiveServer
from vizloc.route.engine import LocalizeConfig
from vizloc.route.filter import RouteFilterConfig
from vizloc.route.run import run_localization
from vizloc.slam.room import box_room, loop_poses, simulate, write_carmen
from vizloc.synth.drive import SynthConfig, generate_drive


@pytest.fixture(scope="module")
def datasets(route_folders: tuple[Path, Path]) -> Iterator[Path]:
    """The datasets folder of this module's server: the generated route's ``ref`` and
    ``query`` image folders."""
    root = route_folders[0].parent
    mp = pytest.MonkeyPatch()
    mp.setenv("VIZLOC_DATASETS", str(root))
    yield root
    mp.undo()


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory, datasets: Path) -> Iterator[LiveServer]:
    settings = Settings(data_dir=tmp_path_factory.mktemp("sweep-web"), viser=False)
    with LiveServer(settings.model_copy(update={"sweep_workers": 2})) as s:
        yield s


@pytest.fixture(scope="module")
def drive_ids(api: httpx.Client, tmp_path_factory: pytest.TempPathFactory) -> tuple[str, str]:
    drive = tmp_path_factory.mktemp("sweep-drive")
    generate_drive(drive, SynthConfig(duration_s=6, fps=8, width_px=128, height_px=96))
    return map_and_query(api, drive, keyframe_spacing_m=2.0)


def spec_toml(map_id: str, query_id: str) -> str:
    return f"""
seeds = [0, 1]

[[case]]
name = "synth"
map_id = "{map_id}"
query_id = "{query_id}"
truth = "track"
tolerance = 3.0

[[case]]
name = "places"
map_source = "ref"
map = {{ spacing_m = 2.0, keyframe_spacing_m = 2.0 }}
query = "query"
truth = "index"
tolerance = 2

[base]
"filter.n_particles" = 200

[grid]
"filter.likelihood_lambda" = [0.3, 0.6]

[goal]
metric = "fraction_within_tolerance"
at_least = 0.5
"""


def _counts(api: httpx.Client) -> tuple[int, int, int, int]:
    return tuple(len(api.get(f"/api/{r}").json()) for r in ("sweeps", "runs", "maps", "sources"))  # type: ignore[return-value]


def test_a_bad_spec_is_a_422_naming_the_key_and_makes_nothing(
    api: httpx.Client, drive_ids: tuple[str, str], datasets: Path
) -> None:
    map_id, query_id = drive_ids
    good = spec_toml(map_id, query_id)
    before = _counts(api)
    bad = {
        "seedz = [0]\n" + good: "seedz",
        good.replace('"filter.likelihood_lambda"', '"filter.likelihod_lambda"'): (
            "filter.likelihod_lambda"
        ),
        good.replace("[0.3, 0.6]", "[]"): "grid.filter.likelihood_lambda",
        good.replace(f'map_id = "{map_id}"', 'map_id = "map-nope"'): "case[0].map_id",
        good.replace(f'query_id = "{query_id}"', 'query_id = "src-nope"'): "case[0].query_id",
        good.replace('query = "query"', 'query = "no-such-drive"'): "case[1].query",
        good.replace('query = "query"', 'query = "/etc"'): "case[1].query",
        good.replace('query = "query"', 'query = "../route0"'): "case[1].query",
        good.replace("tolerance = 2\n", "tolerance = 2\ncolour = 1\n"): "case[1].colour",
        good.replace("[grid]", "[grid]\n[nothing]"): "nothing",
        "seeds = [0": "spec",
    }
    for text, key in bad.items():
        res = api.post("/api/sweeps", content=text, headers={"content-type": "application/toml"})
        assert res.status_code == 422, (key, res.text)
        assert res.json()["detail"].startswith(f"{key}:"), (key, res.json())
        assert str(datasets) not in res.json()["detail"]  # no server path
    res = api.post("/api/sweeps", json={"case": [{"name": "x", "query_id": query_id}]})
    assert res.status_code == 422 and res.json()["detail"].startswith("case[0]:"), res.text
    assert _counts(api) == before


def test_a_sweep_runs_its_trials_as_catalogued_runs_with_live_progress(
    server: LiveServer, api: httpx.Client, drive_ids: tuple[str, str], datasets: Path
) -> None:
    map_id, query_id = drive_ids
    res = api.post(
        "/api/sweeps", params={"name": "lambda"}, content=spec_toml(map_id, query_id),
        headers={"content-type": "application/toml"},
    )  # fmt: skip
    assert res.status_code == 202, res.text
    sweep = res.json()
    assert sweep["total"] == 8 and sweep["name"] == "lambda"
    assert sweep["keys"] == ["filter.likelihood_lambda"] and sweep["cases"] == ["synth", "places"]
    assert len(sweep["trials"]) == 8 and {t["status"] for t in sweep["trials"]} <= {
        "queued",
        "running",
    }
    seen: set[tuple[int, int]] = set()

    def finished(body: dict[str, Any]) -> bool:
        seen.add((body["done"], body["running"]))
        return body["status"] in ("done", "failed")

    sweep = poll(api, f"/api/sweeps/{sweep['id']}", finished, timeout_s=600)
    assert sweep["status"] == "done", sweep
    assert sweep["done"] == 8 and sweep["failed"] == 0, sweep["trials"]
    assert any(0 < done < 8 for done, _ in seen), seen  # progress seen on the way
    assert max(running for _, running in seen) <= 2  # VIZLOC_SWEEP_WORKERS
    assert "fraction_within_tolerance" in sweep["metrics"]
    assert [s["id"] for s in api.get("/api/sweeps").json()] == [sweep["id"]]
    trials = {t["trial"]: t for t in sweep["trials"]}
    assert set(trials) == {
        f"{c}-p{p:03d}-s{s}" for c in ("synth", "places") for p in (0, 1) for s in (0, 1)
    }
    for t in trials.values():  # every trial is an ordinary run of the catalogue
        run = api.get(f"/api/runs/{t['run_id']}").json()
        assert run["status"] == "done" and run["steps"] == t["steps"] == t["total"] > 0
        assert run["metrics"]["frames"] == t["steps"]
        assert t["worst_step"] is not None and 0 <= t["worst_step"] < t["steps"]
        series = api.get(f"/api/runs/{t['run_id']}/series").json()
        pairs = list(zip(series["error"], series["converged"], strict=True))
        sure = [abs(e) for e, c in pairs if e is not None and c]  # said localized
        errors = sure or [abs(e) for e, _ in pairs if e is not None]
        assert abs(series["error"][t["worst_step"]]) == max(errors)  # the most wrong
        step = api.get(f"/api/runs/{t['run_id']}/steps/{t['worst_step']}")
        assert step.status_code == 200
    a, b = trials["places-p000-s0"], trials["places-p001-s0"]
    assert a["params"] == {"filter.likelihood_lambda": 0.3}
    cmp = api.get("/api/compare", params={"runs": f"{a['run_id']},{b['run_id']}"})
    assert cmp.status_code == 200, cmp.text
    assert cmp.json()["differing"] == ["filter.likelihood_lambda"]
    # the same trial as `vizloc localize` makes it: the same bytes
    row = api.get(f"/api/runs/{b['run_id']}").json()
    assert row["config"]["trial"] == "places-p001-s0" and row["map_id"] is not None
    data_dir = Path(server.settings.data_dir)
    cfg = LocalizeConfig(filter=RouteFilterConfig(n_particles=200, likelihood_lambda=0.6))
    ref_run = data_dir.parent / f"localize-{b['run_id']}"
    query = datasets / "query"
    run_localization(data_dir / "maps" / row["map_id"], query, ref_run, cfg, "index", 2.0, seed=0)
    for name in ("trajectory.tum", "store/steps.dat"):
        assert (data_dir / "runs" / b["run_id"] / name).read_bytes() == (
            ref_run / name
        ).read_bytes()


def test_a_sweep_maps_a_source_by_id_and_runs_slam_logs_by_id(
    api: httpx.Client, drive_ids: tuple[str, str], tmp_path: Path
) -> None:
    map_id, query_id = drive_ids
    map_source = api.get(f"/api/maps/{map_id}").json()["source_id"]
    visual = {
        "case": [{"name": "mapped", "map_source_id": map_source, "map": {"keyframe_spacing_m": 3.0},
                  "query_id": query_id, "truth": "track", "tolerance": 3.0}],
        "base": {"filter.n_particles": 100},
    }  # fmt: skip
    poses = loop_poses(30)
    log = write_carmen(tmp_path / "room-corrected.log.gz", poses, simulate(poses, box_room(), 90))
    slam_source = upload(api, log)
    assert slam_source["kind"] == "slam"
    slam = {
        "seeds": [0, 1],
        "case": [{"name": "room", "log_id": slam_source["id"], "odometry_noise": [0.02, 0.01]}],
        "base": {"n_particles": 8, "grid": {"initial_size_m": 12.0, "free_ray_max_m": 12.0}},
    }
    maps_before = len(api.get("/api/maps").json())
    ids = [api.post("/api/sweeps", json=body).json()["id"] for body in (visual, slam)]
    for sid in ids:
        body = poll(api, f"/api/sweeps/{sid}", lambda b: b["status"] not in ("queued", "running"),
                    timeout_s=600)  # fmt: skip
        assert body["status"] == "done" and body["failed"] == 0, body
    maps = api.get("/api/maps").json()
    assert len(maps) == maps_before + 1  # the visual case's map, catalogued like any
    built = next(m for m in maps if m["config"].get("sweep") == ids[0])
    assert built["status"] == "done" and built["source_id"] == map_source
    t = api.get(f"/api/sweeps/{ids[0]}").json()["trials"][0]
    assert api.get(f"/api/runs/{t['run_id']}").json()["map_id"] == built["id"]
    trials = api.get(f"/api/sweeps/{ids[1]}").json()["trials"]
    assert [x["trial"] for x in trials] == ["room-p000-s0", "room-p000-s1"]
    for x in trials:
        run = api.get(f"/api/runs/{x['run_id']}").json()
        assert run["kind"] == "slam" and run["steps"] == 30 and "ate_rmse_m" in x["metrics"]
        assert x["worst_step"] is not None
        assert api.get(f"/api/runs/{x['run_id']}/steps/{x['worst_step']}").status_code == 200


def _children() -> list[str]:
    """The command lines of this process's children."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            ppid = int(stat.read_text().rsplit(")", 1)[1].split()[1])
            if ppid == os.getpid():
                out.append((stat.parent / "cmdline").read_text().replace("\0", " "))
        except (OSError, ValueError, IndexError):
            continue  # ended meanwhile
    return out


def test_a_cancelled_sweep_stops_and_leaves_no_partial_run(
    server: LiveServer, api: httpx.Client, drive_ids: tuple[str, str]
) -> None:
    map_id, query_id = drive_ids
    data_dir = Path(server.settings.data_dir)
    grid = ", ".join(f"{0.2 + 0.05 * i:.2f}" for i in range(12))
    text = spec_toml(map_id, query_id).replace("[0.3, 0.6]", f"[{grid}]")
    sweep = api.post("/api/sweeps", content=text).json()
    poll(api, f"/api/sweeps/{sweep['id']}", lambda b: b["done"] >= 1, timeout_s=300)
    res = api.post(f"/api/sweeps/{sweep['id']}/cancel")
    assert res.status_code == 200, res.text
    body = poll(api, f"/api/sweeps/{sweep['id']}", lambda b: b["status"] != "running", 120)
    assert body["status"] == "cancelled"
    statuses = {t["status"] for t in body["trials"]}
    assert statuses <= {"done", "interrupted"} and "interrupted" in statuses
    assert body["done"] < body["total"] == 48
    again = api.post(f"/api/sweeps/{sweep['id']}/cancel")
    assert again.status_code == 409
    interrupted = [t for t in body["trials"] if t["status"] == "interrupted"]
    assert all(t["error"] == "the sweep was cancelled" for t in interrupted)
    # A trial stopped before its run folder was complete cannot be resumed on its own (a
    # trial that had made its store can: it goes on from its checkpoint like any run).
    unmade = [t for t in interrupted if not (data_dir / "runs" / t["run_id"] / "store").exists()]
    assert unmade, "every interrupted trial had started"
    left = unmade[0]
    res = api.post(f"/api/runs/{left['run_id']}/resume")
    assert res.status_code == 409 and sweep["id"] in res.json()["detail"]
    run = api.get(f"/api/runs/{left['run_id']}").json()
    assert run["sweep_id"] == sweep["id"] and run["trial"] == left["trial"]
    assert not list(data_dir.glob("runs/.*.partial"))  # no half-made run folder
    assert not [c for c in _children() if "child_iter" in c]  # the sweep's driver is gone
