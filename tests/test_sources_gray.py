"""A frame's grey image (what it is described from): a video's luma plane, stretched to
0–255 where it is limited-range, must be the grey image FFmpeg's own conversion gives, for
every pixel format and range; ``frames(color=False)`` yields it without the colour image."""

from __future__ import annotations

from fractions import Fraction
from pathlib import Path

import av
import cv2
import numpy as np
import pytest

from tests.test_sources import CODECS, FPS, make_frames
from vizloc.io.sources import Frame, open_source
from vizloc.io.videoio import write_video


def ffmpeg_gray(path: Path) -> list[np.ndarray]:
    """Each frame converted to grey by FFmpeg (swscale), straight from PyAV."""
    with av.open(str(path)) as box:
        return [vf.to_ndarray(format="gray") for vf in box.decode(video=0)]


def write_raw(path: Path, frames: list[np.ndarray], pix_fmt: str, full_range: bool) -> None:
    """An H.264 file in ``pix_fmt``, its range flagged full or limited (PyAV's encoder)."""
    with av.open(str(path), "w") as box:
        stream = box.add_stream("libx264", rate=Fraction(8))
        stream.width, stream.height = frames[0].shape[1], frames[0].shape[0]
        stream.pix_fmt = pix_fmt
        stream.codec_context.color_range = 2 if full_range else 1
        for img in frames:
            vf = av.VideoFrame.from_ndarray(img, format="bgr24").reformat(
                format=pix_fmt, dst_color_range=2 if full_range else 1
            )
            vf.color_range = 2 if full_range else 1
            for packet in stream.encode(vf):
                box.mux(packet)
        for packet in stream.encode():
            box.mux(packet)


@pytest.mark.parametrize(("codec", "ext", "name"), CODECS)
def test_each_codecs_gray_is_ffmpegs_conversion_to_gray(
    tmp_path: Path, codec: str, ext: str, name: str
) -> None:
    p = tmp_path / f"clip{ext}"
    write_video(p, iter(make_frames(12)), FPS, codec)
    want = ffmpeg_gray(p)
    with open_source(p) as src:
        colour = list(src.frames())
        grey = list(src.frames(color=False))
    assert len(colour) == len(grey) == len(want) == 12
    for c, g, w in zip(colour, grey, want, strict=True):
        assert c.image.shape == (*w.shape, 3) and c.gray is not None
        np.testing.assert_array_equal(c.gray, w)
        np.testing.assert_array_equal(g.image, w)  # no colour image: the grey one
        np.testing.assert_array_equal(g.gray_image(), w)
        # the colour image turned grey is the same picture, up to the colour conversion's rounding
        diff = np.abs(cv2.cvtColor(c.image, cv2.COLOR_BGR2GRAY).astype(int) - w)
        assert diff.max() <= 6 and diff.mean() < 2.5


@pytest.mark.parametrize("pix_fmt", ["yuv420p", "yuv444p", "yuv422p"])
@pytest.mark.parametrize("full_range", [False, True])
def test_luma_of_limited_and_full_range_formats_is_ffmpegs_gray(
    tmp_path: Path, pix_fmt: str, full_range: bool
) -> None:
    p = tmp_path / "clip.mp4"
    frames = make_frames(6)
    frames[0][:8] = 0  # black and white: the ends of the range, where limited and full differ
    frames[0][8:16] = 255
    write_raw(p, frames, pix_fmt, full_range)
    want = ffmpeg_gray(p)
    with av.open(str(p)) as box:
        decoded = next(iter(box.decode(video=0)))
        # a full-range frame may come out under FFmpeg's older name for it (yuvj420p)
        assert decoded.format.name in (pix_fmt, pix_fmt.replace("yuv", "yuvj"))
        # unspecified (0) is read as limited, as FFmpeg does
        assert decoded.color_range in ((2,) if full_range else (0, 1))
    with open_source(p) as src:
        got = [f.image for f in src.frames(color=False)]
    assert len(got) == len(want)
    for g, w in zip(got, want, strict=True):
        np.testing.assert_array_equal(g, w)
    # black and white come out (nearly: the encoding is lossy) at the ends of 0–255
    assert int(got[0][:8].max()) <= 4 and int(got[0][8:16].min()) >= 251


def test_image_folders_gray_is_the_images_bgr_to_gray(tmp_path: Path) -> None:
    folder = tmp_path / "imgs"
    folder.mkdir()
    for i, img in enumerate(make_frames(3)):
        cv2.imwrite(str(folder / f"{i}.png"), img)
    with open_source(folder) as src:
        for colour, grey in zip(src.frames(), src.frames(color=False), strict=True):
            want = cv2.cvtColor(colour.image, cv2.COLOR_BGR2GRAY)
            np.testing.assert_array_equal(colour.gray, want)
            np.testing.assert_array_equal(grey.image, want)


def test_a_frame_made_without_gray_is_turned_grey_from_its_image() -> None:
    img = make_frames(1)[0]
    frame = Frame(index=0, t_s=0.0, image=img)
    np.testing.assert_array_equal(frame.gray_image(), cv2.cvtColor(img, cv2.COLOR_BGR2GRAY))
    flat = Frame(index=0, t_s=0.0, image=img[..., 1].copy())
    assert flat.gray_image() is flat.image
