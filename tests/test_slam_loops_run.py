"""Loop closure through a whole run: the store's records, the exports, the dashboard's series."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from app.kinds.slam import slam_series, slam_step_json
from app.scene_slam import show_slam
from app.scene_views import Presenter
from app.testing import free_port
from vizloc.run.store import RunStore
from vizloc.slam.params import config_from_mapping
from vizloc.slam.pf_slam import SlamStep
from vizloc.slam.replay import grid_at
from vizloc.slam.room import box_room, loop_poses, simulate, write_carmen
from vizloc.slam.run_slam import OdometryNoise, run_slam

# three laps of the room; any disagreement bends the trajectory (thresholds 0) so that loop
# closures happen on this small world
LOOPS = {
    "min_gap_m": 9.0,
    "submap_m": 3.0,
    "radius_m": 3.0,
    "min_correction_m": 0.0,
    "min_correction_rad": 0.0,
}


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp("loops")
    truth = np.vstack([loop_poses(40)] * 3)
    log = write_carmen(tmp / "room-corrected.log", truth, simulate(truth, box_room()))
    cfg = config_from_mapping({"loops": LOOPS})
    out = tmp / "run"
    metrics = run_slam(log, out, cfg, seed=0, odometry_noise=OdometryNoise(0.05, 0.03))
    assert metrics["loop_closures"] > 0
    return out


def _records(run: Path) -> list[dict[str, Any]]:
    with RunStore.open(run / "store") as store:
        return [store.read(k) for k in range(len(store))]


def test_the_final_trajectory_is_the_last_closures_poses_then_the_estimates(run_dir: Path) -> None:
    recs = _records(run_dir)
    closing = [k for k, r in enumerate(recs) if r["corrected_poses"] is not None]
    assert closing and closing[0] >= 29  # 9 m of path at 0.31 m a scan
    last = closing[-1]
    corrected = np.asarray(recs[last]["corrected_poses"])
    assert corrected.shape == (last + 1, 3)
    np.testing.assert_allclose(corrected[-1], recs[last]["best_pose"])
    assert 0 <= recs[last]["loop_step"] < last - 28
    with (run_dir / "trajectory.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    xy = np.array([[float(r["x_m"]), float(r["y_m"])] for r in rows])
    np.testing.assert_allclose(xy[: last + 1], corrected[:, :2], atol=1e-6)
    after = np.array([r["best_pose"][:2] for r in recs[last + 1 :]])
    np.testing.assert_allclose(xy[last + 1 :], after, atol=1e-6)
    # a record round-trips with its correction
    step = SlamStep.from_record(recs[last])
    np.testing.assert_array_equal(step.corrected_poses, corrected)
    assert step.loop_step == recs[last]["loop_step"]


def test_metrics_give_the_final_and_the_online_ate(run_dir: Path) -> None:
    m = json.loads((run_dir / "metrics.json").read_text())
    assert m["loop_closures"] >= 1
    assert m["ate_rmse_m"] < 0.1 and m["ate_rmse_online_m"] < 0.1
    assert m["ate_rmse_m"] != m["ate_rmse_online_m"]
    assert m["ate_rmse_dead_reckoning_m"] > 3 * m["ate_rmse_m"]


def test_the_redrawn_map_replays_from_the_store(run_dir: Path) -> None:
    recs = _records(run_dir)
    k = next(k for k, r in enumerate(recs) if r["corrected_poses"] is not None)
    with RunStore.open(run_dir / "store") as store:
        before, after = grid_at(store, k - 1), grid_at(store, k)
    assert before.shape == after.shape
    assert int((before.units != after.units).sum()) > 0


def test_the_dashboard_series_and_step_carry_the_closures(run_dir: Path) -> None:
    recs = _records(run_dir)
    with RunStore.open(run_dir / "store") as store:
        series = slam_series(store)
        closing = [k for k, r in enumerate(recs) if r["corrected_poses"] is not None]
        assert [c["step"] for c in series["closures"]] == closing
        for c in series["closures"]:
            assert len(c["xy"]) == c["step"] + 1
            assert c["old_step"] == recs[c["step"]]["loop_step"]
            np.testing.assert_allclose(
                c["xy"], np.asarray(recs[c["step"]]["corrected_poses"])[:, :2], atol=1e-4
            )
        k = closing[0]
        assert (
            slam_step_json(store, k, store.read(k), False)["loop_closed_with"]
            == recs[k]["loop_step"]
        )
        assert slam_step_json(store, 1, store.read(1), False)["loop_closed_with"] is None


def test_the_viser_slam_trail_follows_the_corrections(run_dir: Path) -> None:
    recs = _records(run_dir)
    c = next(k for k, r in enumerate(recs) if r["corrected_poses"] is not None)
    online = np.array([r["best_pose"][:2] for r in recs])
    corrected = np.asarray(recs[c]["corrected_poses"])[:, :2]
    assert np.abs(corrected - online[: c + 1]).max() > 1e-3  # the closure moved the path
    presenter = Presenter("127.0.0.1", free_port())
    try:
        with RunStore.open(run_dir / "store") as store:
            n = len(store)
            show_slam(presenter, "loops", store, c - 1, n)
            layers = presenter.layers
            assert layers is not None
            before = np.asarray(layers._trails["slam"].drawn())[:, 1, :2]
            np.testing.assert_allclose(before[: c - 1], online[1:c], atol=1e-4)
            show_slam(presenter, "loops", store, c, n)
            at = np.asarray(layers._trails["slam"].drawn())[:, 1, :2]
            np.testing.assert_allclose(at[:c], corrected[1:], atol=1e-4)
            # past the last closure: its poses, then the estimates after it
            last = max(k for k, r in enumerate(recs) if r["corrected_poses"] is not None)
            show_slam(presenter, "loops", store, n - 1, n)
            end = np.asarray(layers._trails["slam"].drawn())[:, 1, :2]
            final = np.asarray(recs[last]["corrected_poses"])[:, :2]
            np.testing.assert_allclose(end[:last], final[1:], atol=1e-4)
            np.testing.assert_allclose(end[last:], online[last + 1 :], atol=1e-4)
    finally:
        presenter.stop()
