"""The automatic bookmarks of a run: the steps worth jumping to, found from its per-step values.

A run kind gathers its :class:`Signals` from its store (``event_signals(store)`` in the kind's
module: :mod:`vizloc.route.run`, :mod:`vizloc.slam.run_slam`); :func:`find_events` turns them
into :class:`Event` values, in step order. What is found:

``localized``
    the filter says it knows where it is for the first time (``searching`` → ``localized``);
``lost``, ``recovered``
    a fix is lost (``localized`` → ``lost``), and found again (``lost`` → ``localized``);
    like the tolerance events below, a state must hold ``min_hold`` steps to count;
``left_map``
    the filter says the vehicle is beyond an end of the map (``outside_map``), after a first
    fix, and that holds ``min_hold`` steps: it drove off the mapped route;
``jump``
    the estimate moves by more than ``jump`` between two consecutive steps while the filter
    says it is localized (a relocalization: the particles took another place);
``kidnapped``
    the truth moves by more than ``jump`` between two consecutive steps (the vehicle was
    carried elsewhere, or the query stream was cut);
``error_above``, ``error_below``
    the error against the truth crosses the tolerance, upwards and back; a side must hold for
    ``min_hold`` steps to count, so noise around the tolerance gives one event, not dozens;
``loop_closed``
    a SLAM loop closure: the trajectory before the step was corrected.

Positions are in metres, errors in the run's ``unit`` (metres, or frames for frame-index
truth); NaN where a step has none.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

KINDS = (
    "localized",
    "lost",
    "recovered",
    "left_map",
    "jump",
    "kidnapped",
    "error_above",
    "error_below",
    "loop_closed",
)


@dataclass(frozen=True)
class Signals:
    """A run's per-step values that events are found in (``T`` steps).

    state: ``(T,)`` str, ``searching`` / ``localized`` / ``lost`` (None: the kind has none).
    position_m: ``(T, D)`` the estimate [m] (D = 1: arc length along a route; 2: map x, y).
    truth_m: ``(T, D)`` the truth [m], NaN where unknown (None: the run has no truth).
    error: ``(T,)`` the error against the truth in ``unit``, NaN where unknown.
    tolerance: what counts as right, in ``unit`` (None: no tolerance events).
    jump_m: a move between two steps above this is a jump [m] (None: no jump events).
    loops: ``(L, 2)`` int rows ``(step, old step)`` of the loop closures.
    outside: ``(T,)`` int, the vehicle is before the map's start (-1), beyond its end (+1) or
        on it (0) (None: the kind has no ends).
    """

    state: np.ndarray | None
    position_m: np.ndarray
    truth_m: np.ndarray | None
    error: np.ndarray
    tolerance: float | None
    unit: str | None
    jump_m: float | None
    loops: np.ndarray
    outside: np.ndarray | None = None


@dataclass(frozen=True)
class Event:
    """One bookmark: its step, its kind (one of :data:`KINDS`) and a caption."""

    step: int
    kind: str
    caption: str

    def as_dict(self) -> dict[str, Any]:
        return {"step": self.step, "kind": self.kind, "caption": self.caption}


def _num(v: float, unit: str | None) -> str:
    return f"{v:.3g} {unit or ''}".strip()


def held_changes(values: np.ndarray, min_hold: int) -> list[tuple[int, Any]]:
    """Where ``values`` ``(T,)`` changes to a value it then keeps ``min_hold`` steps (the last
    stretch of the run counts however short): ``(index, value)`` pairs, the first value at
    index 0 included. Shorter stretches are skipped: the value held goes on through them."""
    if values.size == 0:
        return []
    starts = np.flatnonzero(np.r_[True, values[1:] != values[:-1]])
    lengths = np.diff(np.r_[starts, values.size])
    out: list[tuple[int, Any]] = [(0, values[0])]
    last = starts.size - 1
    for i in np.flatnonzero((lengths >= min_hold) | (np.arange(starts.size) == last)).tolist():
        k = int(starts[i])
        if values[k] != out[-1][1]:
            out.append((k, values[k]))
    return out


def state_events(state: np.ndarray, min_hold: int = 1) -> list[Event]:
    """Changes of the localization state that hold ``min_hold`` steps (:func:`held_changes`):
    localized, lost, recovered."""
    out: list[Event] = []
    ever = False
    for k, now in held_changes(np.asarray(state).astype(str), min_hold):
        if now == "localized":
            kind = "recovered" if ever else "localized"
            ever = True
            out.append(Event(k, kind, "fix found again" if kind == "recovered" else "localized"))
        elif now == "lost" and k > 0:
            out.append(Event(k, "lost", "fix lost"))
    return out


def left_map_events(outside: np.ndarray, state: np.ndarray | None, min_hold: int) -> list[Event]:
    """Where the vehicle goes beyond an end of the map (``outside`` ``(T,)``: -1, 0, +1) after
    a first fix (``state`` ``localized`` at an earlier step, when given) and stays beyond that
    end ``min_hold`` steps."""
    fixed = (
        np.ones(outside.size, dtype=bool)
        if state is None
        else np.maximum.accumulate(np.asarray(state).astype(str) == "localized")
    )
    out: list[Event] = []
    for k, side in held_changes(np.sign(np.asarray(outside, dtype=np.int64)), min_hold):
        if side and fixed[k]:
            where = "beyond its end" if side > 0 else "before its start"
            out.append(Event(k, "left_map", f"left the map: {where}"))
    return out


def jump_events(
    values_m: np.ndarray, limit_m: float, kind: str, mask: np.ndarray | None
) -> list[Event]:
    """Steps where ``values_m`` ``(T, D)`` moved by more than ``limit_m`` since the step before
    (only where ``mask`` holds at both steps, when given)."""
    values = values_m.reshape(values_m.shape[0], -1)
    if values.shape[0] < 2:
        return []
    d = np.linalg.norm(np.diff(values, axis=0), axis=1)
    ok = np.isfinite(d) & (d > limit_m)
    if mask is not None:
        ok &= mask[1:] & mask[:-1]
    what = "estimate jumped" if kind == "jump" else "truth jumped (kidnapped)"
    return [Event(int(k) + 1, kind, f"{what} {_num(float(d[k]), 'm')}") for k in np.flatnonzero(ok)]


def tolerance_events(
    error: np.ndarray, tolerance: float, unit: str | None, min_hold: int
) -> list[Event]:
    """Crossings of the tolerance by ``error`` ``(T,)``: where the side (above or within) of
    the known errors changes and holds ``min_hold`` known errors (:func:`held_changes`; NaN
    steps keep the side they are on). The run starts on the side of its first known error.
    """
    known = np.flatnonzero(np.isfinite(error))
    out: list[Event] = []
    for i, above in held_changes(error[known] > tolerance, min_hold)[1:]:
        k = int(known[i])
        kind, rel = ("error_above", "above") if above else ("error_below", "within")
        text = f"error {rel} the tolerance ({_num(float(error[k]), unit)}, ±{tolerance:g})"
        out.append(Event(k, kind, text))
    return out


def find_events(sig: Signals, min_hold: int = 3) -> list[Event]:
    """Every event of a run's signals (see the module docstring), in step order."""
    out: list[Event] = []
    localized = None
    if sig.state is not None:
        out += state_events(sig.state, min_hold)
        localized = sig.state == "localized"
    if sig.outside is not None:
        out += left_map_events(sig.outside, sig.state, min_hold)
    if sig.jump_m is not None:
        out += jump_events(sig.position_m, sig.jump_m, "jump", localized)
        if sig.truth_m is not None:
            out += jump_events(sig.truth_m, sig.jump_m, "kidnapped", None)
    if sig.tolerance is not None and np.isfinite(sig.error).any():
        out += tolerance_events(sig.error, sig.tolerance, sig.unit, min_hold)
    for step, old in sig.loops.reshape(-1, 2).tolist():
        out.append(Event(int(step), "loop_closed", f"loop closed on step {int(old)}"))
    order = {kind: i for i, kind in enumerate(KINDS)}
    return sorted(out, key=lambda e: (e.step, order[e.kind]))
