"""The automatic bookmarks of a run (vizloc.run.events) on hand-made signals."""

from __future__ import annotations

import numpy as np

from vizloc.run.events import Signals, find_events, tolerance_events


def _signals(**kw: object) -> Signals:
    n = 12
    base: dict[str, object] = {
        "state": None,
        "position_m": np.arange(n, dtype=float),
        "truth_m": None,
        "error": np.full(n, np.nan),
        "tolerance": None,
        "unit": "m",
        "jump_m": None,
        "loops": np.zeros((0, 2), dtype=np.int64),
    }
    base.update(kw)
    return Signals(**base)  # type: ignore[arg-type]


def test_state_changes_give_localized_lost_and_recovered() -> None:
    state = np.array(["searching"] * 3 + ["localized"] * 3 + ["lost"] * 3 + ["localized"] * 3)
    got = [(e.step, e.kind) for e in find_events(_signals(state=state))]
    assert got == [(3, "localized"), (6, "lost"), (9, "recovered")]


def test_a_jump_counts_only_while_localized_and_a_truth_jump_is_a_kidnap() -> None:
    pos = np.array([0, 1, 2, 50, 51, 52, 53, 200, 201, 202, 203, 204], dtype=float)
    truth = pos.copy()
    truth[7:] = 300 + np.arange(5)
    state = np.array(["searching"] * 5 + ["localized"] * 7)
    events = find_events(_signals(state=state, position_m=pos, truth_m=truth, jump_m=10.0))
    got = [(e.step, e.kind) for e in events]
    # the jump at step 3 happens while searching: not a relocalization
    assert (3, "jump") not in got
    assert (7, "jump") in got and (3, "kidnapped") in got and (7, "kidnapped") in got
    jump = next(e for e in events if e.kind == "jump")
    assert jump.caption == "estimate jumped 147 m"


def test_tolerance_crossings_need_to_hold_and_noise_gives_one_event() -> None:
    err = np.array([9, 8, 1, 1, 1, 3, 1, 1, 1, 5, 6, 7, 1, 5], dtype=float)
    events = tolerance_events(err, 2.0, "m", min_hold=3)
    # starts above (no event), within from step 2 (the single 3 at step 5 does not hold),
    # above from step 9; the lone 1 at step 12 does not hold three steps
    assert [(e.step, e.kind) for e in events] == [(2, "error_below"), (9, "error_above")]
    assert events[1].caption == "error above the tolerance (5 m, ±2)"


def test_unknown_errors_keep_their_side_and_loops_are_listed() -> None:
    err = np.array([5, np.nan, 1, np.nan, 1, 1, np.nan, 4, 4, 4, np.nan, np.nan])
    loops = np.array([[10, 2]])
    events = find_events(_signals(error=err, tolerance=2.0, loops=loops))
    assert [(e.step, e.kind) for e in events] == [
        (2, "error_below"),
        (7, "error_above"),
        (10, "loop_closed"),
    ]
    assert events[-1].caption == "loop closed on step 2"


def test_a_state_must_hold_to_count() -> None:
    state = np.array(
        ["searching"] * 2 + ["localized"] * 4 + ["lost"] + ["localized"] * 3 + ["lost"] * 2
    )
    got = [(e.step, e.kind) for e in find_events(_signals(state=state))]
    # the one-step loss at 6 is no event; the loss at 10 holds to the end of the run
    assert got == [(2, "localized"), (10, "lost")]


def test_leaving_the_map_after_a_fix_is_an_event_and_a_margin_before_one_is_not() -> None:
    state = np.array(["searching"] * 3 + ["localized"] * 4 + ["lost"] * 5)
    outside = np.zeros(12, dtype=int)
    outside[[0, 1]] = 1  # before the first fix: a mode in the margin, no vehicle that left
    outside[8:] = 1  # after it: off the map to the end of the run
    events = find_events(_signals(state=state, outside=outside))
    assert [(e.step, e.kind) for e in events] == [(3, "localized"), (7, "lost"), (8, "left_map")]
    assert events[-1].caption == "left the map: beyond its end"
    outside[8:] = -1
    assert find_events(_signals(state=state, outside=outside))[-1].caption == (
        "left the map: before its start"
    )
    blip = np.zeros(12, dtype=int)
    blip[9] = 1  # one step beyond an end does not hold
    assert all(e.kind != "left_map" for e in find_events(_signals(state=state, outside=blip)))
