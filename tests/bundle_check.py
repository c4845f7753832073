"""Checks of an unzipped offline bundle shared by the API and CLI tests: its manifest against
its files, and its page opened from file:// in Chromium with every http(s) request refused."""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def check_manifest(folder: Path, manifest: dict[str, Any]) -> None:
    """Every file of the bundle is in the manifest with its size and hash, and no other."""
    on_disk = {p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file()} - {
        "manifest.json"
    }
    assert set(manifest["files"]) == on_disk
    for name, entry in manifest["files"].items():
        assert entry["sha256"] == sha256(folder / name), name
        assert entry["bytes"] == (folder / name).stat().st_size, name


def live_numbers(page: Any, url: str, k: int, selectors: dict[str, str]) -> dict[str, str]:
    page.goto(f"{url}&step={k}")
    page.wait_for_selector(f"body[data-step='{k}']", timeout=30000)
    return {label: page.inner_text(sel).strip() for label, sel in selectors.items()}


def offline_numbers(page: Any, k: int) -> dict[str, str]:
    rows = page.query_selector_all("#numbers > div")
    return {
        r.query_selector(".k").inner_text(): r.query_selector(".v").inner_text().strip()
        for r in rows
    }


def scrub_offline(
    browser: Any, folder: Path, steps: int, wanted: list[int]
) -> dict[int, dict[str, str]]:
    """Open the bundle's page from file:// with every http(s) request refused, move the slider
    over every step (each frame shown, i.e. the video seeked to it), and read the numbers of
    ``wanted`` steps."""
    ctx = browser.new_context()
    asked: list[str] = []
    ctx.route("http*://**/*", lambda route: (asked.append(route.request.url), route.abort()))
    page = ctx.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    try:
        page.goto((folder / "index.html").as_uri())
        page.wait_for_selector("body[data-shown='0']", timeout=30000)
        out = {}
        for k in range(steps):
            page.eval_on_selector(
                "#scrub",
                "(s, k) => { s.value = String(k); s.dispatchEvent(new Event('input')); }",
                k,
            )
            page.wait_for_selector(f"body[data-step='{k}'][data-shown='{k}']", timeout=10000)
            if k in wanted:
                out[k] = offline_numbers(page, k)
        page.keyboard.press("Home")
        page.wait_for_selector("body[data-shown='0']", timeout=10000)
        return out
    finally:
        ctx.close()
        assert errors == [] and asked == [], (errors, asked)
