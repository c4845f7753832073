"""The cache of encoded step images: least recently used out, bounded in bytes, per-run drop."""

from __future__ import annotations

from app.image_cache import ImageCache


def test_the_cache_keeps_at_most_its_bytes_and_drops_the_least_recently_used() -> None:
    cache = ImageCache(max_bytes=300)
    for k in range(3):
        cache.put(("run-a", k, False), bytes(100), {"k": str(k)})
    assert cache.get(("run-a", 0, False)) == (bytes(100), {"k": "0"})  # 0 is now the newest
    cache.put(("run-b", 0, False), bytes(100), {})
    assert cache.get(("run-a", 1, False)) is None  # the least recently used left
    assert cache.get(("run-a", 0, False)) is not None and cache.get(("run-a", 2, False))
    assert cache.stats()["bytes"] == 300 and cache.stats()["items"] == 3
    cache.put(("run-c", 0, False), bytes(301), {})  # larger than the whole cache: not kept
    assert cache.get(("run-c", 0, False)) is None and cache.stats()["bytes"] == 300
    cache.drop_run("run-a")
    assert cache.stats() == {"items": 1, "bytes": 100, "hits": 3, "misses": 2}
    assert cache.get(("run-b", 0, False)) is not None
