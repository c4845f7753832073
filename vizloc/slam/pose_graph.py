"""2-D pose-graph optimisation: the SE(2) poses that best agree with relative-pose measurements.

The graph's nodes are poses ``p_k = (x_k, y_k, θ_k)`` (for PF-SLAM loop closure: the map pose of
every scan); each edge ``e = (i, j)`` is a measured increment ``z_e = (dx, dy, dθ)`` of node ``j``
seen from node ``i``'s body frame (consecutive scans from the filter, loop closures from scan
matching) with an information matrix ``Ω_e`` (the inverse of its 3×3 covariance). The optimiser
minimises

    χ²(p) = Σ_e r_eᵀ Ω_e r_e,     r_e = between(z_e, between(p_i, p_j))

over all poses but one (``fixed``, which removes the graph's free global frame). ``r_e`` is the
measured increment's inverse composed with the predicted one, in coordinates
(Grisetti et al., §IV-A; ``R(θ)`` the 2×2 rotation, ``t`` a position)::

    r_xy = R(θ_z)ᵀ (R(θ_i)ᵀ (t_j − t_i) − t_z)
    r_θ  = θ_j − θ_i − θ_z                  (wrapped to (−π, π])

Jacobians (with respect to the ``(x, y, θ)`` of node ``i`` and of node ``j``)::

    A = ∂r/∂p_i = [ −R(θ_z)ᵀ R(θ_i)ᵀ    R(θ_z)ᵀ (dR(θ_i)ᵀ/dθ_i) (t_j − t_i) ]
                  [        0 0                        −1                  ]
    B = ∂r/∂p_j = [  R(θ_z)ᵀ R(θ_i)ᵀ    0 ]
                  [        0 0           1 ]

In words: moving node ``i`` moves the predicted increment by minus the motion seen in ``i``'s
(then ``z``'s) frame, and turning node ``i`` swings node ``j`` around it; moving node ``j`` moves
the increment by its own motion in that frame, and turning node ``j`` only changes the yaw error.

Each Gauss-Newton step linearises every edge at once (arrays over edges, no per-edge loop),
sums the blocks ``AᵀΩA``, ``AᵀΩB``, ``BᵀΩA``, ``BᵀΩB`` into a sparse ``3N × 3N`` matrix ``H`` and
``AᵀΩr``, ``BᵀΩr`` into ``b``, drops the fixed node's rows and columns and solves
``(H + λ diag H) Δ = −b`` with a sparse LU. λ starts at 0 (plain Gauss-Newton); a step that does
not lower χ² is rejected and λ becomes 10⁻⁶ or grows tenfold (Levenberg-Marquardt), an accepted
one shrinks it tenfold, back to 0 below 10⁻⁹. Poses update additively,
``p ← p + Δ`` with the yaw wrapped to ``[−π, π)`` like the rest of :mod:`vizloc.slam`.

Reference: G. Grisetti, R. Kümmerle, C. Stachniss, W. Burgard, "A Tutorial on Graph-Based SLAM",
IEEE Intelligent Transportation Systems Magazine 2(4), 2010, §IV-A.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.sparse.linalg import spsolve

from vizloc.errors import ConfigError
from vizloc.slam.motion import between, wrap_angle

# Marquardt damping λ (relative to diag H) is 0 until a step is rejected: even λ = 1e-6 would
# hold back a long chain's global modes (their curvature is ~ diag H · π²/N², 1e-7 at N = 10⁴).
_LAMBDA_FIRST = 1e-6  # λ after the first rejected undamped step
_LAMBDA_MIN = 1e-9  # an accepted step shrinks λ tenfold; below this it is back to 0
_LAMBDA_MAX = 1e8  # a step rejected at this damping means no further progress is possible


@dataclass(frozen=True)
class Edges:
    """E relative-pose constraints: z[e] ≈ between(poses[i[e]], poses[j[e]]).

    Construction checks shapes, finiteness, ``i != j`` and that every ``info[e]`` is symmetric
    positive definite; whether the indices fit a pose array is checked where poses are given.
    """

    i: np.ndarray  # (E,) int64
    j: np.ndarray  # (E,) int64
    z: np.ndarray  # (E, 3) float64 measured (dx, dy, dyaw) in frame of node i
    info: np.ndarray  # (E, 3, 3) float64 information matrices (symmetric positive definite)

    def __post_init__(self) -> None:
        i = _index_array("edges.i", self.i)
        j = _index_array("edges.j", self.j)
        n_edges = i.shape[0]
        if j.shape[0] != n_edges:
            raise ConfigError(
                "edges.j", f"must have the length of edges.i ({n_edges}), got {j.shape[0]}"
            )
        z = np.asarray(self.z, dtype=np.float64)
        if z.shape != (n_edges, 3):
            raise ConfigError("edges.z", f"must have shape ({n_edges}, 3), got {z.shape}")
        _finite("edges.z", z)
        info = np.asarray(self.info, dtype=np.float64)
        if info.shape != (n_edges, 3, 3):
            raise ConfigError("edges.info", f"must have shape ({n_edges}, 3, 3), got {info.shape}")
        _finite("edges.info", info)
        same = np.flatnonzero(i == j)
        if same.size:
            raise ConfigError(
                "edges.j", f"edge {same[0]} joins node {i[same[0]]} to itself (i == j)"
            )
        if n_edges:
            scale = np.abs(info).max(axis=(1, 2))
            asym = np.abs(info - info.transpose(0, 2, 1)).max(axis=(1, 2))
            bad = np.flatnonzero(asym > 1e-9 * scale)
            if bad.size:
                raise ConfigError(
                    "edges.info", f"info[{bad[0]}] is not symmetric: {info[bad[0]].tolist()}"
                )
            low = np.linalg.eigvalsh(info)[:, 0]
            bad = np.flatnonzero(~(low > 1e-12 * scale))
            if bad.size:
                raise ConfigError(
                    "edges.info",
                    f"info[{bad[0]}] is not positive definite (smallest eigenvalue "
                    f"{low[bad[0]]:.3g}): {info[bad[0]].tolist()}",
                )
        for name, value in (("i", i), ("j", j), ("z", z), ("info", info)):
            object.__setattr__(self, name, value)

    def __len__(self) -> int:
        return int(self.i.shape[0])


@dataclass(frozen=True)
class OptimizeReport:
    """What :func:`optimize` did: linear solves run (accepted or rejected steps) and χ²."""

    iterations: int
    chi2_before: float
    chi2_after: float


def _index_array(name: str, value: object) -> np.ndarray:
    arr = np.asarray(value)
    if arr.ndim != 1:
        raise ConfigError(name, f"must be a 1-D array of node indices, got shape {arr.shape}")
    if arr.size and not np.issubdtype(arr.dtype, np.integer):
        raise ConfigError(name, f"must hold integers, got dtype {arr.dtype}")
    return arr.astype(np.int64)


def _finite(name: str, arr: np.ndarray) -> None:
    bad = ~np.isfinite(arr)
    if bad.any():
        where = tuple(int(k) for k in np.argwhere(bad)[0])
        raise ConfigError(name, f"must be finite, got {arr[where]} at index {where}")


def _check_poses(poses: object, edges: Edges) -> np.ndarray:
    if not isinstance(edges, Edges):
        raise ConfigError("edges", f"must be an Edges instance, got {type(edges).__name__}")
    p = np.asarray(poses, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] == 0:
        raise ConfigError("poses", f"must have shape (N, 3) with N ≥ 1, got {p.shape}")
    _finite("poses", p)
    n = p.shape[0]
    for name, idx in (("edges.i", edges.i), ("edges.j", edges.j)):
        bad = np.flatnonzero((idx < 0) | (idx >= n))
        if bad.size:
            raise ConfigError(
                name, f"edge {bad[0]} refers to node {idx[bad[0]]}, outside 0..{n - 1} (N = {n})"
            )
    return p


def _residuals(p: np.ndarray, edges: Edges) -> np.ndarray:
    r = between(edges.z, between(p[edges.i], p[edges.j]))
    r[:, 2] = -wrap_angle(-r[:, 2])  # [-π, π) → (-π, π]
    return r


def residuals(poses: np.ndarray, edges: Edges) -> np.ndarray:
    """(E, 3) error of every edge: between(z, between(p_i, p_j)) with yaw wrapped to (-π, π]."""
    return _residuals(_check_poses(poses, edges), edges)


def _chi2(r: np.ndarray, info: np.ndarray) -> float:
    return float(np.einsum("ea,eab,eb->", r, info, r))


def chi2(poses: np.ndarray, edges: Edges) -> float:
    """Σ_e r_eᵀ Ω_e r_e: the weighted squared error of all edges (0 for a consistent graph)."""
    return _chi2(residuals(poses, edges), edges.info)


def _jacobians(poses: np.ndarray, edges: Edges) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Residuals ``(E, 3)`` and the analytic Jacobians ``A = ∂r/∂p_i``, ``B = ∂r/∂p_j`` ``(E, 3, 3)``."""
    p = _check_poses(poses, edges)
    pi, pj, z = p[edges.i], p[edges.j], edges.z
    r = _residuals(p, edges)
    ci, si = np.cos(pi[:, 2]), np.sin(pi[:, 2])
    cz, sz = np.cos(z[:, 2]), np.sin(z[:, 2])
    n_edges = z.shape[0]
    rzt = np.empty((n_edges, 2, 2))  # R(θ_z)ᵀ
    rzt[:, 0, 0], rzt[:, 0, 1], rzt[:, 1, 0], rzt[:, 1, 1] = cz, sz, -sz, cz
    rit = np.empty((n_edges, 2, 2))  # R(θ_i)ᵀ
    rit[:, 0, 0], rit[:, 0, 1], rit[:, 1, 0], rit[:, 1, 1] = ci, si, -si, ci
    drit = np.empty((n_edges, 2, 2))  # dR(θ_i)ᵀ / dθ_i
    drit[:, 0, 0], drit[:, 0, 1], drit[:, 1, 0], drit[:, 1, 1] = -si, ci, -ci, -si
    rot = rzt @ rit
    dt = pj[:, :2] - pi[:, :2]
    a = np.zeros((n_edges, 3, 3))
    b = np.zeros((n_edges, 3, 3))
    a[:, :2, :2] = -rot
    a[:, :2, 2] = np.einsum("eab,ebc,ec->ea", rzt, drit, dt)
    a[:, 2, 2] = -1.0
    b[:, :2, :2] = rot
    b[:, 2, 2] = 1.0
    return r, a, b


def _normal_equations(
    poses: np.ndarray, edges: Edges, fixed: int
) -> tuple[sp.csc_matrix, np.ndarray, np.ndarray]:
    """``H`` and ``b`` of the free nodes (the fixed one's rows and columns dropped), and ``r``."""
    n = poses.shape[0]
    r, a, b = _jacobians(poses, edges)
    at_o = a.transpose(0, 2, 1) @ edges.info
    bt_o = b.transpose(0, 2, 1) @ edges.info
    blocks = np.stack([at_o @ a, at_o @ b, bt_o @ a, bt_o @ b])  # (4, E, 3, 3)
    # Free-node position of every node (the fixed one maps to -1).
    slot = np.arange(n, dtype=np.int64) - (np.arange(n) > fixed)
    slot[fixed] = -1
    si, sj = slot[edges.i], slot[edges.j]
    row_node = np.stack([si, si, sj, sj])  # (4, E)
    col_node = np.stack([si, sj, si, sj])
    keep = (row_node >= 0) & (col_node >= 0)
    k3 = np.arange(3)
    rows = 3 * row_node[keep][:, None, None] + k3[None, :, None]
    cols = 3 * col_node[keep][:, None, None] + k3[None, None, :]
    m = 3 * (n - 1)
    data = blocks[keep]
    h = sp.coo_matrix(
        (
            data.ravel(),
            (np.broadcast_to(rows, data.shape).ravel(), np.broadcast_to(cols, data.shape).ravel()),
        ),
        shape=(m, m),
    ).tocsc()  # duplicates (parallel edges, the diagonal blocks) are summed here
    g = np.stack([np.einsum("eab,eb->ea", at_o, r), np.einsum("eab,eb->ea", bt_o, r)])
    node = np.stack([si, sj])
    keep_g = node >= 0
    idx = (3 * node[keep_g][:, None] + k3[None, :]).ravel()
    grad = np.bincount(idx, weights=g[keep_g].ravel(), minlength=m)
    return h, grad, r


def _check_connected(n: int, edges: Edges, fixed: int) -> None:
    if n == 1:
        return
    adj = sp.coo_matrix((np.ones(len(edges)), (edges.i, edges.j)), shape=(n, n))
    _, label = connected_components(adj, directed=False)
    loose = np.flatnonzero(label != label[fixed])
    if loose.size:
        raise ConfigError(
            "edges",
            f"{loose.size} node(s) have no chain of edges to the fixed node {fixed} "
            f"(first: {loose[:5].tolist()}); their poses would be undetermined",
        )


def optimize(
    poses: np.ndarray,
    edges: Edges,
    fixed: int = 0,
    iterations: int = 20,
    tol: float = 1e-9,
) -> tuple[np.ndarray, OptimizeReport]:
    """Gauss-Newton (Levenberg-Marquardt damping welcome) on SE(2); node `fixed` does not move.

    Returns new poses (N, 3) (input never modified; yaw wrapped) and a small report
    dataclass (iterations run, chi2 before, chi2 after).

    ``iterations`` bounds the linear solves (a rejected Levenberg-Marquardt step counts as one).
    The loop stops early when an accepted step lowers χ² by at most ``tol`` × χ² or moves no
    coordinate by more than ``tol``, when χ² is 0, or when even a heavily damped step cannot
    lower χ². Every node must be joined to ``fixed`` by a chain of edges (else ConfigError).
    The fixed node keeps its input pose (with the yaw wrapped to ``[-π, π)``).
    """
    p = _check_poses(poses, edges).copy()
    n = p.shape[0]
    if isinstance(fixed, bool) or not isinstance(fixed, int | np.integer) or not 0 <= fixed < n:
        raise ConfigError("fixed", f"must be a node index in 0..{n - 1}, got {fixed!r}")
    fixed = int(fixed)
    if (
        isinstance(iterations, bool)
        or not isinstance(iterations, int | np.integer)
        or iterations < 0
    ):
        raise ConfigError("iterations", f"must be an integer ≥ 0, got {iterations!r}")
    if not np.isfinite(tol) or tol < 0:
        raise ConfigError("tol", f"must be a finite number ≥ 0, got {tol!r}")
    _check_connected(n, edges, fixed)
    p[:, 2] = wrap_angle(p[:, 2])
    free = np.arange(n) != fixed

    cost = _chi2(_residuals(p, edges), edges.info)
    before = cost
    lam = 0.0
    done = 0
    linearised: tuple[sp.csc_matrix, np.ndarray] | None = None
    while done < iterations and cost > 0.0 and n > 1:
        if linearised is None:
            h, grad, _ = _normal_equations(p, edges, fixed)
            linearised = (h, grad)
        h, grad = linearised
        done += 1
        damped = h + sp.diags(lam * h.diagonal(), format="csc") if lam > 0.0 else h
        step = np.asarray(spsolve(damped, -grad)).reshape(-1, 3)
        trial = p.copy()
        trial[free] += step
        trial[:, 2] = wrap_angle(trial[:, 2])
        trial_cost = _chi2(_residuals(trial, edges), edges.info)
        small_step = float(np.abs(step).max()) <= tol
        if np.isfinite(trial_cost) and trial_cost <= cost:
            gain = cost - trial_cost
            if small_step or gain <= tol * cost:
                p, cost = trial, trial_cost
                break
            p, cost, linearised = trial, trial_cost, None
            lam = lam / 10.0 if lam / 10.0 >= _LAMBDA_MIN else 0.0
        else:
            lam = max(10.0 * lam, _LAMBDA_FIRST)
            if small_step or lam > _LAMBDA_MAX:
                break
    return p, OptimizeReport(iterations=done, chi2_before=before, chi2_after=cost)
