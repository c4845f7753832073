"""Baselines for the accuracy tables, computed from the full score matrix K ``(T, M)``.

* Single-frame best match — the thesis's "map image match determination" (§3.2.6): the key
  frame with the highest K(t), frame by frame, with no memory.
* SeqSLAM-style sequence search (Milford & Wyeth, ICRA 2012), causal: local contrast
  enhancement of K along the key-frame axis (z-score in a window of ±``window`` key frames), then
  for each query frame t the straight trajectory through the last ``seq_len`` frames with the
  best summed enhanced score, over a range of velocities (key frames per query frame)::

      S(t, i, v) = mean_j  K̂(t - j, i - v j),   j = 0 … seq_len - 1
      i*(t) = argmax_{i, v} S(t, i, v)
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from vizloc.errors import ConfigError


@dataclass(frozen=True)
class SeqSlamConfig:
    """seq_len: frames in a sequence; window: ± key frames of the local contrast enhancement;
    v_min_rel, v_max_rel, n_velocities: the velocity search, multiples of the expected rate."""

    seq_len: int = 10
    window: int = 10
    v_min_rel: float = 0.5
    v_max_rel: float = 2.0
    n_velocities: int = 13

    def validate(self) -> None:
        if self.seq_len < 1:
            raise ConfigError("seq_len", "must be >= 1")
        if self.window < 1:
            raise ConfigError("window", "must be >= 1")
        if not 0 <= self.v_min_rel < self.v_max_rel:
            raise ConfigError("v_min_rel", "need 0 <= v_min_rel < v_max_rel")
        if self.n_velocities < 1:
            raise ConfigError("n_velocities", "must be >= 1")


def single_frame_best(scores: np.ndarray) -> np.ndarray:
    """``(T,)`` index of the best-scoring key frame of each row of ``scores`` ``(T, M)``."""
    return np.argmax(np.asarray(scores), axis=1)


def local_contrast(scores: np.ndarray, window: int) -> np.ndarray:
    """Z-score of each element of ``(T, M)`` within ±window key frames of its own row."""
    k = np.asarray(scores, dtype=np.float32)
    size = (2 * window + 1, 1)  # cv2 sizes are (width along M, height along T)
    mean = cv2.blur(k, size, borderType=cv2.BORDER_REFLECT)
    mean_sq = cv2.blur(k * k, size, borderType=cv2.BORDER_REFLECT)
    std = np.sqrt(np.maximum(mean_sq - mean * mean, 0.0))
    floor = max(float(np.median(std)) * 1e-3, 1e-9)
    return (k - mean) / np.maximum(std, floor)


def seqslam(
    scores: np.ndarray, rate_kf_per_frame: float, cfg: SeqSlamConfig = SeqSlamConfig()
) -> np.ndarray:
    """``(T,)`` key-frame index chosen by causal sequence search over ``scores`` ``(T, M)``.

    ``rate_kf_per_frame`` is the expected number of key frames passed per query frame (the map
    drive's speed × the query frame interval / the key-frame spacing).
    """
    cfg.validate()
    khat = local_contrast(scores, cfg.window)
    t_len, m = khat.shape
    best_val = np.full(t_len, -np.inf)
    best_idx = np.zeros(t_len, dtype=np.int64)
    for v in np.linspace(cfg.v_min_rel, cfg.v_max_rel, cfg.n_velocities) * rate_kf_per_frame:
        total = np.zeros((t_len, m), dtype=np.float64)
        count = np.zeros((t_len, m), dtype=np.float64)
        for j in range(min(cfg.seq_len, t_len)):
            shift = round(v * j)
            if shift >= m:
                break
            # element (t, i) gets khat[t - j, i - shift]
            total[j:, shift:] += khat[: t_len - j, : m - shift]
            count[j:, shift:] += 1.0
        mean = np.where(count > 0, total / np.maximum(count, 1.0), -np.inf)
        # Prefer full-length sequences: weight by the fraction of the sequence seen.
        full = min(cfg.seq_len, t_len)
        score = mean * np.sqrt(count / full)
        i = np.argmax(score, axis=1)
        val = score[np.arange(t_len), i]
        better = val > best_val
        best_val[better] = val[better]
        best_idx[better] = i[better]
    return best_idx
