"""Debian Chromium as the victim's browser: a page of another origin cannot make the dashboard
do anything, and a DNS-rebinding name is refused.

Two real dashboards on 127.0.0.1: one on loopback without a token (the default: any page the
user visits could aim at it) and one with a token, whose cookie the browser holds after
opening the printed ``?token=`` link. The attacker's page is served by a plain HTTP server on
loopback under two origins: ``http://127.0.0.1:<other port>`` (the same *site* as the
dashboard, so even its ``SameSite=Strict`` cookie travels) and ``http://attacker.example:<port>``
(another site; Chromium's ``--host-resolver-rules`` maps the name to 127.0.0.1, nothing leaves
the machine). From both it tries every way a page can reach another origin: ``fetch`` in
``no-cors`` mode with credentials (cancel, a ``text/plain`` raw upload, the scene), a form
POST into an iframe, CORS reads, WebSockets to ``/viser`` and ``/api/runs/{id}/live``, an image
and a ``?token=`` URL. Afterwards the run is still paused, nothing was uploaded, no socket
opened and nothing was read. The same script run from the dashboard's own origin does cancel
its run (so the attempts are real ones).

Rebinding: ``rebind.example`` mapped to 127.0.0.1 reaches the dashboard's port with
``Host: rebind.example:<port>``: the page, the API and the socket are 400 before any route.
"""

from __future__ import annotations

import http.server
import logging
import threading
from collections.abc import Iterator
from typing import Any

import httpx
import pytest
from helpers import (
    ARTIFACTS,
    CHROMIUM,
    FLAGS,
    map_and_query,
    non_background_fraction,
    settled,
    wait_status,
)
from playwright.sync_api import Browser, sync_playwright

from app.settings import Settings
from app.testing import LiveServer, free_port
from vizloc.synth.drive import SynthConfig, generate_drive

TOKEN = "security-token-0123456789abcdef"
BEARER = {"Authorization": f"Bearer {TOKEN}"}

# The attacker's script: every attempt, each result recorded as text (never throws).
ATTACK = """
async (target) => {
  const out = {};
  const wsTarget = target.base.replace("http://", "ws://");
  const note = (k, v) => { out[k] = String(v); };
  const attempt = async (k, f) => { try { note(k, await f()); } catch (e) { note(k, "error " + e.name); } };
  const opts = (method, body, type) => ({ method, mode: "no-cors", credentials: "include",
    body, headers: type ? { "Content-Type": type } : undefined });
  await attempt("cancel", async () => (await fetch(`${target.base}/api/runs/${target.run}/cancel`, opts("POST"))).type);
  await attempt("upload", async () => (await fetch(`${target.base}/api/sources?filename=x.mp4`, opts("POST", "garbage", "text/plain"))).type);
  await attempt("scene", async () => (await fetch(`${target.base}/api/views/view-000000000000/run`, { method: "PUT", credentials: "include", body: JSON.stringify({run_id: target.run, step: 0}) })).status);
  await attempt("delete", async () => (await fetch(`${target.base}/api/sources/${target.source}`, { method: "DELETE", credentials: "include" })).status);
  await attempt("token_post", async () => (await fetch(`${target.base}/api/runs/${target.run}/cancel?token=${target.guess}`, opts("POST"))).type);
  await attempt("read", async () => (await (await fetch(`${target.base}/api/runs`, { credentials: "include" })).text()).slice(0, 40));
  await attempt("read_recording", async () => (await fetch(`${target.base}/api/runs/${target.run}/recording.viser`, { credentials: "include" })).status);
  for (const [k, path] of [["ws_viser", "/viser"], ["ws_live", `/api/runs/${target.run}/live?start=0`]]) {
    note(k, await new Promise((resolve) => {
      const ws = new WebSocket(wsTarget + path);
      ws.onopen = () => { ws.close(); resolve("open"); };
      ws.onerror = () => resolve("refused");
      setTimeout(() => resolve("timeout"), 5000);
    }));
  }
  note("image", await new Promise((resolve) => {
    const img = new Image();
    img.onload = () => resolve("loaded");
    img.onerror = () => resolve("blocked");
    img.src = `${target.base}/api/sources/${target.source}/frames/0.jpg`;
  }));
  // a form POST navigates an iframe: no CORS, no preflight, cookies of a top-level-like request
  note("form", await new Promise((resolve) => {
    const frame = document.createElement("iframe");
    frame.name = "sink"; document.body.appendChild(frame);
    const form = document.createElement("form");
    form.method = "POST"; form.action = `${target.base}/api/runs/${target.run}/cancel`;
    form.target = "sink"; form.enctype = "text/plain";
    document.body.appendChild(form);
    frame.onload = () => resolve("submitted");
    form.submit();
    setTimeout(() => resolve("timeout"), 5000);
  }));
  return out;
}
"""


class _AttackerPage(http.server.BaseHTTPRequestHandler):
    def do_GET(self) -> None:
        body = b"<!doctype html><title>attacker</title><h1>cute cats</h1>"
        self.send_response(200)
        self.send_header("Content-Type", "text/html")
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, *args: Any) -> None:
        pass


@pytest.fixture(scope="module")
def attacker() -> Iterator[int]:
    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _AttackerPage)
    thread = threading.Thread(target=httpd.serve_forever, daemon=True)
    thread.start()
    yield httpd.server_address[1]
    httpd.shutdown()
    httpd.server_close()


class _AccessLog(logging.Handler):
    """uvicorn's access log lines as ``(method, path, status)``: what reached the server."""

    def __init__(self) -> None:
        super().__init__(logging.INFO)
        self.lines: list[tuple[str, str, int]] = []

    def emit(self, record: logging.LogRecord) -> None:
        if isinstance(record.args, tuple) and len(record.args) == 5:
            _, method, path, _, status = record.args
            self.lines.append((str(method), str(path), int(status)))  # type: ignore[call-overload]


@pytest.fixture()
def access() -> Iterator[list[tuple[str, str, int]]]:
    log = logging.getLogger("uvicorn.access")
    handler, level = _AccessLog(), log.level
    log.setLevel(logging.INFO)
    log.addHandler(handler)
    yield handler.lines
    log.removeHandler(handler)
    log.setLevel(level)


@pytest.fixture(scope="module")
def chromium() -> Iterator[Browser]:
    """Chromium resolving the two test names to loopback (nothing leaves the machine)."""
    rules = "--host-resolver-rules=MAP attacker.example 127.0.0.1, MAP rebind.example 127.0.0.1"
    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=CHROMIUM, args=[*FLAGS, rules], headless=True)
        yield b
        b.close()


@pytest.fixture(scope="module")
def drive(tmp_path_factory: pytest.TempPathFactory) -> Any:
    folder = tmp_path_factory.mktemp("security-drive")
    generate_drive(folder, SynthConfig(duration_s=6, fps=8, width_px=160, height_px=120))
    return folder


@pytest.fixture(scope="module", params=["loopback-no-token", "token-cookie"])
def dashboard(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory, drive: Any
) -> Iterator[tuple[LiveServer, dict[str, str], str, str]]:
    """A server, its auth headers, a built map and a query source."""
    token = TOKEN if request.param == "token-cookie" else None
    data = tmp_path_factory.mktemp(f"security-{request.param}")
    with LiveServer(Settings(data_dir=data, viser_port=free_port(), token=token)) as srv:
        headers = BEARER if token else {}
        with httpx.Client(base_url=srv.url, timeout=60, headers=headers) as api:
            map_id, query_id = map_and_query(api, drive, keyframe_spacing_m=2.0)
        yield srv, headers, map_id, query_id


def _paused_run(srv: LiveServer, headers: dict[str, str], map_id: str, query_id: str) -> str:
    with httpx.Client(base_url=srv.url, timeout=60, headers=headers) as api:
        body = {"map_id": map_id, "query_id": query_id, "n_particles": 200, "start_paused": True}
        res = api.post("/api/runs", json=body)
        assert res.status_code == 202, res.text
        wait_status(api, f"/api/runs/{res.json()['id']}", "paused")
        return str(res.json()["id"])


def test_a_page_of_another_origin_cannot_make_the_dashboard_do_anything(
    dashboard: tuple[LiveServer, dict[str, str], str, str],
    attacker: int,
    chromium: Browser,
    access: list[tuple[str, str, int]],
) -> None:
    srv, headers, map_id, query_id = dashboard
    api = httpx.Client(base_url=srv.url, timeout=60, headers=headers)
    before = api.get("/api/sources").json()
    context = chromium.new_context()
    try:
        page = context.new_page()
        if headers:  # the victim opened the printed link: the browser holds the token cookie
            response = page.goto(f"{srv.url}/?token={TOKEN}")
            assert response is not None and response.status == 200
            assert [c["sameSite"] for c in context.cookies()] == ["Strict"]
        for origin in (f"http://127.0.0.1:{attacker}", f"http://attacker.example:{attacker}"):
            run_id = _paused_run(srv, headers, map_id, query_id)
            page.goto(origin + "/")
            access.clear()
            target = {"base": srv.url, "run": run_id, "source": query_id, "guess": TOKEN}
            got = page.evaluate(ATTACK, target)
            page.screenshot(path=str(ARTIFACTS / "security-attacker.png"))
            # every request reached the dashboard and was refused there (403 from the guard);
            # the browser then hides even that answer (Cross-Origin-Resource-Policy)
            answers = {(m, p.split("?")[0]): st for m, p, st in access}
            for key in [
                ("POST", f"/api/runs/{run_id}/cancel"),  # fetch, then the form
                ("POST", "/api/sources"),
                ("OPTIONS", "/api/views/view-000000000000/run"),  # the PUT's preflight
                ("OPTIONS", f"/api/sources/{query_id}"),  # the DELETE's preflight
                ("GET", "/api/runs"),
                ("GET", f"/api/runs/{run_id}/recording.viser"),
                ("GET", f"/api/sources/{query_id}/frames/0.jpg"),
            ]:
                assert answers.get(key) == 403, (origin, key, access)
            assert {m for m, _, _ in access} == {"GET", "POST", "OPTIONS"}, access
            assert all(st == 403 for _, _, st in access), access
            assert len([a for a in access if a[0] == "POST" and "cancel" in a[1]]) == 3, access
            for k in ("cancel", "upload", "scene", "delete", "token_post", "read"):
                assert got[k].startswith("error"), (origin, k, got)
            assert got["ws_viser"] == "refused" and got["ws_live"] == "refused", (origin, got)
            assert got["image"] == "blocked", (origin, got)
            assert got["form"] in ("submitted", "timeout"), (origin, got)
            run = api.get(f"/api/runs/{run_id}").json()
            assert run["status"] == "paused", (origin, run)
            assert api.get("/api/sources").json() == before, origin
            assert api.get(f"/api/sources/{query_id}").status_code == 200
        # the control: the same script from the dashboard's own origin does reach it
        run_id = _paused_run(srv, headers, map_id, query_id)
        page.goto(srv.url + "/")
        own = page.evaluate(ATTACK, {"base": srv.url, "run": run_id, "source": "src-none"})
        assert own["ws_viser"] == "open" and own["ws_live"] == "open", own
        assert own["read"].startswith("["), own
        status = wait_status(api, f"/api/runs/{run_id}", "interrupted")["status"]
        assert status == "interrupted"
    finally:
        context.close()
        api.close()


def test_a_dns_rebinding_name_is_refused(
    dashboard: tuple[LiveServer, dict[str, str], str, str], chromium: Browser
) -> None:
    """``rebind.example`` now resolves to 127.0.0.1: its page reaches the dashboard's port,
    and the browser treats the dashboard as that page's own origin. The Host it sends is
    refused on every path."""
    srv, headers, map_id, query_id = dashboard
    rebound = f"http://rebind.example:{srv.settings.port}"
    run_id = _paused_run(srv, headers, map_id, query_id)
    context = chromium.new_context()
    try:
        page = context.new_page()
        for path in ("/", f"/run.html?run={run_id}", "/api/sources", "/viser/", f"/?token={TOKEN}"):
            response = page.goto(rebound + path)
            assert response is not None and response.status == 400, path
            assert "rebind.example" in page.content() and "VIZLOC_ALLOWED_HOSTS" in page.content()
        page.screenshot(path=str(ARTIFACTS / "security-rebinding.png"))
        got = page.evaluate(ATTACK, {"base": rebound, "run": run_id, "source": query_id})
        assert got["ws_viser"] == "refused" and got["ws_live"] == "refused", got
        assert got["read"].startswith('{"detail": "Host'), got
        with httpx.Client(base_url=srv.url, timeout=30, headers=headers) as api:
            assert api.get(f"/api/runs/{run_id}").json()["status"] == "paused"
    finally:
        context.close()


def test_the_pages_and_the_3d_view_work_under_the_csp(
    dashboard: tuple[LiveServer, dict[str, str], str, str], chromium: Browser
) -> None:
    """Every page and the proxied viser client load with the CSP in force; the only refusal
    is viser's own ``Function()`` (its Gaussian-splat sorter, unused here)."""
    srv, headers, map_id, query_id = dashboard
    with httpx.Client(base_url=srv.url, timeout=60, headers=headers) as api:
        body = {"map_id": map_id, "query_id": query_id, "n_particles": 200, "truth": "track"}
        run_id = api.post("/api/runs", json=body).json()["id"]
        wait_status(api, f"/api/runs/{run_id}", "done")
    context = chromium.new_context(viewport={"width": 1400, "height": 1000})
    messages: list[str] = []
    try:
        page = context.new_page()
        page.on("console", lambda m: messages.append(m.text))
        page.on("pageerror", lambda e: messages.append(f"pageerror {e}"))
        if headers:
            page.goto(f"{srv.url}/?token={TOKEN}")
        for path in ("/", f"/map.html?map={map_id}", f"/run.html?run={run_id}&step=5"):
            response = page.goto(srv.url + path)
            assert response is not None and response.status == 200, path
            assert "script-src 'self';" in response.headers["content-security-policy"]
        page.wait_for_selector('body[data-scene-step="5"]', timeout=30_000)
        page.frame_locator("#viser").locator("canvas").first.wait_for(timeout=30_000)
        png = settled(
            page.locator("#viser").screenshot, lambda b: non_background_fraction(b) > 0.02
        )
        (ARTIFACTS / "security-csp-viser.png").write_bytes(png)
        assert non_background_fraction(png) > 0.02, "the 3-D view is blank under the CSP"
    finally:
        context.close()
    refused = [m for m in messages if "Content Security Policy" in m]
    assert all("'unsafe-eval'" in m for m in refused), refused
    assert len(refused) <= 1, refused
