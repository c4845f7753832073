"""The step route's fast JSON (orjson over the particle arrays, no pydantic model per request)
says what json.dumps of the StepOut model would."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import orjson
import pytest

from app.kinds.visual import particle_lists, step_body, step_bytes
from app.schemas import Match, StepOut
from vizloc.route.engine import LocalizeConfig, initial_checkpoint, make_context
from vizloc.route.keyframes import KeyframeMap
from vizloc.route.truth import make_truth
from vizloc.route.worker import records_here
from vizloc.run.store import decode_record, encode_record


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_fast_step_json_equals_json_dumps_of_the_lists(dtype: type) -> None:
    rng = np.random.default_rng(0)
    rec = {
        "particles": (rng.normal(size=(2000, 2)) * 100).astype(dtype),
        "log_weights": (rng.normal(size=2000) - 8).astype(dtype),
    }
    body = {"step": 3, "estimate_s_m": 1.5, "top": [{"keyframe": 1, "score": 0.25}]}
    fast = json.loads(step_bytes(body, rec))
    assert fast == json.loads(json.dumps({**body, "particles": particle_lists(rec)}))
    assert json.loads(step_bytes(body, None)) == {**body, "particles": None}


def test_non_finite_log_weights_keep_the_json_dumps_form() -> None:
    rec = {"particles": np.zeros((3, 2)), "log_weights": np.array([0.0, -np.inf, -1.0])}
    text = step_bytes({"step": 0}, rec).decode()
    assert '"log_w": [0.0, -Infinity, -1.0]' in text


def _pydantic_step(rec: dict, km: KeyframeMap, unit: str | None) -> dict:
    """The step body as the route built it before step_body: a StepOut of the raw record."""
    top = [
        Match(keyframe=int(i), score=float(s), s_m=float(km.s_m[i]), frame_index=km.frame_index[i])
        for i, s in zip(rec["top_idx"], rec["top_scores"], strict=True)
    ]
    truth_s = None if rec.get("truth_s_m") is None else float(rec["truth_s_m"])
    truth_xy = None if truth_s is None else km.point_at(np.array([truth_s]))[0].tolist()
    scalars = (
        "step frame_index t_s estimate_s_m estimate_yaw_rad estimate_frame spread_m ess "
        "resampled injected converged localization outside_map standing"
    ).split()
    return StepOut(
        **{name: rec[name] for name in scalars},
        estimate_xy_m=[float(v) for v in rec["estimate_xy_m"]],
        truth_s_m=truth_s,
        truth_frame=rec.get("truth_frame"),
        truth_xy_m=truth_xy,
        error=rec.get("error"),
        error_unit=unit,
        n_particles=int(rec["particles"].shape[0]),
        top=top,
    ).model_dump()


@pytest.mark.parametrize("truth", ["index", None])
def test_step_body_equals_the_pydantic_model_dump_on_every_step_of_a_run(
    route_map: KeyframeMap, route_folders: tuple[Path, Path], truth: str | None
) -> None:
    _, query = route_folders
    ctx = make_context(route_map, LocalizeConfig(), make_truth(route_map, truth, None))
    unit = None if ctx.truth is None else ctx.truth.unit
    records = [rec for rec, _ in records_here(ctx, query, initial_checkpoint(ctx, seed=1))]
    assert len(records) == 120 and any(r["converged"] for r in records)
    for rec in records:
        # the stored form: JSON scalars and read-only arrays, as the route reads them
        stored = decode_record(encode_record(rec))
        body, ref = step_body(stored, route_map, unit), _pydantic_step(stored, route_map, unit)
        assert body == ref
        assert list(body) == list(ref)  # same field order: the same JSON text
        assert orjson.dumps(body) == orjson.dumps(ref)
        assert step_bytes(body, stored) == step_bytes(ref, stored)
