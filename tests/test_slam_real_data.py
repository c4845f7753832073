"""Regression floors of PF-SLAM on short prefixes of the real logs (whole-log numbers: bench/slam.py).

The data is found through ``datasets_root()``; a missing dataset fails the test loudly.
"""

from __future__ import annotations

import itertools

import numpy as np

from vizloc.io.datasets import datasets_root
from vizloc.slam.evaluate import ate_rmse, map_agreement
from vizloc.slam.grid import map_from_poses
from vizloc.slam.logs import add_odometry_noise, open_log
from vizloc.slam.pf_slam import SlamConfig, run

# Ceilings a couple of centimetres over the figures measured (seed 0, printed by the tests):
# Intel raw 300 scans 0.081 m, CARMEN intel-corrected 150 scans with odometry noise 0.138 m.
SLAM_INTEL_RAW_ATE_M = 0.10
SLAM_CARMEN_ATE_M = 0.15


def _intel_raw():
    path = datasets_root() / "intel_lab_raw" / "intel_raw_scans_odometry.npz"
    assert path.is_file(), f"{path} is missing"
    return path


def test_intel_raw_reader_yields_all_scans_with_the_174_matched_truths() -> None:
    path = _intel_raw()
    scans, info = open_log(path)
    scans = list(scans)
    assert info.n_scans == len(scans) == 2726
    assert sum(s.truth_pose is not None for s in scans) == 174
    odo = np.loadtxt(path.parent / "intel_ODO.txt")
    np.testing.assert_allclose(scans[1000].odom_increment, odo[999], atol=1e-6)
    assert scans[0].ranges_m.shape == (180,)


def test_intel_raw_prefix_slam_beats_dead_reckoning() -> None:
    scans, _ = open_log(_intel_raw())
    est, dr, truth = [], [], []
    for _, rec in run(itertools.islice(scans, 300), SlamConfig(), np.random.default_rng(0)):
        if rec.truth_pose is not None:
            est.append(rec.best_pose[:2])
            dr.append(rec.dead_reckoning[:2])
            truth.append(rec.truth_pose[:2])
    assert len(truth) == 16
    slam, _ = ate_rmse(np.array(est), np.array(truth))
    dead, _ = ate_rmse(np.array(dr), np.array(truth))
    print(f"intel raw 300 scans: ATE slam {slam:.3f} m, dead reckoning {dead:.3f} m")
    assert dead > 3.0  # the raw odometry drifts by metres within 300 scans
    assert slam < SLAM_INTEL_RAW_ATE_M


def test_carmen_intel_prefix_with_odometry_noise_tracks_the_corrected_poses() -> None:
    log = datasets_root() / "carmen_2d_laser" / "intel-corrected.log.gz"
    scans, info = open_log(log)
    assert info.truth
    noisy = add_odometry_noise(itertools.islice(scans, 150), 0.03, 0.01, np.random.default_rng(1))
    cfg = SlamConfig()
    steps, grid = [], None
    for st, rec in run(noisy, cfg, np.random.default_rng(0)):
        steps.append(rec)
        grid = st.grid
    assert grid is not None
    est = np.array([s.best_pose for s in steps])
    truth = np.array([s.truth_pose for s in steps])
    dr = np.array([s.dead_reckoning for s in steps])
    slam, al = ate_rmse(est[:, :2], truth[:, :2])
    dead, _ = ate_rmse(dr[:, :2], truth[:, :2])
    print(f"carmen intel 150 scans: ATE slam {slam:.3f} m, dead reckoning {dead:.3f} m")
    assert slam < SLAM_CARMEN_ATE_M
    assert dead > 2 * slam
    scans2, _ = open_log(log)
    ref = map_from_poses(itertools.islice(scans2, 150), list(truth), cfg.grid)
    agree = map_agreement(grid, ref, al)
    assert agree.agreement > 0.9
