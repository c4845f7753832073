"""``POST /api/runs`` takes the filter's parameters as a ``--config`` file does (a ``config``
object nested like LocalizeConfig), a query takes a truth table (``PUT /api/sources/{id}/truth``,
a ``frame,ref_frame`` CSV or VPR-Bench ``.npy``), and the series carry the localization state.
A real uvicorn server on a loopback port, a generated drive, no mocks."""

from __future__ import annotations

import functools
import io
import os
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from helpers import map_and_query, poll, shot, wait_status
from playwright.sync_api import Browser, expect

from app.settings import Settings
from app.testing import LiveServer
from vizloc.route.filter import STATES
from vizloc.synth.drive import SynthConfig, generate_drive

_wait = functools.partial(wait_status, timeout_s=90)


@pytest.fixture(scope="module")
def drive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("drive")
    generate_drive(
        out, SynthConfig(duration_s=6, fps=8, width_px=160, height_px=120, render_scale=0.5)
    )
    return out


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    with LiveServer(Settings(data_dir=tmp_path_factory.mktemp("data"), viser=False)) as srv:
        yield srv


@pytest.fixture(scope="module")
def ids(api: httpx.Client, drive: Path) -> dict[str, Any]:
    map_id, query_id = map_and_query(api, drive, keyframe_spacing_m=2.0)
    m = api.get(f"/api/maps/{map_id}").json()
    q = api.get(f"/api/sources/{query_id}").json()
    return {"map": map_id, "query": query_id, "frames": q["frames"], "keyframes": m["keyframes"]}


def _post(api: httpx.Client, ids: dict[str, Any], **fields: Any) -> httpx.Response:
    body = {"map_id": ids["map"], "query_id": ids["query"], "n_particles": 60, **fields}
    return api.post("/api/runs", json=body)


def _config(api: httpx.Client, url: str) -> dict[str, Any]:
    """The run's configuration by dotted key, once its store is open (409 before)."""
    return dict(poll(api, f"{url}/config", lambda b: "config" in b)["config"])


def _csv(rows: list[tuple[Any, Any]]) -> bytes:
    return ("frame,ref_frame\n" + "".join(f"{a},{b}\n" for a, b in rows)).encode()


def _put_truth(api: httpx.Client, ids: dict[str, Any], name: str, body: bytes) -> httpx.Response:
    return api.put(f"/api/sources/{ids['query']}/truth", params={"filename": name}, content=body)


def test_the_config_object_sets_the_filter_as_a_config_file_does(
    api: httpx.Client, ids: dict[str, Any]
) -> None:
    config = {"filter": {"likelihood_lambda": 0.45, "n_particles": 50}, "stride": 2}
    run = _post(api, ids, config=config, start_paused=True)
    assert run.status_code == 202, run.text
    url = f"/api/runs/{run.json()['id']}"
    # the flat field given (n_particles 60) overrides the object's, as an option a file's
    _wait(api, url, "paused")
    got = _config(api, url)
    assert got["filter.likelihood_lambda"] == 0.45
    assert got["filter.n_particles"] == 60 and got["stride"] == 2
    assert api.get(url).json()["total"] == len(range(0, ids["frames"], 2))
    assert api.post(f"{url}/step").json()["steps"] == 1
    assert api.get(f"{url}/steps/0").json()["n_particles"] == 60
    api.post(f"{url}/cancel")
    _wait(api, url, "interrupted")
    # dotted keys, as a sweep or a fork names them; without a flat particle count, the object's
    body = {"map_id": ids["map"], "query_id": ids["query"], "start_paused": True}
    run2 = api.post("/api/runs", json={**body, "config": {"filter.n_particles": 40}})
    assert run2.status_code == 202, run2.text
    url2 = f"/api/runs/{run2.json()['id']}"
    _wait(api, url2, "paused")
    assert _config(api, url2)["filter.n_particles"] == 40
    api.post(f"{url2}/cancel")
    _wait(api, url2, "interrupted")


@pytest.mark.parametrize(
    ("config", "named"),
    [
        ({"filter": {"likelihod_lambda": 0.3}}, "config.filter.likelihod_lambda: unknown key"),
        ({"filter": {"likelihood_lambda": "high"}}, "config.filter.likelihood_lambda: expected"),
        ({"filter": {"n_particles": 3}}, "n_particles: must be in [10, 1e6]"),
        ({"filter": 3}, "config.filter: expected a table"),
        ({"scorer": "sift"}, "scorer: unknown scorer 'sift'"),
        ({"start": 5, "stop": 3}, "config.stop: 3 must be greater than start (5)"),
        ({"start": 10_000}, "config.start: 10000 is beyond the query's"),
        ({"query_scale": 3}, "query_scale: must be in [0.5, 2]"),
        ({"scorer": "patch-sad", "query_scale": 0.9}, "query_scale: the patch-sad scorer"),
        ({"query_aspect": "zoom"}, "query_aspect: must be one of fit, stretch"),
    ],
)
def test_a_wrong_parameter_is_422_naming_it_and_starts_nothing(
    api: httpx.Client, ids: dict[str, Any], config: dict[str, Any], named: str
) -> None:
    body = {"map_id": ids["map"], "query_id": ids["query"], "config": config}
    before = len(api.get("/api/runs").json())
    res = api.post("/api/runs", json=body)
    assert res.status_code == 422, res.text
    assert named in res.json()["detail"]
    assert len(api.get("/api/runs").json()) == before


def test_a_bad_truth_table_is_422_naming_the_line_and_keeps_none(
    api: httpx.Client, ids: dict[str, Any]
) -> None:
    n = ids["frames"]
    cases = [
        (b"frame,ref\n0,1\n", "truth.csv:1: missing column(s) ref_frame"),
        (_csv([(0, 1), (1, "x")]), "truth.csv:3: ref_frame 'x' is not an integer"),
        (_csv([(0, 1), (0, 2)]), "truth.csv:3: frame 0 is listed twice"),
        (_csv([(0, 1), (n, 2)]), f"truth.csv:3: frame {n} is outside the query [0, {n})"),
    ]
    for body, named in cases:
        res = _put_truth(api, ids, "truth.csv", body)
        assert res.status_code == 422, res.text
        assert named in res.json()["detail"]
    assert _put_truth(api, ids, "truth.txt", b"frame,ref_frame\n").status_code == 422
    assert api.get(f"/api/sources/{ids['query']}").json()["truth_table"] is None
    # an .npy whose pickle names anything but numpy's arrays is refused, and runs nothing
    evil = np.empty(1, dtype=object)
    evil[0] = _Evil()
    buf = io.BytesIO()
    np.save(buf, evil, allow_pickle=True)
    res = _put_truth(api, ids, "ground_truth_new.npy", buf.getvalue())
    assert res.status_code == 422 and "only numpy arrays are read" in res.json()["detail"]
    # a run asking for the table before one is uploaded
    res = _post(api, ids, truth="table")
    assert res.status_code == 422 and "has no truth table" in res.json()["detail"]


class _Evil:
    def __reduce__(self) -> tuple[Any, tuple[str]]:
        return (os.system, ("exit 3",))


def test_a_truth_table_gives_the_error_in_frames_and_the_series_the_state(
    api: httpx.Client, ids: dict[str, Any]
) -> None:
    n, kf = ids["frames"], ids["keyframes"]
    # a reference frame beyond the map is found when the run starts (the map is known then)
    res = _put_truth(api, ids, "t.csv", _csv([(i, 10 * n + i) for i in range(n)]))
    assert res.status_code == 200 and res.json()["truth_table"] == "truth.csv"
    bad = _post(api, ids, truth="table")
    assert bad.status_code == 422 and "truth: truth.csv:2: ref_frame" in bad.json()["detail"]
    # VPR-Bench's format: rows [query index, [correct reference frames]]
    ref = [min(i, 2 * (kf - 1)) for i in range(n)]
    rows = np.empty((n, 2), dtype=object)
    for i in range(n):
        rows[i, 0], rows[i, 1] = i, [ref[i], ref[i] + 1]
    buf = io.BytesIO()
    np.save(buf, rows, allow_pickle=True)
    res = _put_truth(api, ids, "ground_truth_new.npy", buf.getvalue())
    assert res.status_code == 200 and res.json()["truth_table"] == "truth.npy"
    # the CSV of the same truth replaces it
    res = _put_truth(api, ids, "truth.csv", _csv(list(enumerate(ref))))
    assert res.status_code == 200 and res.json()["truth_table"] == "truth.csv"
    run = _post(api, ids, truth="table", tolerance=3.0)
    assert run.status_code == 202, run.text
    done = _wait(api, f"/api/runs/{run.json()['id']}", ("done",))
    assert done["metrics"]["error_unit"] == "frames"
    step = api.get(f"/api/runs/{done['id']}/steps/{n - 1}", params={"particles": False}).json()
    assert step["truth_frame"] == ref[n - 1]
    assert step["error"] == pytest.approx(abs(step["estimate_frame"] - ref[n - 1]), abs=1e-6)
    series = api.get(f"/api/runs/{done['id']}/series").json()
    assert len(series["localization"]) == series["steps"] == n
    assert set(series["localization"]) <= set(STATES)
    # converged is true exactly when the state is localized
    assert series["converged"] == [s == "localized" for s in series["localization"]]
    assert series["error"][n - 1] == pytest.approx(step["error"], abs=1e-6)


def test_the_run_form_sends_the_parameters_and_the_truth_table(
    server: LiveServer, api: httpx.Client, ids: dict[str, Any], browser: Browser, tmp_path: Path
) -> None:
    page = browser.new_page(viewport={"width": 1400, "height": 900})
    try:
        page.goto(server.url + "/")
        page.wait_for_selector(
            f"#run-form [name=map_id] option[value={ids['map']}]", state="attached"
        )
        page.select_option("#run-form [name=map_id]", ids["map"])
        page.select_option("#run-form [name=query_id]", ids["query"])
        # a wrong key: the server's reason shows beside the form, nothing starts
        page.fill("#run-config", '{"filter": {"likelihod_lambda": 0.4}}')
        page.click("#run-form button[type=submit]")
        expect(page.locator("#run-msg")).to_contain_text("config.filter.likelihod_lambda")
        page.fill("#run-config", "{filter: 1}")
        page.click("#run-form button[type=submit]")
        expect(page.locator("#run-msg")).to_contain_text("parameters: not JSON")
        # the parameters and a truth table of the query, then the player
        table = tmp_path / "drive_truth.csv"
        table.write_bytes(
            _csv([(i, min(i, 2 * (ids["keyframes"] - 1))) for i in range(ids["frames"])])
        )
        page.set_input_files("#truth-file", str(table))
        page.select_option("#run-form [name=truth]", "table")
        page.fill("#run-form [name=particles]", "80")
        page.fill("#run-form [name=query_scale]", "0.95")
        page.fill("#run-config", '{"filter": {"likelihood_lambda": 0.35}, "stride": 2}')
        shot(page, "run-form-config.png")
        page.click("#run-form button[type=submit]")
        page.wait_for_url(re.compile(r"/run\.html\?run=run-"))
        run_id = page.url.split("run=")[1].split("&")[0]
        run = wait_status(api, f"/api/runs/{run_id}", "done")
        assert run["truth"] == "table" and run["total"] == len(range(0, ids["frames"], 2))
        got = _config(api, f"/api/runs/{run_id}")
        assert got["filter.likelihood_lambda"] == 0.35 and got["filter.n_particles"] == 80
        assert got["query_scale"] == 0.95  # the camera scale field goes with the parameters
        assert api.get(f"/api/sources/{ids['query']}").json()["truth_table"] == "truth.csv"
        assert run["metrics"]["error_unit"] == "frames"
    finally:
        page.close()
