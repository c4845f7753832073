"""The fork-and-compare screenshot of the docs, on real data: ``docs/fork-compare.png``.

    .venv/bin/python scripts/screenshot_fork.py [--out docs/fork-compare.png]

A real dashboard (uvicorn on loopback, a temporary data folder) gets Gardens Point day_left and
night_right as uploaded image zips (from ``$VIZLOC_DATASETS``), builds the map of day_left, runs
night_right against it with the default configuration (frame-index truth, ±2 frames), forks that
run at step 40 with the key frames' running mean adapting faster (``filter.keyframe_mean_alpha``
0.1), and screenshots the compare view of the two at the first stretch where only the
fork is right. It prints both runs' share of frames within tolerance after the fork.
"""

from __future__ import annotations

import argparse
import tempfile
import time
import zipfile
from pathlib import Path

import httpx
from playwright.sync_api import sync_playwright

from app.settings import Settings
from app.testing import LiveServer
from vizloc.io.datasets import datasets_root

FLAGS = [
    "--headless", "--disable-gpu", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
    "--no-sandbox", "--no-first-run", "--disable-background-networking",
    "--disable-component-update", "--disable-sync", "--disable-quic",
]  # fmt: skip
STEP, PARAMS = 40, {"filter.keyframe_mean_alpha": 0.1}


def wait(api: httpx.Client, url: str) -> dict:
    while (body := api.get(url).json())["status"] not in ("done", "failed", "interrupted"):
        time.sleep(0.2)
    assert body["status"] == "done", body
    return dict(body)


def upload_folder(api: httpx.Client, folder: Path, tmp: Path) -> str:
    z = tmp / f"{folder.name}.zip"
    with zipfile.ZipFile(z, "w") as zf:
        for f in sorted(folder.glob("*.jpg")):
            zf.write(f, f.name)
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
        LiveServer(Settings(data_dir=Path(tmp_name) / "data", viser=False)) as srv,
        httpx.Client(base_url=srv.url, timeout=120) as api,
    ):
        tmp = Path(tmp_name)
        ref = upload_folder(api, gp / "day_left", tmp)
        query = upload_folder(api, gp / "night_right", tmp)
        m = api.post("/api/maps", json={"source_id": ref, "spacing_m": 1.0}).json()
        wait(api, f"/api/maps/{m['id']}")
        body = {"map_id": m["id"], "query_id": query, "truth": "index", "tolerance": 2}
        parent = wait(api, f"/api/runs/{api.post('/api/runs', json=body).json()['id']}")
        fork_body = {"step": STEP, "params": PARAMS, "name": "faster key-frame means"}
        made = api.post(f"/api/runs/{parent['id']}/fork", json=fork_body).json()
        fork = wait(api, f"/api/runs/{made['id']}")
        cmp = api.get("/api/compare", params={"runs": f"{parent['id']},{fork['id']}"}).json()
        for run in cmp["runs"]:
            err = cmp["series"][run["id"]]["error"][STEP + 1 :]
            share = sum(e is not None and abs(e) <= 2 for e in err) / len(err)
            print(
                f"{run['name'] or run['id']}: {100 * share:.1f} % within ±2 frames after step {STEP}"
            )
        spans = cmp["divergence"][0]["b_only"]
        at = max(spans, key=lambda s: s[1] - s[0])[0] if spans else STEP
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path="/usr/bin/chromium", args=FLAGS)
            page = browser.new_page(viewport={"width": 1400, "height": 1100})
            page.goto(f"{srv.url}/compare.html?runs={parent['id']},{fork['id']}&step={at}")
            page.wait_for_selector(f"body[data-cursor='{at}']", timeout=30_000)
            page.screenshot(path=args.out, full_page=True)
            browser.close()
        print(f"{args.out}: compare view at input {at}")


if __name__ == "__main__":
    main()
