"""schemathesis against the app's own OpenAPI schema, on a real uvicorn server (LiveServer).

A small seeded catalogue (a map source and a query source from the demo generator, a built map
and a finished run) lets generated requests reach real rows: a generated id is swapped for a
real one in about half the cases (path parameters and the ids in JSON bodies). Every response
must be documented (status code, content type, body schema) and none may be a 5xx; each
operation gets a bounded number of examples and every request a timeout, so it cannot hang.
New runs made by generated requests are capped to 400 particles without delay (the generator
would otherwise ask for a million particles at 10 s a step).
"""

from __future__ import annotations

import os
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
import schemathesis
from helpers import wait_status
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from schemathesis import GenerationMode

from app.settings import Settings
from app.testing import LiveServer
from vizloc.synth.drive import SynthConfig, generate_drive

MAX_EXAMPLES = int(os.environ.get("VIZLOC_SCHEMA_EXAMPLES", "20"))  # per operation
# "schema-valid data must be accepted" cannot hold for uploads and ids: a schema-valid body of
# random bytes is rightly 422 (not a video), so that one check is left out; all others run,
# including "schema-invalid data must be rejected".
EXCLUDED = [schemathesis.checks.positive_data_acceptance]
REQUEST_TIMEOUT_S = 30


@pytest.fixture(scope="module")
def seeded(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[LiveServer, dict]]:
    drive = tmp_path_factory.mktemp("drive")
    generate_drive(
        drive, SynthConfig(duration_s=6, fps=6, width_px=128, height_px=96, render_scale=0.5)
    )
    data = tmp_path_factory.mktemp("data")
    with (
        LiveServer(Settings(data_dir=data, viser=False, max_upload_mb=64)) as srv,
        httpx.Client(base_url=srv.url, timeout=60) as api,
    ):
        files = {
            "file": ("map.mp4", (drive / "map.mp4").read_bytes()),
            "track": ("map_track.csv", (drive / "map_track.csv").read_bytes()),
        }
        src = api.post("/api/sources", files=files)
        assert src.status_code == 201, src.text
        files = {
            "file": ("query.mp4", (drive / "query.mp4").read_bytes()),
            "track": ("query_track.csv", (drive / "query_track.csv").read_bytes()),
        }
        query = api.post("/api/sources", files=files)
        assert query.status_code == 201, query.text
        m = api.post("/api/maps", json={"source_id": src.json()["id"]})
        built = wait_status(api, f"/api/maps/{m.json()['id']}", "done")
        body = {"map_id": built["id"], "query_id": query.json()["id"], "n_particles": 300}
        r = api.post("/api/runs", json={**body, "truth": "track"})
        run = wait_status(api, f"/api/runs/{r.json()['id']}", "done")
        ids = {
            "source_id": src.json()["id"],
            "query_id": query.json()["id"],
            "map_id": built["id"],
            "run_id": run["id"],
            "k": 2,
        }
        yield srv, ids


def _real(value: Any, real: Any) -> Any:
    """The real id for about half of the generated values (chosen by the value's hash).

    Only a value of the real one's type is swapped: a negative case stays invalid.
    """
    if type(value) is not type(real):
        return value
    return real if zlib.crc32(repr(value).encode()) % 2 == 0 else value


def _aim(case: Any, ids: dict[str, Any]) -> None:
    """Point a generated case at the seeded rows half the time; keep new runs small."""
    params = case.path_parameters or {}
    for name in params:
        if name in ids:
            params[name] = _real(params[name], ids[name])
    if isinstance(case.body, dict):
        for name in ("source_id", "map_id", "query_id", "run_id"):
            if name in case.body:
                case.body[name] = _real(case.body[name], ids[name])
        if case.path == "/api/runs" and case.method.upper() == "POST":
            # only valid values are made cheaper: an invalid one must still be refused
            particles = case.body.get("n_particles")
            if type(particles) is int and 10 <= particles <= 1_000_000:
                case.body["n_particles"] = min(particles, 400)
            delay = case.body.get("delay_s")
            if type(delay) in (int, float) and 0 <= delay <= 10:
                case.body["delay_s"] = 0.0


def _strategies(op: Any) -> st.SearchStrategy[Any]:
    modes = [op.as_strategy(GenerationMode.POSITIVE)]
    if op.path_parameters or op.query or op.body:  # something to get wrong
        modes.append(op.as_strategy(GenerationMode.NEGATIVE))
    return st.one_of(modes)


def test_every_operation_answers_as_documented_and_never_5xx(
    seeded: tuple[LiveServer, dict],
) -> None:
    srv, ids = seeded
    schema = schemathesis.openapi.from_url(f"{srv.url}/openapi.json")
    failures: list[str] = []
    calls: dict[str, int] = {}
    for result in schema.get_all_operations():
        op = result.ok()
        label = f"{op.method.upper()} {op.path}"

        @given(case=_strategies(op))
        @settings(
            max_examples=MAX_EXAMPLES,
            deadline=None,
            database=None,
            suppress_health_check=list(HealthCheck),
        )
        def check(case: Any) -> None:
            _aim(case, ids)
            key = f"{case.method.upper()} {case.path}"
            calls[key] = calls.get(key, 0) + 1
            case.call_and_validate(timeout=REQUEST_TIMEOUT_S, excluded_checks=EXCLUDED)

        try:
            check()
        except (Exception, BaseExceptionGroup) as exc:  # report every operation's failures
            failures.append(f"{label}: {str(exc).strip()[:1500]}")
    # the evidence of a slow run (VIZLOC_SCHEMA_EXAMPLES=100): requests per operation
    print(f"schemathesis: {len(calls)} operations, {sum(calls.values())} requests, per operation:")
    for key, count in sorted(calls.items()):
        print(f"  {count:5d}  {key}")
    assert len(calls) >= 25 and min(calls.values()) >= 1, (calls, failures[:3])
    assert not failures, "\n\n".join(failures)


def test_every_route_documents_its_errors(seeded: tuple[LiveServer, dict]) -> None:
    srv, _ = seeded
    spec = httpx.get(f"{srv.url}/openapi.json").json()
    for path, ops in spec["paths"].items():
        for method, op in ops.items():
            codes = set(op["responses"])
            has_id = "{" in path
            assert not has_id or "404" in codes, (method, path, codes)
            if op.get("parameters") or op.get("requestBody"):
                assert "422" in codes, (method, path, codes)
            if op.get("requestBody", {}).get("content", {}).get("application/json"):
                assert "400" in codes, (method, path, codes)
            for code, resp in op["responses"].items():
                assert resp.get("description") not in (None, "", "Additional Response"), (
                    method,
                    path,
                    code,
                )


def test_upload_limits_are_in_the_schema(seeded: tuple[LiveServer, dict]) -> None:
    srv, _ = seeded
    spec = httpx.get(f"{srv.url}/openapi.json").json()
    upload = spec["paths"]["/api/sources"]["post"]["responses"]
    assert {"201", "413", "422", "507"} <= set(upload)
    track = spec["paths"]["/api/sources/{source_id}/track"]["put"]["responses"]
    assert {"200", "404", "413", "422", "507"} <= set(track)
    assert Path(srv.settings.data_dir).is_dir()
