"""A vehicle standing still: query frames that repeat the one where it stopped.

While a vehicle stands, its camera sends the same picture again and again (up to sensor noise,
compression and whatever moves in front of it). Such a frame is no new evidence about the
place, and the vehicle did not move while it was taken. The constant-speed motion model cannot
know that: it would carry the particles on at the speed they had, and after a stop of a few
seconds the estimate would stand metres ahead of the vehicle, waiting for the evidence to pull
it back. So a step whose frame barely differs from the frame where the filter last moved
(:func:`standing`) *holds* the filter instead (:func:`hold`): the particles, their weights and
the localization state stay as they are, and the filter's clock stops (the stop's time is cut
out of its history), so that when the vehicle drives on, it goes on from where it stood at the
speed it had.

"Barely differs" is measured on the scorer's own descriptor, as 1 − the normalised correlation
of this frame's and that frame's. An exact repeat is 0; a standing camera's noise through H.264
(480×270 to 960×540, measured on Gardens Point frames) is at most 0.001 at σ 1 grey level,
0.0025 at σ 2 and 0.006 at σ 3 (0.0044 at σ 2 for the stop of a drive encoded as one video,
``tests/test_stops.py``): a noisier camera's stop is partly held. A frame of the route's next metre differs by 0.07–0.3 (Gardens
Point, Nordland), a frame of the bench's 12 frames/s video drive by at least 0.02, and
Nordland's slowest frames (a summer train creeping into a station, frames 712–728) by 0.008.
``stop_max_change`` is 0.006. The comparison is with the frame where the filter last moved,
not with the one before: a vehicle creeping forward by less than that per frame still adds up
to a step the filter takes.

A map can stand still too: a reference drive that waited at a station holds a run of key frames
that all show the same place. A query that stands at such a place cannot say where along that
run it is, and a query taken in step with the map (Nordland's seasons are aligned frame by
frame, stops included) moves along the run with the map. So a step holds only where the map
moves on: where the key frames around the estimate differ from their neighbours by at least
``stop_map_min_change`` (:func:`keyframe_changes`, computed once per map); before the first fix
it always holds (a repeated frame tells nothing new there either).

A vehicle creeping (a frame differs from the last one by more than ``stop_max_change`` but by
less than ``novelty_change``) is not held, but its frame repeats most of the last one's
evidence: :func:`novelty` is the share that is new, and the update scales the frame's weight by
it, so a chance match of a near-copied picture is not counted again with every copy.
Before the first fix the share is also measured against the query's own pace: a train
slowing into a station sends frames that differ from the one before by 0.025–0.04 where its
usual frames differ by 0.3, and twenty of them matching one key frame of another place by
chance would make a fix there. A frame changing by less than ``novelty_typical_rel`` of the
median change of the last frames (:func:`typical_change`) counts by that share. Gardens
Point's frames never change by less than 0.35 of that median, so a walker's frames count in
full; once localized only the absolute scale applies, and a mode coasts through a slow
stretch as before.

The thresholds are measured on the default scorer's descriptor (``combined``); the other
scorers' descriptors change by other amounts (patch-sad's grey patches barely change while a
Nordland train creeps: the hold cost it 0.5 points on ``vizloc eval``'s Nordland window,
edge-ncc 3), so with them a stop is left to the motion model (:func:`tells_stops`).
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np

from vizloc import pf
from vizloc.route.estimate import estimate_mode, reported_position, top_matches
from vizloc.route.filter_types import FilterState, RouteFilterConfig, RouteModel, Update
from vizloc.route.observation import clean_z

_CHUNK_ROWS = 4096  # key frames normalised at a time by keyframe_changes
_TYPICAL_MIN_FRAMES = 8  # changes typical_change needs before it tells a query's pace


def tells_stops(scorer: Any) -> bool:
    """Whether the stop thresholds hold for ``scorer``'s descriptor (``combined``: they were
    measured on it; with another scorer a stop is left to the motion model)."""
    return bool(getattr(scorer, "tells_stops", False))


def descriptor_of(query: Any) -> np.ndarray:
    """The descriptor of a frame's query (its scoring query carries it as ``descriptor``)."""
    return np.asarray(getattr(query, "descriptor", query))


def unit(descriptor: np.ndarray) -> np.ndarray:
    """``descriptor`` flattened, zero-mean and unit-norm (float32; all zeros if it is flat)."""
    x = np.asarray(descriptor, dtype=np.float64).ravel()
    x = x - x.mean()
    norm = float(np.linalg.norm(x))
    return (x / norm if norm > 0 else np.zeros_like(x)).astype(np.float32)


def keyframe_changes(descriptors: np.ndarray) -> np.ndarray:
    """``(M,)``: 1 − NCC of each key frame's descriptor and its successor's (the last key
    frame's: its predecessor's). 0 for a map of one key frame."""
    m = descriptors.shape[0]
    if m < 2:
        return np.zeros(m)
    flat = descriptors.reshape(m, -1)
    ncc = np.empty(m - 1)
    previous = None
    for lo in range(0, m, _CHUNK_ROWS):
        rows = flat[lo : lo + _CHUNK_ROWS].astype(np.float64)
        rows -= rows.mean(axis=1, keepdims=True)
        norms = np.linalg.norm(rows, axis=1, keepdims=True)
        rows /= np.where(norms > 0, norms, 1.0)  # a flat key frame stays all zeros
        if previous is not None:
            ncc[lo - 1] = float(previous @ rows[0])
        ncc[lo : lo + rows.shape[0] - 1] = np.einsum("ij,ij->i", rows[:-1], rows[1:])
        previous = rows[-1]
    change = 1.0 - ncc
    return np.concatenate([change, change[-1:]])


def change_since_moved(state: FilterState, now: np.ndarray | None) -> float | None:
    """1 − the NCC of this frame (``now``, its :func:`unit` descriptor) and the last frame
    the filter moved on (None: no such frame to compare)."""
    before = state.last_query
    if now is None or before is None or before.shape != now.shape:
        return None
    return 1.0 - float(before @ now)


def novelty(state: FilterState, change: float | None, cfg: RouteFilterConfig) -> float:
    """How much of this frame is new since the last frame the filter moved on, in [0, 1]: its
    ``change`` (:func:`change_since_moved`) over ``novelty_change``, at most 1 (1 without a
    frame to compare, ``change`` None, or with ``novelty_change`` 0). A train creeping into a station sends near-copies
    of one picture: the update scales ω by this, so that a chance match of the picture is not
    counted again with every copy (``RouteFilterConfig.novelty_change``). Before the first fix
    the scale is also relative to the query's own pace (:func:`typical_change`)."""
    if cfg.novelty_change <= 0 or change is None:
        return 1.0
    scale = cfg.novelty_change
    if state.localization == "searching":
        scale = max(scale, cfg.novelty_typical_rel * typical_change(state))
    return float(np.clip(change / scale, 0.0, 1.0))


def typical_change(state: FilterState) -> float:
    """The median change of the last frames the filter moved on (``recent_changes``), or 0
    while fewer than :data:`_TYPICAL_MIN_FRAMES` of them are known."""
    past = state.recent_changes
    if past is None:
        return 0.0
    known = past[np.isfinite(past)]
    return float(np.median(known)) if known.size >= min(_TYPICAL_MIN_FRAMES, past.size) else 0.0


def moved_on(
    state: FilterState, now: np.ndarray | None, change: float | None, cfg: RouteFilterConfig
) -> FilterState:
    """``state`` after a step the filter moved on with the frame ``now``: a stop is measured
    from it, and its ``change`` joins the history :func:`novelty` compares with."""
    history = state.recent_changes
    if change is not None and cfg.novelty_typical_rel > 0:
        n = cfg.novelty_history
        if history is None or history.size != n:
            history = np.full(n, np.nan)
        history = np.concatenate([history[1:], [change]])
    return replace(state, last_query=now, recent_changes=history)


def standing(
    state: FilterState, now: np.ndarray, model: RouteModel, cfg: RouteFilterConfig
) -> bool:
    """Whether this frame (``now``, its :func:`unit` descriptor) shows the vehicle standing
    where the map moves on: the step is then a :func:`hold`."""
    moved = change_since_moved(state, now)
    if cfg.stop_max_change <= 0 or moved is None or moved >= cfg.stop_max_change:
        return False
    change = model.keyframe_change
    if state.localization == "searching" or state.recent is None or change is None:
        return True
    estimate = float(state.recent[-1, 1])
    if not np.isfinite(estimate):
        return True
    j = int(np.clip(np.searchsorted(model.keyframe_s_m, estimate), 0, change.size - 1))
    return bool(np.min(change[max(j - 1, 0) : j + 2]) >= cfg.stop_map_min_change)


def hold(
    state: FilterState,
    dt_s: float,
    z_full: np.ndarray,
    model: RouteModel,
    cfg: RouteFilterConfig,
) -> tuple[FilterState, Update]:
    """A step of a vehicle standing still: the belief unchanged, the clock stopped.

    The particles, weights, AMCL averages and localization state stay; the times in the
    state's history move on by ``dt_s``, so the next step's motion and speed checks see no
    stop. The step reports the belief as it is (``z_full``, this frame's scores, only gives
    the best match that is reported before the first fix).
    """
    shift = max(float(dt_s), 0.0)

    def later(rows: np.ndarray | None) -> np.ndarray | None:
        if rows is None:
            return None
        out = rows.copy()
        out[:, 0] += shift
        return out

    estimate, spread, mass, speed = estimate_mode(state.particles, state.log_w, model, cfg)
    z_clean = clean_z(z_full)
    top = np.zeros(0, dtype=np.int64) if z_clean is None else top_matches(z_clean, cfg.top_inject)
    reported, outside_map = reported_position(
        state.localization, estimate, mass, top, state.left_map, model, cfg
    )
    new_state = replace(
        state,
        t_s=None if state.t_s is None else state.t_s + shift,
        recent=later(state.recent),
        recent_top=later(state.recent_top),
    )
    return new_state, Update(
        estimate_s_m=reported,
        spread_m=spread,
        ess=pf.effective_sample_size(state.log_w),
        resampled=False,
        injected=0,
        converged=state.converged,
        mean_likelihood=float("nan"),
        log_w=state.log_w,
        localization=state.localization,
        outside_map=outside_map,
        mass=mass,
        speed_mps=speed,
        weight=0.0,
    )
