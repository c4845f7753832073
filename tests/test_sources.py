"""Frame sources (videos, image folders) and video writing, on files generated here."""

from __future__ import annotations

import wave
from collections.abc import Iterator
from pathlib import Path

import av
import cv2
import numpy as np
import pytest

from vizloc.errors import ConfigError, InputError
from vizloc.io.datasets import datasets_root
from vizloc.io.sources import natural_key, open_source, probe
from vizloc.io.videoio import encode_image_folder, write_video

W, H, FPS = 64, 48, 8.0
CODECS = [("h264", ".mp4", "h264"), ("vp9", ".webm", "vp9"), ("vp8", ".webm", "vp8"),
          ("mp4v", ".mp4", "mpeg4"), ("mjpg", ".avi", "mjpeg")]  # fmt: skip


def make_frames(n: int, w: int = W, h: int = H) -> list[np.ndarray]:
    """Smooth, frame-unique test pictures: a moving gradient and a bright bar at x = 2 i."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    out = []
    for i in range(n):
        img = np.empty((h, w, 3), np.float32)
        img[..., 0] = 100 + 80 * np.sin((xx + 3 * i) / 9)
        img[..., 1] = 60 + 2 * yy
        img[..., 2] = 128 + 60 * np.cos((xx + yy) / 14 - i / 5)
        img[:, (2 * i) % w : (2 * i) % w + 4] = 250
        out.append(img.astype(np.uint8))
    return out


def make_video(path: Path, n: int = 24, codec: str = "h264") -> list[np.ndarray]:
    frames = make_frames(n)
    assert write_video(path, iter(frames), FPS, codec) == n
    return frames


def reason(err: pytest.ExceptionInfo[InputError]) -> str:
    return err.value.reason


# --------------------------------------------------------------------------- round trips
@pytest.mark.parametrize(("codec", "ext", "name"), CODECS)
def test_each_codec_round_trips_count_size_timestamps_and_pixels(
    tmp_path: Path, codec: str, ext: str, name: str
) -> None:
    p = tmp_path / f"clip{ext}"
    ref = make_video(p, 24, codec)
    meta = probe(p)
    assert (meta.kind, meta.frames, meta.width, meta.height, meta.codec) == (
        "video",
        24,
        W,
        H,
        name,
    )
    assert meta.fps == pytest.approx(FPS)
    assert meta.duration_s == pytest.approx(3.0, abs=2e-3)
    with open_source(p) as src:
        got = list(src.frames())
    assert [f.index for f in got] == list(range(24))
    np.testing.assert_allclose([f.t_s for f in got], np.arange(24) / FPS, atol=1.5e-3)
    assert all(f.image.shape == (H, W, 3) and f.image.dtype == np.uint8 for f in got)
    err = np.mean([np.abs(f.image.astype(float) - r).mean() for f, r in zip(got, ref, strict=True)])
    assert err < 6.0, f"{codec}: mean abs pixel error {err:.2f}"
    assert not list(tmp_path.glob(".*partial*"))


@pytest.mark.parametrize(("codec", "ext"), [("h264", ".mp4"), ("mjpg", ".avi"), ("vp9", ".webm")])
def test_random_access_read_equals_the_sequential_frame(
    tmp_path: Path, codec: str, ext: str
) -> None:
    p = tmp_path / f"seek{ext}"
    make_video(p, 60, codec)
    with open_source(p) as src:
        seq = [f.image for f in src.frames()]
        for i in (37, 5, 6, 7, 59, 0, 58, 20):
            fr = src.read(i)
            assert fr.index == i
            assert fr.t_s == pytest.approx(i / FPS, abs=1.5e-3)
            np.testing.assert_array_equal(fr.image, seq[i])


def test_frames_honours_start_stop_and_stride(tmp_path: Path) -> None:
    p = tmp_path / "s.mp4"
    make_video(p, 24)
    with open_source(p) as src:
        assert [f.index for f in src.frames(start=3, stop=20, stride=4)] == [3, 7, 11, 15, 19]
        assert [f.index for f in src.frames(start=22, stop=99)] == [22, 23]
        assert list(src.frames(start=30)) == []
        with pytest.raises(ConfigError, match="stride"):
            list(src.frames(stride=0))
        with pytest.raises(ConfigError, match=r"frame 24 is outside 0\.\.23"):
            src.read(24)


def test_fps_override_gives_index_over_fps_timestamps(tmp_path: Path) -> None:
    p = tmp_path / "f.avi"
    make_video(p, 10, "mjpg")
    with open_source(p, fps=25.0) as src:
        assert src.meta.fps == 25.0
        np.testing.assert_allclose([f.t_s for f in src.frames()], np.arange(10) / 25.0)
    with pytest.raises(ConfigError, match="fps"):
        probe(p, fps=0.0)


# --------------------------------------------------------------------------- image folders
def test_image_folder_is_read_in_natural_order_with_index_over_fps_times(tmp_path: Path) -> None:
    frames = make_frames(4)
    for name, img in zip(["img10.png", "img2.png", "img1.png", "IMG9.PNG"], frames, strict=True):
        cv2.imwrite(str(tmp_path / name), img)
    (tmp_path / "notes.txt").write_text("not an image")
    cv2.imwrite(str(tmp_path / ".hidden.png"), frames[0])
    meta = probe(tmp_path)
    assert (meta.kind, meta.frames, meta.width, meta.height, meta.codec) == (
        "images",
        4,
        W,
        H,
        "png",
    )
    assert (meta.fps, meta.duration_s) == (1.0, 4.0)
    with open_source(tmp_path, fps=5.0) as src:
        got = list(src.frames())
        np.testing.assert_allclose([f.t_s for f in got], [0.0, 0.2, 0.4, 0.6])
        # natural order: img1, img2, IMG9, img10 → frames[2], frames[1], frames[3], frames[0]
        for f, k in zip(got, [2, 1, 3, 0], strict=True):
            np.testing.assert_array_equal(f.image, frames[k])
        np.testing.assert_array_equal(src.read(3).image, frames[0])


def test_natural_key_orders_digit_runs_as_numbers() -> None:
    names = ["img10.png", "img2.png", "img1.png", "a100b2", "a100b10", "a99"]
    assert sorted(names, key=natural_key) == [
        "a99",
        "a100b2",
        "a100b10",
        "img1.png",
        "img2.png",
        "img10.png",
    ]


def test_grey_images_are_expanded_to_three_channels(tmp_path: Path) -> None:
    cv2.imwrite(str(tmp_path / "g0.png"), np.full((16, 32), 77, np.uint8))
    cv2.imwrite(str(tmp_path / "g1.png"), np.full((16, 32), 99, np.uint8))
    with open_source(tmp_path) as src:
        img = src.read(1).image
    assert img.shape == (16, 32, 3) and (img == 99).all()


# --------------------------------------------------------------------------- bad inputs
def test_missing_path_is_named(tmp_path: Path) -> None:
    with pytest.raises(InputError) as err:
        probe(tmp_path / "nope.mp4")
    assert "nope.mp4" in str(err.value) and reason(err) == "does not exist"


def test_empty_file_and_garbage_bytes_are_not_videos(tmp_path: Path) -> None:
    (tmp_path / "empty.mp4").write_bytes(b"")
    with pytest.raises(InputError, match="empty file \\(0 bytes\\)") as err:
        probe(tmp_path / "empty.mp4")
    assert err.value.path.endswith("empty.mp4")
    junk = tmp_path / "junk.avi"
    junk.write_bytes(np.random.default_rng(0).integers(0, 256, 5000, dtype=np.uint8).tobytes())
    with pytest.raises(InputError, match="not a video file or unreadable") as err:
        probe(junk)
    assert err.value.path.endswith("junk.avi")


def test_audio_only_file_has_no_video_stream(tmp_path: Path) -> None:
    p = tmp_path / "sound.wav"
    with wave.open(str(p), "wb") as w:
        w.setnchannels(1)
        w.setsampwidth(2)
        w.setframerate(8000)
        w.writeframes(np.zeros(800, np.int16).tobytes())
    with pytest.raises(InputError, match=r"no video stream \(the file holds audio\)") as err:
        probe(p)
    assert "sound.wav" in str(err.value)


def test_video_stream_without_pictures_has_zero_frames(tmp_path: Path) -> None:
    p = tmp_path / "zero.mkv"
    with av.open(str(p), "w") as box:
        v = box.add_stream("mjpeg", rate=10)
        assert isinstance(v, av.VideoStream)
        v.width, v.height, v.pix_fmt = 64, 48, "yuvj420p"
        a = box.add_stream("pcm_s16le", rate=8000)
        assert isinstance(a, av.AudioStream)
        for i in range(3):
            fr = av.AudioFrame.from_ndarray(
                np.zeros((1, 800), np.int16), format="s16", layout="mono"
            )
            fr.sample_rate, fr.pts = 8000, i * 800
            box.mux(a.encode(fr))
        box.mux(a.encode(None))
    with pytest.raises(InputError, match="zero frames") as err:
        probe(p)
    assert "zero.mkv" in str(err.value)


@pytest.mark.parametrize(("w", "h"), [(20000, 8), (6, 4)])
def test_absurd_video_dimensions_are_rejected(tmp_path: Path, w: int, h: int) -> None:
    p = tmp_path / "odd.avi"
    with av.open(str(p), "w") as box:
        v = box.add_stream("mjpeg", rate=10)
        assert isinstance(v, av.VideoStream)
        v.width, v.height, v.pix_fmt = w, h, "yuvj420p"
        for _ in range(2):
            box.mux(
                v.encode(av.VideoFrame.from_ndarray(np.zeros((h, w, 3), np.uint8), format="bgr24"))
            )
        box.mux(v.encode(None))
    with pytest.raises(InputError, match=f"absurd frame size {w}x{h}") as err:
        probe(p)
    assert "odd.avi" in str(err.value)


def cut(src: Path, dst: Path, fraction: float) -> Path:
    data = src.read_bytes()
    dst.write_bytes(data[: int(len(data) * fraction)])
    return dst


def test_mp4_cut_off_before_its_index_is_named_as_such(tmp_path: Path) -> None:
    make_video(tmp_path / "full.mp4", 40)
    p = cut(tmp_path / "full.mp4", tmp_path / "cut.mp4", 0.5)
    with pytest.raises(InputError, match="MP4 without its index \\(moov atom\\)") as err:
        probe(p)
    assert "cut.mp4" in str(err.value) and "truncated" in str(err.value)


@pytest.mark.parametrize(("codec", "ext"), [("mjpg", ".avi"), ("vp8", ".webm")])
def test_cut_off_video_is_caught_by_probe_with_the_frame_it_ends_at(
    tmp_path: Path, codec: str, ext: str
) -> None:
    make_video(tmp_path / f"full{ext}", 40, codec)
    p = cut(tmp_path / f"full{ext}", tmp_path / f"cut{ext}", 0.5)
    with pytest.raises(InputError) as err:
        probe(p)
    msg = reason(err)
    assert msg.startswith(
        "truncated: the container announces 40 frames but the data ends at frame "
    )
    assert 10 <= int(msg.rsplit(" ", 1)[1]) <= 30
    assert f"cut{ext}" in str(err.value)


def _mdat_range(data: bytes) -> tuple[int, int]:
    pos = 0
    while pos < len(data):
        size, kind = int.from_bytes(data[pos : pos + 4], "big"), data[pos + 4 : pos + 8]
        if kind == b"mdat":
            return pos + 8, pos + size
        pos += size
    raise AssertionError("no mdat box")


def test_corrupt_data_fails_when_iteration_reaches_it_naming_the_frame(tmp_path: Path) -> None:
    make_video(tmp_path / "ok.mp4", 40)
    data = bytearray((tmp_path / "ok.mp4").read_bytes())
    a, b = _mdat_range(bytes(data))
    lo, hi = a + (b - a) * 2 // 5, a + (b - a) * 3 // 5
    data[lo:hi] = bytes(hi - lo)
    p = tmp_path / "damaged.mp4"
    p.write_bytes(bytes(data))
    assert probe(p).frames == 40  # the index is intact: the cheap probe passes
    with open_source(p) as src, pytest.raises(InputError) as err:
        for _ in src.frames():
            pass
    assert "damaged.mp4" in str(err.value)
    msg = reason(err)
    assert "of 40" in msg and (
        "decoding failed at frame" in msg or "decoding ended at frame" in msg
    )
    frame_no = int(msg.split("at frame ")[1].split()[0])
    assert 5 <= frame_no < 40
    with pytest.raises(InputError, match="at frame"):
        probe(p, full=True)


def test_empty_image_folder_is_rejected(tmp_path: Path) -> None:
    (tmp_path / "readme.txt").write_text("x")
    with pytest.raises(InputError, match="empty image folder") as err:
        probe(tmp_path)
    assert str(tmp_path) in str(err.value)


def test_unreadable_image_in_a_folder_is_named(tmp_path: Path) -> None:
    for i, img in enumerate(make_frames(3)):
        cv2.imwrite(str(tmp_path / f"f{i}.png"), img)
    (tmp_path / "f1.png").write_bytes(b"\x89PNG not really")
    assert probe(tmp_path).frames == 3
    with open_source(tmp_path) as src, pytest.raises(InputError) as err:
        list(src.frames())
    assert err.value.path.endswith("f1.png") and "cannot decode image" in reason(err)
    with pytest.raises(InputError, match=r"f1\.png"):
        probe(tmp_path, full=True)
    (tmp_path / "f2.png").write_bytes(b"")
    with pytest.raises(InputError, match="empty file") as err:
        probe(tmp_path)
    assert err.value.path.endswith("f2.png")


def test_image_of_another_size_and_absurd_image_size_are_named(tmp_path: Path) -> None:
    cv2.imwrite(str(tmp_path / "a0.png"), make_frames(1)[0])
    cv2.imwrite(str(tmp_path / "a1.png"), make_frames(1, 32, 32)[0])
    with (
        open_source(tmp_path) as src,
        pytest.raises(InputError, match="image is 32x32, the folder's first image is 64x48") as err,
    ):
        src.read(1)
    assert err.value.path.endswith("a1.png")
    tiny = tmp_path / "tiny"
    tiny.mkdir()
    cv2.imwrite(str(tiny / "t.png"), np.zeros((1, 1, 3), np.uint8))
    with pytest.raises(InputError, match="absurd frame size 1x1"):
        probe(tiny)


# --------------------------------------------------------------------------- writing errors
def test_write_video_refuses_bad_requests_and_leaves_no_file(tmp_path: Path) -> None:
    frames = make_frames(3)
    with pytest.raises(ConfigError, match="unknown codec 'h265'"):
        write_video(tmp_path / "a.mp4", iter(frames), 10, "h265")
    with pytest.raises(ConfigError, match=r"h264 cannot go in a \.avi file"):
        write_video(tmp_path / "a.avi", iter(frames), 10, "h264")
    with pytest.raises(ConfigError, match="fps"):
        write_video(tmp_path / "a.mp4", iter(frames), -1, "h264")
    with pytest.raises(ConfigError, match="needs even width and height, got 63x48"):
        write_video(tmp_path / "a.mp4", (f[:, :63] for f in frames), 10, "h264")
    with pytest.raises(ConfigError, match="no frames to write"):
        write_video(tmp_path / "a.mp4", iter([]), 10, "h264")

    def bad_third() -> Iterator[np.ndarray]:
        yield frames[0]
        yield frames[1]
        yield frames[2][:32]

    for codec, ext in [("h264", ".mp4"), ("mjpg", ".avi")]:
        with pytest.raises(
            ConfigError, match=r"frame 2 has shape \(32, 64, 3\), frame 0 had \(48, 64, 3\)"
        ):
            write_video(tmp_path / f"b{ext}", bad_third(), 10, codec)
    with pytest.raises(ConfigError, match="uint8 BGR"):
        write_video(tmp_path / "c.mp4", iter([frames[0].astype(np.float32)]), 10, "h264")
    assert list(tmp_path.iterdir()) == []


def test_encode_image_folder_makes_a_video_of_every_image(tmp_path: Path) -> None:
    folder = tmp_path / "imgs"
    folder.mkdir()
    ref = make_frames(12)
    for i, img in enumerate(ref):
        cv2.imwrite(str(folder / f"frame{i}.jpg"), img, [cv2.IMWRITE_JPEG_QUALITY, 98])
    assert encode_image_folder(folder, tmp_path / "out.webm", 6.0, "vp9") == 12
    with open_source(tmp_path / "out.webm") as src:
        assert (src.meta.frames, src.meta.fps, src.meta.codec) == (12, 6.0, "vp9")
        err = np.mean(
            [
                np.abs(f.image.astype(float) - r).mean()
                for f, r in zip(src.frames(), ref, strict=True)
            ]
        )
    assert err < 8.0


# --------------------------------------------------------------------------- real data
def test_nordland_folder_probes_as_3576_grey_frames_in_index_order() -> None:
    folder = datasets_root() / "nordland_trimmed" / "summer"
    with open_source(folder) as src:
        assert (src.meta.frames, src.meta.width, src.meta.height, src.meta.codec) == (
            3576,
            64,
            32,
            "png",
        )
        names = [p.name for p in src.files]  # type: ignore[attr-defined]
        assert names[0] == "images-00010.png" and names[-1] == "images-35760.png"
        assert [int(n[7:12]) for n in names] == list(range(10, 35761, 10))
        img = src.read(1000).image
        assert img.shape == (32, 64, 3)
        assert (img[..., 0] == img[..., 1]).all()


def test_gardens_point_frames_encode_to_h264_and_read_back(tmp_path: Path) -> None:
    folder = datasets_root() / "gardens_point_walking" / "day_left"
    with open_source(folder, fps=5.0) as src:
        assert (src.meta.frames, src.meta.width, src.meta.height) == (200, 960, 540)
        ref = [f.image for f in src.frames(stop=10)]
    out = tmp_path / "gp.mp4"
    assert write_video(out, iter(ref), 5.0, "h264") == 10
    with open_source(out) as vid:
        assert (vid.meta.frames, vid.meta.width, vid.meta.height) == (10, 960, 540)
        err = np.mean(
            [
                np.abs(f.image.astype(float) - r).mean()
                for f, r in zip(vid.frames(), ref, strict=True)
            ]
        )
    assert err < 4.0


@pytest.mark.parametrize(("codec", "ext"), [("h264", ".mp4"), ("vp9", ".webm")])
def test_written_videos_have_a_key_frame_every_two_seconds(
    tmp_path: Path, codec: str, ext: str
) -> None:
    p = tmp_path / f"k{ext}"
    make_video(p, 40, codec)  # 8 fps, 5 s: a key frame at 0 and at most 2 s apart
    with av.open(str(p)) as box:
        stream = box.streams.video[0]
        keys = sorted(
            int(pk.pts) for pk in box.demux(stream) if pk.is_keyframe and pk.pts is not None
        )
        tb = float(stream.time_base or 1)
    t_key = np.array(keys) * tb
    assert t_key[0] == 0.0 and len(t_key) >= 3
    assert np.diff(np.append(t_key, 5.0)).max() <= 2.0 + 1e-3
