"""What the token check and the viser proxy cost, measured in one run (loopback only).

    .venv/bin/python bench/access.py [--requests 300] [--updates 100]

Starts real servers (:class:`app.testing.LiveServer`, uvicorn on free 127.0.0.1 ports) and
stops them at the end.

1. ``GET /api/sources`` latency p50 / p95, one keep-alive client each: a server with a token
   (Bearer header, :class:`app.auth.TokenAuth` in front) against one without, both with viser
   off, requests alternating between the two (the machine's noise hits both alike).
2. viser's client page (``index.html``, ~0.8 MB): ``GET /viser/`` through the proxy against
   ``GET /`` from viser's own port, p50 / p95.
3. Scene-update delivery: one viser WebSocket straight to viser and one through ``WS /viser``
   at the same time; the server adds a label ``--updates`` times and each client times the
   frame that carries it (p50 / p95 ms after the ``add_label`` call).
"""

from __future__ import annotations

import argparse
import asyncio
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx
import msgspec
import viser
import websockets
import zstandard
from readme_table import emit

from app.settings import Settings
from app.testing import LiveServer, free_port
from app.viser_proxy import PROXY_SECRET, SECRET_HEADER

TOKEN = "bench-token-0123456789abcdef"
BEARER = {"Authorization": f"Bearer {TOKEN}"}


def pct(values: list[float], q: float) -> float:
    return statistics.quantiles(values, n=100, method="inclusive")[int(q) - 1]


def timed_get(client: httpx.Client, url: str, **kw: Any) -> float:
    t0 = time.perf_counter()
    client.get(url, **kw).raise_for_status()
    return (time.perf_counter() - t0) * 1e3


def timed_gets(client: httpx.Client, url: str, n: int, **kw: Any) -> list[float]:
    timed_get(client, url, **kw)  # warm
    return [timed_get(client, url, **kw) for _ in range(n)]


def labels_in(frame: bytes) -> list[str]:
    raw, packed = int.from_bytes(frame[:8], "little"), int.from_bytes(frame[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(frame[16 : 16 + packed], max_output_size=raw)
    msgs = msgspec.msgpack.decode(inner)["messages"]
    return [m["props"]["text"] for m in msgs if m["type"] == "LabelMessage"]


async def delivery(srv: LiveServer, viser_port: int, updates: int) -> dict[str, list[float]]:
    server = srv.app.state.vizloc.presenter.server
    proto = [websockets.Subprotocol(f"viser-v{viser.__version__}")]
    direct = await websockets.connect(  # viser's port answers only with the proxy's secret
        f"ws://127.0.0.1:{viser_port}",
        subprotocols=proto,
        additional_headers={SECRET_HEADER: PROXY_SECRET},
    )
    proxied = await websockets.connect(
        srv.url.replace("http", "ws") + "/viser", subprotocols=proto, additional_headers=BEARER
    )
    sent: dict[str, float] = {}
    got: dict[str, list[float]] = {"direct": [], "proxied": []}

    async def reader(name: str, ws: websockets.ClientConnection) -> None:
        async for frame in ws:
            assert isinstance(frame, bytes)
            now = time.perf_counter()
            for text in labels_in(frame):
                if text in sent:
                    got[name].append((now - sent[text]) * 1e3)

    tasks = [
        asyncio.create_task(reader(n, w)) for n, w in (("direct", direct), ("proxied", proxied))
    ]
    await asyncio.sleep(1.0)  # both backlogs in
    for k in range(updates):
        text = f"update {k}"
        sent[text] = time.perf_counter()
        server.scene.add_label("/bench", text)
        await asyncio.sleep(0.05)
    await asyncio.sleep(1.0)
    for ws in (direct, proxied):
        await ws.close()
    for t in tasks:
        t.cancel()
    await asyncio.gather(*tasks, return_exceptions=True)
    return got


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--requests", type=int, default=300)
    p.add_argument("--updates", type=int, default=100)
    p.add_argument("--readme", help="put the table between this file's bench-access markers")
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        plain = Settings(data_dir=root / "plain", viser=False)
        locked = Settings(data_dir=root / "locked", viser=False, token=TOKEN)
        with LiveServer(plain) as a, LiveServer(locked) as b:
            with httpx.Client(base_url=a.url) as ca, httpx.Client(base_url=b.url) as cb:
                timed_get(ca, "/api/sources")
                timed_get(cb, "/api/sources", headers=BEARER)
                no_token, with_token = [], []
                for _ in range(args.requests):
                    no_token.append(timed_get(ca, "/api/sources"))
                    with_token.append(timed_get(cb, "/api/sources", headers=BEARER))
        guarded = Settings(data_dir=root / "guarded", viser_port=free_port(), token=TOKEN)
        with LiveServer(guarded) as b:
            with httpx.Client(base_url=b.url) as cb:
                viser_port = cb.get("/api/config", headers=BEARER).json()["viser_port"]
                ident = {"Accept-Encoding": "identity"}
                proxied_page = timed_gets(cb, "/viser/", 30, headers={**BEARER, **ident})
            # viser's HTTP server closes every connection after one response: no keep-alive
            with httpx.Client(limits=httpx.Limits(max_keepalive_connections=0)) as cd:
                gate = {**ident, SECRET_HEADER: PROXY_SECRET}
                direct_page = timed_gets(cd, f"http://127.0.0.1:{viser_port}/", 30, headers=gate)
            got = asyncio.run(delivery(b, viser_port, args.updates))
    rows = [
        ("GET /api/sources, no token", no_token),
        ("GET /api/sources, Bearer token", with_token),
        ("viser index.html from viser's port", direct_page),
        ("viser index.html through /viser/", proxied_page),
        ("scene update, viser socket direct", got["direct"]),
        ("scene update, through WS /viser", got["proxied"]),
    ]
    lines = [
        "Produced by `python bench/access.py --readme docs/api.md` (real servers on loopback, "
        "one run on this project's 2-core machine).",
        "",
        "| what | n | p50 ms | p95 ms |",
        "|---|---:|---:|---:|",
    ]
    for name, values in rows:
        lines.append(f"| {name} | {len(values)} | {pct(values, 50):.2f} | {pct(values, 95):.2f} |")
    emit(lines, args.readme, "bench-access")


if __name__ == "__main__":
    main()
