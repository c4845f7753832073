"""The step route's fast JSON (orjson over the particle arrays) says what json.dumps would."""

from __future__ import annotations

import json

import numpy as np
import pytest

from app.routes.steps import particle_lists, step_bytes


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
