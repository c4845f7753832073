"""Dead reckoning from wheel encoders and a yaw gyro (FOG): the seed's Step 1, vectorised.

Encoders count cumulative ticks of the left and right wheel. One tick is

    metres per tick = π · diameter_m / ticks_per_revolution

so over a sub-step k of length τ_k the wheels roll ``Δs_L = ΔN_L · m_L`` and ``Δs_R = ΔN_R · m_R``
and the body (the midpoint of the axle) moves ``Δs_k = (Δs_L + Δs_R) / 2``, i.e. ``v_k = Δs_k / τ_k``.
The gyro gives the yaw change ``Δψ_k`` of the sub-step directly (``ω_k = Δψ_k / τ_k``); the wheels
give it too, ``(Δs_R − Δs_L) / wheel_base_m``, which slips and is kept only as a fallback.

The motion model (Euler, heading at the start of the sub-step)::

    x_{k+1} = x_k + τ_k [v_k cos θ_k, v_k sin θ_k, ω_k]ᵀ = x_k + [Δs_k cos θ_k, Δs_k sin θ_k, Δψ_k]ᵀ

is a cumulative sum once the headings are known, ``θ_k = θ_0 + Σ_{j<k} Δψ_j``, so a whole interval
integrates in one numpy call. The result of an interval is reported as an increment in the body
frame of its first pose (see :func:`vizloc.slam.motion.between`).

Reference: seed 001, "Particle Filter SLAM: an academic project", section IV, Step 1;
S. Thrun, W. Burgard, D. Fox, *Probabilistic Robotics*, MIT Press 2005, section 5.4.
"""

from __future__ import annotations

import numpy as np

from vizloc.errors import ConfigError
from vizloc.slam.motion import between, wrap_angle


def meters_per_tick(diameter_m: float, ticks_per_revolution: int) -> float:
    """Distance one encoder tick rolls: ``π · diameter_m / ticks_per_revolution``."""
    if not diameter_m > 0:
        raise ConfigError("diameter_m", f"must be > 0, got {diameter_m}")
    if not ticks_per_revolution > 0:
        raise ConfigError("ticks_per_revolution", f"must be > 0, got {ticks_per_revolution}")
    return float(np.pi * diameter_m / ticks_per_revolution)


def wheel_distances_m(
    ticks_left: np.ndarray,
    ticks_right: np.ndarray,
    m_per_tick_left: float,
    m_per_tick_right: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Per-step rolled distances ``(K,)`` of each wheel from cumulative tick counts ``(K+1,)``."""
    dl = np.diff(np.asarray(ticks_left, dtype=np.float64)) * m_per_tick_left
    dr = np.diff(np.asarray(ticks_right, dtype=np.float64)) * m_per_tick_right
    return dl, dr


def body_distance_m(dist_left_m: np.ndarray, dist_right_m: np.ndarray) -> np.ndarray:
    """Distance ``(K,)`` travelled by the axle midpoint: ``(Δs_L + Δs_R) / 2``."""
    return 0.5 * (np.asarray(dist_left_m, dtype=np.float64) + np.asarray(dist_right_m))


def encoder_yaw_change_rad(
    dist_left_m: np.ndarray, dist_right_m: np.ndarray, wheel_base_m: float
) -> np.ndarray:
    """Yaw change ``(K,)`` implied by the wheels alone: ``(Δs_R − Δs_L) / wheel_base_m``."""
    if not wheel_base_m > 0:
        raise ConfigError("wheel_base_m", f"must be > 0, got {wheel_base_m}")
    return (np.asarray(dist_right_m, dtype=np.float64) - np.asarray(dist_left_m)) / wheel_base_m


def integrate_steps(
    start_pose: np.ndarray, distance_m: np.ndarray, yaw_change_rad: np.ndarray
) -> np.ndarray:
    """Euler-integrate sub-steps ``(K,)`` from ``start_pose`` ``(3,)``; return poses ``(K+1, 3)``.

    Row 0 is the start pose, row k the pose after k sub-steps (see the module docstring).
    """
    ds = np.asarray(distance_m, dtype=np.float64).reshape(-1)
    dpsi = np.asarray(yaw_change_rad, dtype=np.float64).reshape(-1)
    if ds.shape != dpsi.shape:
        raise ConfigError("yaw_change_rad", f"shape {dpsi.shape} differs from distance {ds.shape}")
    p0 = np.asarray(start_pose, dtype=np.float64).reshape(3)
    theta = p0[2] + np.concatenate([[0.0], np.cumsum(dpsi)])  # (K+1,) unwrapped heading
    x = p0[0] + np.concatenate([[0.0], np.cumsum(ds * np.cos(theta[:-1]))])
    y = p0[1] + np.concatenate([[0.0], np.cumsum(ds * np.sin(theta[:-1]))])
    return np.stack([x, y, wrap_angle(theta)], axis=-1)


def integrate_velocities(
    start_pose: np.ndarray, v_mps: np.ndarray, omega_radps: np.ndarray, dt_s: np.ndarray | float
) -> np.ndarray:
    """The seed's form ``x_{t+1} = x_t + τ [v cos θ, v sin θ, ω]``; poses ``(K+1, 3)``.

    ``v_mps``, ``omega_radps`` and ``dt_s`` are ``(K,)`` (``dt_s`` may be a scalar).
    """
    dt = np.broadcast_to(np.asarray(dt_s, dtype=np.float64), np.shape(v_mps))
    return integrate_steps(start_pose, np.asarray(v_mps) * dt, np.asarray(omega_radps) * dt)


def interval_increment(distance_m: np.ndarray, yaw_change_rad: np.ndarray) -> np.ndarray:
    """Body-frame increment ``(dx_m, dy_m, dyaw_rad)`` ``(3,)`` of a run of sub-steps ``(K,)``.

    The yaw change is the unwrapped sum (it may exceed π over a long interval only in theory;
    the returned ``dyaw_rad`` is wrapped to ``[-π, π)``).
    """
    poses = integrate_steps(np.zeros(3), distance_m, yaw_change_rad)
    return np.asarray(between(poses[0], poses[-1]), dtype=np.float64)
