"""The fork-and-compare screenshot of the docs, on real data: ``docs/fork-compare.png``, a
fork that recovers where its parent failed.

    .venv/bin/python scripts/screenshot_fork.py [--out docs/fork-compare.png]

A real dashboard (uvicorn on loopback, a temporary data folder, the 3-D view on) gets Gardens
Point day_left and a kidnapped day_right (frames 0–99, then 150–199: a jump of 50 m at step
100) as uploaded image zips (from ``$VIZLOC_DATASETS``), the kidnapped query's
``frame,ref_frame`` truth table, builds the map of day_left and runs the query against it
(±2 frames) with particle injection switched off (``filter.inject_min_fraction`` and
``filter.max_inject_fraction`` 0): after the jump the parent is lost for a long stretch. The
run is forked at step 101 (the jump seen) with injection back at its defaults, and the compare
view of the two is screenshot where only the fork is right again. It prints for both runs the
frames until they were within tolerance again after the jump.
"""

from __future__ import annotations

import argparse
import tempfile
import time
import zipfile
from pathlib import Path

import httpx
from playwright.sync_api import sync_playwright

from app.scene import free_port
from app.settings import Settings
from app.testing import LiveServer
from vizloc.io.datasets import datasets_root

FLAGS = [
    "--headless", "--disable-gpu", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
    "--no-sandbox", "--no-first-run", "--disable-background-networking",
    "--disable-component-update", "--disable-sync", "--disable-quic",
]  # fmt: skip
NO_INJECTION = {"filter": {"inject_min_fraction": 0.0, "max_inject_fraction": 0.0}}
JUMP, STEP = 100, 101  # the query's frame 100 is day_right's 150; the fork starts after 101
PARAMS = {"filter.inject_min_fraction": 0.05, "filter.max_inject_fraction": 0.2}


def wait(api: httpx.Client, url: str) -> dict:
    while (body := api.get(url).json())["status"] not in ("done", "failed", "interrupted"):
        time.sleep(0.2)
    assert body["status"] == "done", body
    return dict(body)


def upload_folder(
    api: httpx.Client, folder: Path, tmp: Path, frames: list[int] | None = None
) -> str:
    """Upload ``folder``'s images (only ``frames`` of them, in that order, when given)."""
    files = sorted(folder.glob("*.jpg"))
    picked = files if frames is None else [files[i] for i in frames]
    z = tmp / f"{folder.name}.zip"
    with zipfile.ZipFile(z, "w") as zf:
        for i, f in enumerate(picked):
            zf.write(f, f"{i:04d}.jpg")
    res = api.post(f"/api/sources?filename={z.name}", content=z.read_bytes())
    assert res.status_code == 201, res.text
    return str(res.json()["id"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="docs/fork-compare.png")
    args = ap.parse_args()
    gp = datasets_root() / "gardens_point_walking"
    with (
        tempfile.TemporaryDirectory() as tmp_name,
        LiveServer(Settings(data_dir=Path(tmp_name) / "data", viser_port=free_port())) as srv,
        httpx.Client(base_url=srv.url, timeout=120) as api,
    ):
        tmp = Path(tmp_name)
        ref = upload_folder(api, gp / "day_left", tmp)
        frames = [*range(0, 100), *range(150, 200)]
        query = upload_folder(api, gp / "day_right", tmp, frames)
        table = "frame,ref_frame\n" + "".join(f"{i},{f}\n" for i, f in enumerate(frames))
        res = api.put(f"/api/sources/{query}/truth?filename=kidnap.csv", content=table.encode())
        assert res.status_code == 200, res.text
        m = api.post("/api/maps", json={"source_id": ref, "spacing_m": 1.0}).json()
        wait(api, f"/api/maps/{m['id']}")
        body = {"map_id": m["id"], "query_id": query, "truth": "table", "tolerance": 2}
        started = api.post("/api/runs", json={**body, "config": NO_INJECTION})
        assert started.status_code == 202, started.text
        parent = wait(api, f"/api/runs/{started.json()['id']}")
        fork_body = {"step": STEP, "params": PARAMS, "name": "injection on from step 102"}
        made = api.post(f"/api/runs/{parent['id']}/fork", json=fork_body).json()
        fork = wait(api, f"/api/runs/{made['id']}")
        cmp = api.get("/api/compare", params={"runs": f"{parent['id']},{fork['id']}"}).json()
        for run in cmp["runs"]:
            err = cmp["series"][run["id"]]["error"]
            back = next(
                (
                    k
                    for k in range(JUMP, len(err))
                    if all(e is not None and abs(e) <= 2 for e in err[k : k + 3])
                ),
                None,
            )
            after = "never" if back is None else f"{back - JUMP} frames"
            print(f"{run['name'] or run['id']}: within ±2 frames again {after} after the jump")
        spans = cmp["divergence"][0]["b_only"]
        at = max(spans, key=lambda s: s[1] - s[0])[0] + 4 if spans else STEP
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path="/usr/bin/chromium", args=FLAGS)
            page = browser.new_page(viewport={"width": 1400, "height": 1100})
            page.goto(f"{srv.url}/compare.html?runs={parent['id']},{fork['id']}&step={at}")
            page.wait_for_selector(f"body[data-cursor='{at}']", timeout=30_000)
            # the 3-D view has drawn the runs at the cursor, and its client has painted them
            page.wait_for_selector(f"body[data-scene-input='{at}']", timeout=60_000)
            page.wait_for_timeout(3000)
            page.screenshot(path=args.out, full_page=True)
            browser.close()
        print(f"{args.out}: compare view at input {at}")


if __name__ == "__main__":
    main()
