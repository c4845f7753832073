"""The accuracy tables' baselines (vizloc.route.baselines) and the ``vizloc eval`` command.

SeqSLAM is pinned on score matrices whose answer is known: a weak true peak moving at a steady
rate through noise, with strong distractors in single frames that fool the single-frame best
match. ``vizloc eval`` runs as a process over a small datasets folder laid out like the real
one (synthetic places), writing its tables between a README's markers.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import degrade, place_images, write_folder

from vizloc.errors import ConfigError
from vizloc.route.baselines import SeqSlamConfig, local_contrast, seqslam, single_frame_best
from vizloc.route.evaluate import README_END, README_START, SUMMARY_END, SUMMARY_START

T, M = 120, 400


def _moving_peak(rate: float, seed: int, peak: float = 2.0, distractor: float = 6.0):
    """``(scores (T, M), truth (T,))``: noise, a peak at ``20 + rate·t`` too weak to stand out
    of 400 key frames of noise in one frame and, in every third frame, a much stronger one at a
    random key frame."""
    rng = np.random.default_rng(seed)
    truth = np.round(20 + rate * np.arange(T)).astype(int)
    k = rng.normal(0.0, 1.0, (T, M))
    k[np.arange(T), truth] += peak
    fooled = np.arange(0, T, 3)
    k[fooled, rng.integers(0, M, fooled.size)] += distractor
    return k, truth


@pytest.mark.parametrize(("rate", "expected"), [(1.0, 1.0), (2.0, 2.0), (2.0, 1.2), (0.7, 1.0)])
def test_seqslam_follows_a_weak_peak_that_the_single_frame_match_loses(
    rate: float, expected: float
) -> None:
    """``expected``: the rate given to SeqSLAM (its velocity search covers 0.5–2× of it)."""
    k, truth = _moving_peak(rate, seed=int(rate * 10))
    cfg = SeqSlamConfig()
    seq = seqslam(k, expected, cfg)
    single = single_frame_best(k)
    after = slice(cfg.seq_len, None)  # once a whole sequence has been seen
    seq_ok = float(np.mean(np.abs(seq[after] - truth[after]) <= 1))
    single_ok = float(np.mean(np.abs(single[after] - truth[after]) <= 1))
    print(f"rate {rate}, told {expected}: seqslam {seq_ok:.3f}, single frame {single_ok:.3f}")
    assert seq_ok >= 0.85  # measured 0.891 … 1.000
    assert single_ok <= 0.3  # the peak is weak against 400 key frames of noise


def test_seqslam_is_causal_each_answer_uses_only_frames_up_to_it() -> None:
    k, _ = _moving_peak(1.0, seed=3)
    full = seqslam(k, 1.0)
    for t in (0, 1, 5, 9, 10, 60, T - 1):
        assert seqslam(k[: t + 1], 1.0)[t] == full[t]


def test_seqslam_with_a_velocity_range_that_excludes_the_truth_is_lost() -> None:
    """The velocity search matters: told 4× the true rate (search 2–8 kf/frame), it fails."""
    k, truth = _moving_peak(1.0, seed=4)
    seq = seqslam(k, 4.0)
    assert float(np.mean(np.abs(seq[10:] - truth[10:]) <= 1)) < 0.5


def test_local_contrast_is_a_windowed_z_score_along_the_key_frames() -> None:
    rng = np.random.default_rng(0)
    k = rng.normal(0.0, 1.0, (3, 50))
    z = local_contrast(k, 5)
    # an affine change of a row's scores leaves its enhanced scores as they were
    np.testing.assert_allclose(local_contrast(3.0 * k + 7.0, 5), z, atol=1e-4)
    # away from the borders: (k - mean) / std over ± 5 key frames
    i = 20
    win = k[1, i - 5 : i + 6]
    assert z[1, i] == pytest.approx((k[1, i] - win.mean()) / win.std(), rel=1e-4)
    assert local_contrast(np.ones((2, 10)), 3).max() == 0.0  # flat scores: no NaN, no spike


@pytest.mark.parametrize(
    ("field", "cfg"),
    [
        ("seq_len", SeqSlamConfig(seq_len=0)),
        ("window", SeqSlamConfig(window=0)),
        ("v_min_rel", SeqSlamConfig(v_min_rel=2.0, v_max_rel=1.0)),
        ("n_velocities", SeqSlamConfig(n_velocities=0)),
    ],
)
def test_seqslam_refuses_impossible_settings_naming_the_field(
    field: str, cfg: SeqSlamConfig
) -> None:
    with pytest.raises(ConfigError) as err:
        seqslam(np.zeros((4, 4)), 1.0, cfg)
    assert err.value.field == field


# --------------------------------------------------------------------------- vizloc eval
GP_FRAMES = 40
NORDLAND_FRAMES = 1030  # the quick pair reads frames [1000, 1300): here 1000 … 1029


def _image_folder(folder: Path, images: list[np.ndarray], skip: int = 0) -> None:
    """``images`` as ``{skip:05d}.png`` …, after ``skip`` frames that are links to the first
    of them (frames the evaluation skips, without writing them)."""
    folder.mkdir(parents=True)
    for j, im in enumerate(images):
        cv2.imwrite(str(folder / f"{skip + j:05d}.png"), im)
    for i in range(skip):
        (folder / f"{i:05d}.png").symlink_to(folder / f"{skip:05d}.png")


@pytest.fixture(scope="module")
def datasets(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A datasets folder laid out like the real one, of distinct synthetic places."""
    root = tmp_path_factory.mktemp("datasets")
    gp = root / "gardens_point_walking"
    places = place_images(GP_FRAMES, seed=0)
    write_folder(gp / "day_left", places)
    write_folder(gp / "day_right", degrade(places, seed=1))
    write_folder(gp / "night_right", degrade(places, seed=2, gain=0.5))
    nord = place_images(NORDLAND_FRAMES - 1000, seed=5)
    _image_folder(root / "nordland_trimmed" / "summer", nord, skip=1000)
    _image_folder(root / "nordland_trimmed" / "winter", degrade(nord, seed=3), skip=1000)
    return root


README = f"""# A page

Before the tables.

{README_START}
old table
{README_END}

Between.

{SUMMARY_START}
old summary
{SUMMARY_END}

After the tables.
"""


def _vizloc(*args: str | Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "vizloc.cli.main", *map(str, args)],
        capture_output=True,
        text=True,
        check=False,
        timeout=300,
    )


def test_vizloc_eval_writes_both_tables_between_the_markers(datasets: Path, tmp_path: Path) -> None:
    readme = tmp_path / "README.md"
    readme.write_text(README, encoding="utf-8")
    table = tmp_path / "table.md"
    r = _vizloc("eval", "--quick", "--data-dir", datasets, "--readme", readme, "--markdown", table)
    assert r.returncode == 0, r.stderr
    text = readme.read_text(encoding="utf-8")
    # what lies outside the markers is kept as it was
    for kept in (
        "# A page\n\nBefore the tables.\n\n",
        "\n\nBetween.\n\n",
        "\n\nAfter the tables.\n",
    ):
        assert kept in text
    assert "old table" not in text and "old summary" not in text
    full = text.split(README_START)[1].split(README_END)[0]
    summary = text.split(SUMMARY_START)[1].split(SUMMARY_END)[0]
    assert full.startswith("\nProduced by `vizloc eval --quick` (seed 0).")
    assert table.read_text(encoding="utf-8") == full.lstrip("\n")
    rows = [line for line in full.splitlines() if line.startswith("| ") and "---" not in line]
    pairs = ("day_left → day_right", "day_right → night_right", "summer → winter [1000, 1300)")
    methods = ("single-frame best match", "SeqSLAM sequence search", "particle filter")
    for pair in pairs:
        for method in methods:
            for scorer in ("combined", "patch-sad", "edge-ncc"):
                hits = [x for x in rows if pair in x and method in x and f" {scorer} " in x]
                assert len(hits) == 1, (pair, method, scorer, rows[:3])
    # distinct places, mildly degraded: the filter with the combined scorer places them all
    for pair in pairs:
        row = next(x for x in rows if pair in x and "particle filter" in x and " combined " in x)
        print(row)
        assert "100.0 %" in row or "100 %" in row, row
    assert all(p.split(" [")[0] in summary for p in pairs), summary


def test_vizloc_eval_refuses_a_readme_without_markers_and_changes_nothing(
    datasets: Path, tmp_path: Path
) -> None:
    """Refused before anything is evaluated (it answers in seconds, not after the tables)."""
    readme = tmp_path / "README.md"
    readme.write_text("# no markers here\n", encoding="utf-8")
    r = _vizloc("eval", "--quick", "--data-dir", datasets, "--readme", readme)
    assert r.returncode == 2, r.stderr
    assert f"{readme}: neither the eval nor the eval-summary markers are there" in r.stderr
    assert readme.read_text(encoding="utf-8") == "# no markers here\n"
    r = _vizloc("eval", "--data-dir", tmp_path / "nowhere")
    assert r.returncode == 2 and "nowhere: datasets folder does not exist" in r.stderr
