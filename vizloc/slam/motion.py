"""SE(2) pose algebra, differential-drive dead reckoning and odometry-increment noise.

Poses are ``(x_m, y_m, yaw_rad)`` rows, yaw counter-clockwise from +x, angles wrapped to
``[-π, π)``. Every function broadcasts over leading axes, so one call moves all particles.

Composition (pose ⊕ increment, the increment in the body frame of ``a``)::

    x' = x + cos θ · dx − sin θ · dy
    y' = y + sin θ · dx + cos θ · dy
    θ' = θ + dθ

``between(a, b)`` is the inverse: the increment ``d`` with ``a ⊕ d = b``.

Differential drive (seed 001, Step 1), Euler step of length τ::

    x_{t+1} = x_t + τ [v cos θ_t, v sin θ_t, ω]ᵀ

Odometry noise (the seed adds Gaussian noise to v and ω; for logs that carry increments the
same thing is noise on the increment): each increment ``(dx, dy, dθ)`` is perturbed by
independent Gaussians with standard deviations

    σ_xy  = sigma_xy_m  + alpha_xy  · |(dx, dy)|
    σ_yaw = sigma_yaw_rad + alpha_yaw · |dθ| + alpha_yaw_per_m · |(dx, dy)|

Reference: S. Thrun, W. Burgard, D. Fox, *Probabilistic Robotics*, MIT Press 2005, ch. 5.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vizloc.errors import ConfigError


def wrap_angle(a: np.ndarray | float) -> np.ndarray:
    """Wrap angles to ``[-π, π)``."""
    return (np.asarray(a, dtype=np.float64) + np.pi) % (2.0 * np.pi) - np.pi


def compose(a: np.ndarray, d: np.ndarray) -> np.ndarray:
    """``a ⊕ d`` for poses ``a`` ``(..., 3)`` and body-frame increments ``d`` ``(..., 3)``."""
    a = np.asarray(a, dtype=np.float64)
    d = np.asarray(d, dtype=np.float64)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    x = a[..., 0] + c * d[..., 0] - s * d[..., 1]
    y = a[..., 1] + s * d[..., 0] + c * d[..., 1]
    return np.stack([x, y, wrap_angle(a[..., 2] + d[..., 2])], axis=-1)


def between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The increment ``d`` ``(..., 3)`` with ``a ⊕ d = b`` (``b`` seen from ``a``'s body frame)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    ex, ey = b[..., 0] - a[..., 0], b[..., 1] - a[..., 1]
    return np.stack([c * ex + s * ey, -s * ex + c * ey, wrap_angle(b[..., 2] - a[..., 2])], axis=-1)


def dead_reckon(increments: np.ndarray, start: np.ndarray | None = None) -> np.ndarray:
    """Chain body-frame increments ``(T, 3)`` into poses ``(T, 3)``: ``p_k = p_{k-1} ⊕ d_k``.

    ``p_{-1}`` is ``start`` (default the origin), so ``p_0 = start ⊕ d_0``; pass a zero first
    increment to start exactly at ``start``. The loop is over time, which is sequential.
    """
    inc = np.asarray(increments, dtype=np.float64).reshape(-1, 3)
    out = np.empty_like(inc)
    pose = np.zeros(3) if start is None else np.asarray(start, dtype=np.float64)
    for k in range(inc.shape[0]):
        pose = compose(pose, inc[k])
        out[k] = pose
    return out


def diff_drive(
    pose: np.ndarray, v_mps: np.ndarray | float, omega_radps: np.ndarray | float, dt_s: float
) -> np.ndarray:
    """One Euler step of the differential-drive model for poses ``(..., 3)``.

    ``v_mps`` and ``omega_radps`` broadcast against ``pose[..., 0]`` (one per particle or shared).
    """
    pose = np.asarray(pose, dtype=np.float64)
    th = pose[..., 2]
    x = pose[..., 0] + dt_s * v_mps * np.cos(th)
    y = pose[..., 1] + dt_s * v_mps * np.sin(th)
    return np.stack([x, y, wrap_angle(th + dt_s * omega_radps)], axis=-1)


def increment_from_velocity(v_mps: float, omega_radps: float, dt_s: float) -> np.ndarray:
    """The body-frame increment ``(3,)`` of one Euler step from the origin (see :func:`diff_drive`)."""
    return diff_drive(np.zeros(3), v_mps, omega_radps, dt_s)


@dataclass(frozen=True)
class MotionNoise:
    """Standard deviations of the Gaussian noise on one odometry increment (see module doc)."""

    sigma_xy_m: float = 0.01
    sigma_yaw_rad: float = 0.01
    alpha_xy: float = 0.1
    alpha_yaw: float = 0.1
    alpha_yaw_per_m: float = 0.02

    def __post_init__(self) -> None:
        for name in ("sigma_xy_m", "sigma_yaw_rad", "alpha_xy", "alpha_yaw", "alpha_yaw_per_m"):
            value = getattr(self, name)
            if not np.isfinite(value) or value < 0:
                raise ConfigError(name, f"must be a finite number ≥ 0, got {value!r}")


def noise_sigmas(increment: np.ndarray, noise: MotionNoise) -> tuple[float, float]:
    """``(σ_xy, σ_yaw)`` of the noise on one increment ``(3,)`` (see the module docstring)."""
    d = np.asarray(increment, dtype=np.float64)
    dist = float(np.hypot(d[0], d[1]))
    s_xy = noise.sigma_xy_m + noise.alpha_xy * dist
    s_yaw = noise.sigma_yaw_rad + noise.alpha_yaw * abs(float(d[2])) + noise.alpha_yaw_per_m * dist
    return s_xy, s_yaw


def noisy_increments(
    increment: np.ndarray, n: int, noise: MotionNoise, rng: np.random.Generator
) -> np.ndarray:
    """``n`` noisy copies ``(n, 3)`` of one increment ``(3,)``, one Gaussian draw per component."""
    d = np.asarray(increment, dtype=np.float64)
    s_xy, s_yaw = noise_sigmas(d, noise)
    eps = rng.standard_normal((n, 3))
    return d[None, :] + eps * np.array([s_xy, s_xy, s_yaw])[None, :]


def predict(
    poses: np.ndarray, increment: np.ndarray, noise: MotionNoise, rng: np.random.Generator
) -> np.ndarray:
    """Move particle poses ``(N, 3)`` by the odometry increment ``(3,)`` with independent noise."""
    poses = np.asarray(poses, dtype=np.float64)
    return compose(poses, noisy_increments(increment, poses.shape[0], noise, rng))
