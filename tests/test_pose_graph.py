"""The SE(2) pose-graph optimiser of vizloc.slam.pose_graph."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from vizloc.errors import ConfigError
from vizloc.slam.motion import between, dead_reckon, wrap_angle
from vizloc.slam.pose_graph import Edges, _jacobians, chi2, optimize, residuals


def _random_poses(rng: np.random.Generator, n: int) -> np.ndarray:
    return np.c_[rng.uniform(-5, 5, (n, 2)), rng.uniform(-np.pi, np.pi, n)]


def _consistent_graph(seed: int, n: int = 30) -> tuple[np.ndarray, Edges]:
    """A chain plus random extra edges, every z exactly between its two poses."""
    rng = np.random.default_rng(seed)
    poses = _random_poses(rng, n)
    extra_i = rng.integers(0, n, 15)
    extra_j = (extra_i + rng.integers(2, n - 1, 15)) % n
    i = np.r_[np.arange(n - 1), extra_i]
    j = np.r_[np.arange(1, n), extra_j]
    z = between(poses[i], poses[j])
    info = np.tile(np.diag([100.0, 100.0, 400.0]), (len(i), 1, 1))
    return poses, Edges(i, j, z, info)


def _square_loop(seed: int) -> tuple[np.ndarray, np.ndarray, Edges]:
    """4 × 25 poses on a 25 m square, 1 m steps, 90° left turns at the corners.

    Returns the truth, the dead-reckoned odometry and the edges: 99 odometry edges whose yaw
    carries a 0.01 rad/step bias plus 0.01 rad noise (and 1 cm noise on dx, dy), and one strong
    loop edge from the last node to the first with the true relative pose.
    """
    inc = np.zeros((99, 3))
    inc[:, 0] = 1.0
    inc[np.arange(99) % 25 == 24, 2] = np.pi / 2
    truth = np.vstack([np.zeros(3), dead_reckon(inc, np.zeros(3))])
    rng = np.random.default_rng(seed)
    odo_inc = inc.copy()
    odo_inc[:, 2] += 0.01 + 0.01 * rng.standard_normal(99)
    odo_inc[:, :2] += 0.01 * rng.standard_normal((99, 2))
    odometry = np.vstack([np.zeros(3), dead_reckon(odo_inc, np.zeros(3))])
    i = np.r_[np.arange(99), 99]
    j = np.r_[np.arange(1, 100), 0]
    z = np.vstack([odo_inc, between(truth[99], truth[0])])
    info = np.tile(np.diag([1 / 0.01**2, 1 / 0.01**2, 1 / 0.02**2]), (100, 1, 1))
    info[-1] = 1e6 * np.eye(3)
    return truth, odometry, Edges(i, j, z, info)


def _max_position_error(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.hypot(a[:, 0] - b[:, 0], a[:, 1] - b[:, 1]).max())


def test_square_truth_closes_on_itself() -> None:
    truth, _, _ = _square_loop(0)
    np.testing.assert_allclose(
        truth[[0, 25, 50, 75]][:, :2], [[0, 0], [25, 0], [25, 25], [0, 25]], atol=1e-9
    )
    np.testing.assert_allclose(between(truth[99], truth[0]), [1.0, 0.0, np.pi / 2], atol=1e-9)


def test_consistent_edges_are_a_fixed_point_with_zero_chi2() -> None:
    poses, edges = _consistent_graph(1)
    assert chi2(poses, edges) < 1e-20
    np.testing.assert_allclose(residuals(poses, edges), 0.0, atol=1e-12)
    out, report = optimize(poses, edges, fixed=3)
    np.testing.assert_allclose(out[:, :2], poses[:, :2], atol=1e-9)
    np.testing.assert_allclose(wrap_angle(out[:, 2] - poses[:, 2]), 0.0, atol=1e-9)
    assert report.chi2_before < 1e-20
    assert report.chi2_after <= report.chi2_before
    assert report.iterations <= 1


def test_residual_is_the_error_of_the_measured_increment() -> None:
    poses = np.array([[1.0, 2.0, np.pi / 2], [1.0, 4.0, np.pi / 2]])  # j is 2 m ahead of i
    edges = Edges(np.array([0]), np.array([1]), np.array([[1.5, 0.0, 0.1]]), np.eye(3)[None] * 2)
    r = residuals(poses, edges)
    np.testing.assert_allclose(r, [[0.5 * np.cos(0.1), -0.5 * np.sin(0.1), -0.1]], atol=1e-12)
    assert chi2(poses, edges) == pytest.approx(2 * (0.25 + 0.01))


def test_residual_yaw_is_wrapped_to_minus_pi_exclusive_pi_inclusive() -> None:
    poses = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, np.pi / 2]])
    z = np.array([[0.0, 0.0, -np.pi / 2], [0.0, 0.0, np.pi / 2 + 0.3]])
    edges = Edges(np.array([0, 0]), np.array([1, 1]), z, np.tile(np.eye(3), (2, 1, 1)))
    r = residuals(poses, edges)
    assert r[0, 2] == pytest.approx(np.pi)
    assert r[1, 2] == pytest.approx(-0.3)


def test_analytic_jacobian_matches_finite_differences() -> None:
    rng = np.random.default_rng(7)
    n = 8
    poses = _random_poses(rng, n)
    i = np.array([0, 1, 2, 3, 4, 5, 6, 0, 2, 7, 5])
    j = np.array([1, 2, 3, 4, 5, 6, 7, 4, 6, 1, 0])
    z = np.c_[rng.uniform(-3, 3, (len(i), 2)), rng.uniform(-np.pi, np.pi, len(i))]
    edges = Edges(i, j, z, np.tile(np.eye(3), (len(i), 1, 1)))
    r, a, b = _jacobians(poses, edges)
    np.testing.assert_array_equal(r, residuals(poses, edges))
    numeric = np.zeros((len(i), 3, n, 3))
    analytic = np.zeros_like(numeric)
    h = 1e-6
    for node in range(n):
        for k in range(3):
            plus, minus = poses.copy(), poses.copy()
            plus[node, k] += h
            minus[node, k] -= h
            d = residuals(plus, edges) - residuals(minus, edges)
            d[:, 2] = wrap_angle(d[:, 2])
            numeric[:, :, node, k] = d / (2 * h)
    e = np.arange(len(i))
    analytic[e, :, i, :] += a
    analytic[e, :, j, :] += b
    np.testing.assert_allclose(analytic, numeric, atol=1e-7)
    assert np.abs(analytic).max() > 1.0  # the comparison is not between two zero arrays


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_square_loop_closure_removes_most_of_the_odometry_drift(seed: int) -> None:
    truth, odometry, edges = _square_loop(seed)
    out, report = optimize(odometry, edges)
    drift = _max_position_error(odometry, truth)
    error = _max_position_error(out, truth)
    # Measured: drift 13.3-17.0 m, after optimisation 0.42 / 0.61 / 0.31 m (seeds 0, 1, 2).
    assert drift > 10.0
    assert error < drift / 10
    assert error < 1.0
    assert report.chi2_after < 1e-5 * report.chi2_before
    assert report.chi2_before == pytest.approx(chi2(odometry, edges))
    assert report.chi2_after == pytest.approx(chi2(out, edges))
    assert np.all((out[:, 2] >= -np.pi) & (out[:, 2] < np.pi))


def test_fixed_node_does_not_move_and_inputs_are_not_modified() -> None:
    _, odometry, edges = _square_loop(3)
    copies = [odometry.copy(), edges.i.copy(), edges.j.copy(), edges.z.copy(), edges.info.copy()]
    out, _ = optimize(odometry, edges, fixed=37)
    np.testing.assert_array_equal(out[37], odometry[37])
    assert np.abs(out - odometry).max() > 1.0  # the others did move
    for before, after in zip(
        copies, [odometry, edges.i, edges.j, edges.z, edges.info], strict=True
    ):
        np.testing.assert_array_equal(before, after)
    assert out is not odometry


def test_fixed_node_keeps_its_pose_with_the_yaw_wrapped() -> None:
    poses, edges = _consistent_graph(4, n=10)
    poses[0, 2] += 4 * np.pi
    out, _ = optimize(poses, edges, fixed=0)
    np.testing.assert_allclose(out[0], [poses[0, 0], poses[0, 1], wrap_angle(poses[0, 2])])


def test_zero_iterations_returns_a_wrapped_copy() -> None:
    _, odometry, edges = _square_loop(0)
    out, report = optimize(odometry, edges, iterations=0)
    np.testing.assert_array_equal(out, odometry)
    assert report.iterations == 0
    assert report.chi2_after == report.chi2_before


def _edges(**change: Any) -> Edges:
    fields: dict[str, Any] = {
        "i": np.array([0, 1]),
        "j": np.array([1, 2]),
        "z": np.zeros((2, 3)),
        "info": np.tile(np.eye(3), (2, 1, 1)),
    }
    fields.update(change)
    return Edges(**fields)


def _not_symmetric() -> np.ndarray:
    info = np.tile(np.eye(3), (2, 1, 1))
    info[1, 0, 2] = 0.5
    return info


@pytest.mark.parametrize(
    ("make", "field", "words"),
    [
        (lambda: _edges(i=np.array([[0, 1]])), "edges.i", "1-D"),
        (lambda: _edges(i=np.array([0.0, 1.0])), "edges.i", "integers"),
        (lambda: _edges(j=np.array([1, 2, 0])), "edges.j", "length"),
        (lambda: _edges(j=np.array([1, 1])), "edges.j", "i == j"),
        (lambda: _edges(z=np.zeros((2, 2))), "edges.z", "shape"),
        (lambda: _edges(z=np.array([[0, 0, 0], [0, np.inf, 0.0]])), "edges.z", "finite"),
        (lambda: _edges(info=np.eye(3)), "edges.info", "shape"),
        (lambda: _edges(info=np.full((2, 3, 3), np.nan)), "edges.info", "finite"),
        (lambda: _edges(info=_not_symmetric()), "edges.info", "symmetric"),
        (
            lambda: _edges(info=np.tile(np.diag([1.0, 1.0, -1.0]), (2, 1, 1))),
            "edges.info",
            "positive definite",
        ),
    ],
)
def test_bad_edges_raise_config_error_naming_the_field(
    make: Callable[[], Edges], field: str, words: str
) -> None:
    with pytest.raises(ConfigError) as err:
        make()
    assert err.value.field == field
    assert words in str(err.value)


_POSES = np.zeros((3, 3))


@pytest.mark.parametrize(
    ("call", "field", "words"),
    [
        (lambda: residuals(np.zeros((3, 2)), _edges()), "poses", "(N, 3)"),
        (lambda: chi2(np.zeros((0, 3)), _edges()), "poses", "N ≥ 1"),
        (
            lambda: chi2(np.array([[0, 0, 0], [np.nan, 0, 0], [0, 0, 0]]), _edges()),
            "poses",
            "finite",
        ),
        (lambda: residuals(_POSES, _edges(j=np.array([1, 3]))), "edges.j", "outside 0..2"),
        (lambda: optimize(_POSES, _edges(i=np.array([-1, 1]))), "edges.i", "outside 0..2"),
        (lambda: optimize(_POSES, "edges"), "edges", "Edges"),  # type: ignore[arg-type]
        (lambda: optimize(_POSES, _edges(), fixed=3), "fixed", "0..2"),
        (lambda: optimize(_POSES, _edges(), fixed=1.0), "fixed", "0..2"),  # type: ignore[arg-type]
        (lambda: optimize(_POSES, _edges(), iterations=-1), "iterations", "≥ 0"),
        (lambda: optimize(_POSES, _edges(), tol=float("nan")), "tol", "finite"),
        (lambda: optimize(np.zeros((4, 3)), _edges()), "edges", "fixed node 0"),
    ],
)
def test_bad_arguments_raise_config_error_naming_the_field(
    call: Callable[[], object], field: str, words: str
) -> None:
    with pytest.raises(ConfigError) as err:
        call()
    assert err.value.field == field
    assert words in str(err.value)


def test_ten_thousand_node_chain_with_loop_closures_runs_and_lowers_chi2() -> None:
    n = 10_000
    rng = np.random.default_rng(11)
    inc = np.c_[rng.uniform(0.5, 1.0, n - 1), rng.normal(0, 0.1, n - 1), rng.normal(0, 0.05, n - 1)]
    truth = np.vstack([np.zeros(3), dead_reckon(inc, np.zeros(3))])
    odo_inc = inc + rng.standard_normal((n - 1, 3)) * [0.02, 0.02, 0.005]
    odometry = np.vstack([np.zeros(3), dead_reckon(odo_inc, np.zeros(3))])
    loop_i = rng.choice(n, 10, replace=False)
    loop_j = (loop_i + rng.integers(100, n - 100, 10)) % n
    i = np.r_[np.arange(n - 1), loop_i]
    j = np.r_[np.arange(1, n), loop_j]
    z = np.vstack([odo_inc, between(truth[loop_i], truth[loop_j])])
    info = np.tile(np.diag([2500.0, 2500.0, 40000.0]), (len(i), 1, 1))
    out, report = optimize(odometry, Edges(i, j, z, info), iterations=3)
    assert out.shape == (n, 3)
    assert np.isfinite(out).all()
    assert 1 <= report.iterations <= 3
    # Measured: χ² 8.1e7 → 22.7 in 3 solves (undamped Gauss-Newton steps). Damping from the
    # first step (λ = 1e-6 · diag H) left 2.3e3 here: it holds back the chain's global modes.
    assert report.chi2_after < 1e-5 * report.chi2_before
