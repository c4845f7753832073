"""Query frames decoded and described in a child process: same steps, same errors."""

from __future__ import annotations

import time

import numpy as np
import pytest

from vizloc.errors import ConfigError, InputError
from vizloc.io.sources import open_source
from vizloc.io.videoio import encode_image_folder
from vizloc.route import engine
from vizloc.route.describe import NO_PIXELS, described_frames, scoring_query
from vizloc.route.engine import LocalizeConfig, described_query, localize, make_context
from vizloc.route.keyframes import MapBuildConfig, build_map
from vizloc.route.scorers_robust import PreparedQuery
from vizloc.route.scoring import make_scorer
from vizloc.route.truth import IndexTruth


@pytest.fixture(scope="module")
def drive(route_folders, tmp_path_factory):
    ref, query = route_folders
    root = tmp_path_factory.mktemp("proc")
    kmap = build_map(ref, root / "map", MapBuildConfig(spacing_m=2.0, keyframe_spacing_m=2.0))
    video = root / "query.mp4"
    encode_image_folder(query, video, fps=10.0)
    return kmap, video


@pytest.mark.parametrize("scorer", ["combined", "patch-sad", "edge-ncc"])
def test_child_descriptors_equal_the_parents(drive, scorer):
    _, video = drive
    sc = make_scorer(scorer)
    got = list(described_frames(video, sc, start=3, stop=40, stride=4))
    with open_source(video) as src:
        want = list(src.frames(start=3, stop=40, stride=4))
    assert [f.index for f, _ in got] == [f.index for f in want] == list(range(3, 40, 4))
    for (frame, desc), ref in zip(got, want, strict=True):
        assert frame.t_s == ref.t_s
        assert frame.image is NO_PIXELS
        np.testing.assert_array_equal(desc, sc.describe(ref.gray_image()))


def test_the_childs_scoring_queries_equal_the_parents(drive):
    _, video = drive
    sc = make_scorer("combined")
    got = list(described_frames(video, sc, stop=6, prepare=True))
    with open_source(video) as src:
        want = [scoring_query(sc, sc.describe(f.gray_image())) for f in src.frames(stop=6)]
    assert len(got) == len(want) == 6
    for (_, prepared), ref in zip(got, want, strict=True):
        assert isinstance(prepared, PreparedQuery)
        for name in ("descriptor", "hog", "lcn"):
            np.testing.assert_array_equal(getattr(prepared, name), getattr(ref, name))
    # a scorer without a query side of its own gets its descriptor
    sad = make_scorer("patch-sad")
    desc = sad.describe(np.zeros((64, 96, 3), np.uint8))
    assert scoring_query(sad, desc) is desc


def test_a_run_through_the_child_process_equals_the_threaded_run(drive):
    kmap, video = drive
    runs = {}
    for worker in ("thread", "process"):
        cfg = LocalizeConfig(frame_worker=worker)
        runs[worker] = list(localize(make_context(kmap, cfg, IndexTruth(kmap, 2.0)), video, seed=3))
    assert len(runs["thread"]) == 120
    for a, b in zip(runs["thread"], runs["process"], strict=True):
        assert a.frame_index == b.frame_index and a.t_s == b.t_s
        np.testing.assert_array_equal(a.particles, b.particles)
        np.testing.assert_array_equal(a.scores, b.scores)
        assert a.error == b.error


def test_a_decoding_error_in_the_child_is_the_same_input_error(drive, tmp_path):
    _, video = drive
    data = bytearray(video.read_bytes())
    start = data.index(b"mdat") + 4  # the media data; the index (moov) stays intact
    lo = start + (len(data) - start) * 2 // 5
    data[lo : lo + (len(data) - start) // 5] = bytes((len(data) - start) // 5)
    cut = tmp_path / "damaged.mp4"
    cut.write_bytes(bytes(data))
    sc = make_scorer("patch-sad")
    with open_source(cut) as src, pytest.raises(InputError) as direct:
        for _ in src.frames():
            pass
    seen = 0
    with pytest.raises(InputError) as child:
        for _ in described_frames(cut, sc):
            seen += 1
    assert str(child.value) == str(direct.value)
    assert child.value.path == str(cut) and seen > 0


def test_a_bad_parameter_in_the_child_is_a_config_error(drive):
    _, video = drive
    with pytest.raises(ConfigError, match="stride"):
        list(described_frames(video, make_scorer("patch-sad"), stride=0))


def test_leaving_early_stops_the_child(drive):
    _, video = drive
    it = described_frames(video, make_scorer("patch-sad"))
    next(it)
    started = time.perf_counter()
    it.close()  # kills and reaps the child; -W error would flag an unclosed pipe
    assert time.perf_counter() - started < 5.0


def test_unknown_frame_worker_is_rejected(drive):
    kmap, _ = drive
    with pytest.raises(ConfigError, match="frame_worker"):
        make_context(kmap, LocalizeConfig(frame_worker="gpu"))


def test_auto_describes_in_a_child_only_above_the_pixel_threshold(drive, monkeypatch):
    # 120 frames of 96×64 are 0.7 M pixels: far below 600 frames of 640×480, so a thread
    kmap, video = drive
    ctx = make_context(kmap, LocalizeConfig(frame_worker="auto"))
    with open_source(video) as src:
        frames = described_query(ctx, src, 0)
        first, _ = next(frames)
        frames.close()
        assert first.image is not NO_PIXELS and first.image.shape == (64, 96)  # its grey image
        monkeypatch.setattr(engine, "PROCESS_MIN_PIXELS", 120 * 96 * 64)  # exactly this query
        frames = described_query(ctx, src, 0)
        first, _ = next(frames)
        frames.close()
        assert first.image is NO_PIXELS  # decoded and described in the child
        frames = described_query(ctx, src, 1)  # one frame fewer: under the threshold again
        first, _ = next(frames)
        frames.close()
        assert first.image is not NO_PIXELS
