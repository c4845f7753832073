"""Shared fixtures: small generated drives (image folders), a map of one, the real datasets
folder, an API client of a module's ``server`` and a Chromium browser."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import httpx
import numpy as np
import pytest
from helpers import CHROMIUM, FLAGS

from vizloc.io.datasets import datasets_root
from vizloc.route.keyframes import KeyframeMap, MapBuildConfig, build_map

if TYPE_CHECKING:
    from playwright.sync_api import Browser

    from app.testing import LiveServer


def place_images(n: int, seed: int = 0, size: tuple[int, int] = (96, 64)) -> list[np.ndarray]:
    """``n`` distinct 'places': smooth random textures with blobs, (H, W, 3) uint8 BGR."""
    rng = np.random.default_rng(seed)
    w, h = size
    out = []
    for _ in range(n):
        base = rng.random((h // 8, w // 8)).astype(np.float32)
        img = cv2.resize(base, (w, h), interpolation=cv2.INTER_CUBIC)
        for _ in range(6):
            cx, cy = rng.integers(0, w), rng.integers(0, h)
            cv2.circle(img, (int(cx), int(cy)), int(rng.integers(3, 12)), float(rng.random()), -1)
        g = np.clip(img * 220 + 20, 0, 255).astype(np.uint8)
        out.append(cv2.cvtColor(g, cv2.COLOR_GRAY2BGR))
    return out


def write_folder(folder: Path, images: list[np.ndarray]) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for i, im in enumerate(images):
        cv2.imwrite(str(folder / f"frame{i}.png"), im)
    return folder


def degrade(
    images: list[np.ndarray], seed: int = 1, gain: float = 0.7, noise: float = 12.0
) -> list[np.ndarray]:
    """Darker, noisier, shifted copies (another traversal of the same places)."""
    rng = np.random.default_rng(seed)
    out = []
    for im in images:
        f = im.astype(np.float32) * gain + rng.normal(0, noise, im.shape)
        f = np.roll(f, int(rng.integers(-2, 3)), axis=1)
        out.append(np.clip(f, 0, 255).astype(np.uint8))
    return out


@pytest.fixture(scope="session")
def route_folders(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A 120-place reference drive and a degraded query traversal of the same places."""
    root = tmp_path_factory.mktemp("route")
    places = place_images(120, seed=0)
    ref = write_folder(root / "ref", places)
    query = write_folder(root / "query", degrade(places))
    return ref, query


@pytest.fixture(scope="session")
def data_root() -> Path:
    """The real datasets (fails, never skips, when they are missing)."""
    return datasets_root()


@pytest.fixture(scope="module")
def route_map(
    route_folders: tuple[Path, Path], tmp_path_factory: pytest.TempPathFactory
) -> KeyframeMap:
    """A map of the reference drive of :func:`route_folders`, a key frame every 2 m."""
    ref, _ = route_folders
    return build_map(
        ref,
        tmp_path_factory.mktemp("m") / "map",
        MapBuildConfig(spacing_m=2.0, keyframe_spacing_m=2.0),
    )


@pytest.fixture(scope="module")
def api(server: LiveServer) -> Iterator[httpx.Client]:
    """A keep-alive client of the test module's ``server`` fixture."""
    with httpx.Client(base_url=server.url, timeout=60) as client:
        yield client


@pytest.fixture(scope="module")
def browser() -> Iterator[Browser]:
    """Debian's Chromium through Playwright (never ``playwright install``)."""
    from playwright.sync_api import sync_playwright

    # launch() gives every browser a fresh temporary profile (its own --user-data-dir)
    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=CHROMIUM, args=FLAGS, headless=True)
        yield b
        b.close()
