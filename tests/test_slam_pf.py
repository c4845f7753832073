"""The PF-SLAM filter of vizloc.slam.pf_slam on a generated room: determinism, tracking, records."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from vizloc.errors import ConfigError, InputError
from vizloc.run.store import RunStore
from vizloc.slam.evaluate import ate_rmse
from vizloc.slam.grid import GridConfig
from vizloc.slam.logs import add_odometry_noise
from vizloc.slam.params import config_from_mapping, load_params
from vizloc.slam.pf_slam import SlamConfig, SlamStep, initial_state, run, step
from vizloc.slam.room import box_room, loop_poses, simulate

CFG = SlamConfig(n_particles=20, grid=GridConfig(initial_size_m=12.0, free_ray_max_m=12.0))


def _scans(n: int = 40, noise: tuple[float, float] = (0.02, 0.01), seed: int = 11) -> list:
    truth = loop_poses(n)
    scans = simulate(truth, box_room(), n_beams=180, max_range_m=30.0)
    return list(add_odometry_noise(iter(scans), *noise, np.random.default_rng(seed)))


def _run(scans: list, seed: int, cfg: SlamConfig = CFG) -> tuple[list[SlamStep], object]:
    out, last = [], None
    for st, rec in run(scans, cfg, np.random.default_rng(seed)):
        out.append(rec)
        last = st
    return out, last


def test_same_seed_gives_the_same_run_bit_for_bit() -> None:
    scans = _scans(25)
    a, sa = _run(scans, seed=3)
    b, sb = _run(scans, seed=3)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x.particles, y.particles)
        np.testing.assert_array_equal(x.log_w, y.log_w)
        np.testing.assert_array_equal(x.grid_delta.index, y.grid_delta.index)
    np.testing.assert_array_equal(sa.grid.units, sb.grid.units)
    c, _ = _run(scans, seed=4)
    assert not np.array_equal(a[-1].particles, c[-1].particles)


def test_filter_tracks_a_noisy_loop_far_better_than_dead_reckoning() -> None:
    scans = _scans(60, noise=(0.03, 0.02))
    steps, _ = _run(scans, seed=0)
    truth = np.array([s.truth_pose for s in scans])[:, :2]
    slam_ate, _ = ate_rmse(np.array([s.best_pose for s in steps])[:, :2], truth)
    dr_ate, _ = ate_rmse(np.array([s.dead_reckoning for s in steps])[:, :2], truth)
    assert dr_ate > 0.1
    assert slam_ate < 0.05
    assert slam_ate < dr_ate / 3


def test_step_leaves_its_input_state_unchanged() -> None:
    scans = _scans(3)
    st = initial_state(CFG)
    st, _ = step(st, scans[0], CFG, np.random.default_rng(0))
    before = (st.particles.copy(), st.log_w.copy(), st.grid.units.copy())
    step(st, scans[1], CFG, np.random.default_rng(0))
    np.testing.assert_array_equal(st.particles, before[0])
    np.testing.assert_array_equal(st.log_w, before[1])
    np.testing.assert_array_equal(st.grid.units, before[2])


def test_weights_stay_normalised_and_resampling_follows_the_ess() -> None:
    steps, _ = _run(_scans(20), seed=1)
    for s in steps:
        assert abs(np.exp(s.log_w).sum() - 1.0) < 1e-9
        assert 1.0 <= s.ess <= CFG.n_particles + 1e-9
        assert s.resampled == (s.index > 0 and s.ess < CFG.resample_ess_fraction * CFG.n_particles)


def test_step_record_round_trips_through_the_run_store(tmp_path: Path) -> None:
    steps, _ = _run(_scans(4), seed=0)
    with RunStore.create(tmp_path / "s", {"kind": "slam"}) as store:
        for s in steps:
            store.append(s.to_record(), compress=("grid_delta_gaps",))
    with RunStore.open(tmp_path / "s") as store:
        back = SlamStep.from_record(store.read(2))
    want = steps[2]
    np.testing.assert_array_equal(back.particles, want.particles)
    np.testing.assert_array_equal(back.grid_delta.index, want.grid_delta.index)
    np.testing.assert_array_equal(back.grid_delta.units, want.grid_delta.units)
    np.testing.assert_array_equal(back.truth_pose, want.truth_pose)
    assert (back.best_index, back.resampled, back.grid_delta.shape) == (
        want.best_index,
        want.resampled,
        want.grid_delta.shape,
    )


def test_config_errors_name_the_parameter() -> None:
    with pytest.raises(ConfigError, match="n_particles"):
        SlamConfig(n_particles=0)
    with pytest.raises(ConfigError, match=r"grid\.cel_m"):
        config_from_mapping({"grid": {"cel_m": 0.1}})
    with pytest.raises(ConfigError, match="beta"):
        config_from_mapping({"beta": "high"})


def test_parameter_files_toml_and_json(tmp_path: Path) -> None:
    toml = tmp_path / "p.toml"
    toml.write_text("n_particles = 7\n[grid]\ncell_m = 0.1\n[match]\nshifts_yaw = 5\n")
    cfg = load_params(toml)
    assert (cfg.n_particles, cfg.grid.cell_m, cfg.match.shifts_yaw) == (7, 0.1, 5)
    assert cfg.match.shifts_xy == SlamConfig().match.shifts_xy
    js = tmp_path / "p.json"
    js.write_text(json.dumps({"beta": 2}))
    assert load_params(js).beta == 2.0
    bad = tmp_path / "bad.json"
    bad.write_text('{\n "beta": 1,\n oops\n}')
    with pytest.raises(InputError) as err:
        load_params(bad)
    assert err.value.line == 3 and err.value.path == str(bad)
    assert dataclasses.asdict(cfg)["grid"]["cell_m"] == 0.1


def test_motion_prior_is_zero_at_the_prediction_and_quadratic_around_it() -> None:
    from vizloc.slam.pf_slam import motion_penalty

    cfg = SlamConfig(n_particles=2, beta=0.5)
    means = np.zeros((2, 3))
    particles = np.array([[0.0, 0.0, 0.0], [0.05, 0.0, 0.0]])  # the second is one cell ahead
    inc = np.array([1.0, 0.0, 0.0])
    pen = motion_penalty(particles, means, inc, cfg, cfg.match)
    assert pen.shape == (2, 9, 9, 9)
    assert pen[0, :, 4, 4].max() == 0.0  # no shift from the prediction: no penalty, any yaw
    assert pen[1, 0, 4, 3] == 0.0  # shifting the second particle one cell back
    s_xy = cfg.motion.sigma_xy_m + cfg.motion.alpha_xy * 1.0
    assert pen[0, 0, 4, 5] == pytest.approx(255 / 0.5 * 0.5 * (0.05 / s_xy) ** 2)
