"""A simulated drive in the seed's sensor layout, through a generated world, with known truth.

The vehicle drives the loop of a generated street block (:mod:`vizloc.slam.synth_world`) at
``speed_mps`` after a smooth start, ``s(t) = s_0 + v (t − T (1 − e^{−t/T}))``. Its pose is
exact at any time (the loop is analytic), and so are the wheel distances of a differential
drive with wheel base ``b``: ``s_{L,R}(t) = s(t) − s_0 ∓ (b / 2) (θ(t) − θ(0))``.

Sensors (rates, phase offsets and noise in :class:`SynthConfig`; each has its own clock with
sub-millisecond jitter, so nothing is synchronous):

* encoders ~100 Hz: ``ticks = floor((s_wheel + slip) / (π d_true / N))``. The true diameters
  differ from the nominal ones written to ``vehicle.toml`` (calibration error → drift) and the
  slip is a random walk of ``wheel_slip_m_per_sqrt_m · √distance``;
* gyro/FOG ~100 Hz: ``dyaw = θ(t_k) − θ(t_{k−1}) + bias · Δt + N(0, σ² Δt)``, roll and pitch
  increments are noise;
* LiDAR ~10 Hz: beams cast from the LiDAR's pose on the body against the wall segments,
  ``+ N(0, range_noise_m²)``, no return → ``max_range_m``, drop-outs → 0 (below the minimum);
* stereo ~2 Hz: a rectified pair rendered with the pinhole model (textured walls and ground),
  ``+ N(0, image_noise_sigma²)`` per pixel, saved as PNG;
* ``truth.csv`` at 100 Hz; ``world.csv`` (``x0_m,y0_m,x1_m,y1_m``, the wall segments) for
  evaluating maps (the log reader ignores it).

Everything is written to a temporary folder beside ``out_dir`` and renamed into place, so a
crash never leaves a half-written drive. One ``numpy.random.SeedSequence(seed)`` spawns an
independent generator per component: the world does not depend on the duration, and the same
seed gives byte-identical files. :func:`drive_world` and :func:`drive_textures` regenerate
the world and its textures of a seed, for evaluating maps and texture maps against the truth.

Default drive (60 s, ≈170 m, one lap and a bit): 6000 encoder and gyro rows, 600 scans of
286 beams, 120 stereo pairs of 320×240; ≈14 s to generate on 2 busy cores, most of it the
rendering (≈0.1 s a pair).
"""

from __future__ import annotations

import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from vizloc.errors import ConfigError
from vizloc.slam.motion import wrap_angle
from vizloc.slam.synth_world import (
    World,
    WorldConfig,
    WorldTextures,
    cast_rays,
    loop_pose,
    make_textures,
    make_world,
    render_stereo,
)
from vizloc.slam.texture import StereoCamera
from vizloc.slam.vehicle import VehicleParams, vehicle_toml_text


@dataclass(frozen=True)
class SynthConfig:
    """Vehicle, trajectory, sensor rates and noise of a simulated drive."""

    world: WorldConfig = field(default_factory=WorldConfig)
    speed_mps: float = 3.0
    ramp_s: float = 1.5
    start_arc_m: float = 2.0
    encoder_rate_hz: float = 100.0
    gyro_rate_hz: float = 100.0
    lidar_rate_hz: float = 10.0
    stereo_rate_hz: float = 2.0
    truth_rate_hz: float = 100.0
    timestamp_jitter_s: float = 0.0005
    wheel_diameter_m: float = 0.62
    ticks_per_revolution: int = 4096
    wheel_base_m: float = 1.5
    wheel_diameter_error_left: float = 0.004
    wheel_diameter_error_right: float = -0.002
    wheel_slip_m_per_sqrt_m: float = 0.002
    gyro_bias_radps: float = 5e-4
    gyro_noise_rad_per_sqrt_s: float = 5e-4
    tilt_noise_rad_per_sqrt_s: float = 1e-4
    lidar_x_m: float = 0.8
    lidar_y_m: float = 0.0
    lidar_yaw_rad: float = -np.pi / 2
    angle_start_deg: float = -5.0
    angle_end_deg: float = 185.0
    angle_step_deg: float = 0.666
    max_range_m: float = 80.0
    min_range_m: float = 0.1
    range_noise_m: float = 0.02
    dropout_prob: float = 0.003
    camera: StereoCamera = field(default_factory=StereoCamera)
    image_noise_sigma: float = 2.0
    stereo: bool = True

    def __post_init__(self) -> None:
        for name in (
            "speed_mps",
            "ramp_s",
            "encoder_rate_hz",
            "gyro_rate_hz",
            "lidar_rate_hz",
            "stereo_rate_hz",
            "truth_rate_hz",
            "wheel_diameter_m",
            "ticks_per_revolution",
            "wheel_base_m",
        ):
            if not getattr(self, name) > 0:
                raise ConfigError(name, f"must be > 0, got {getattr(self, name)}")
        fastest = max(self.encoder_rate_hz, self.gyro_rate_hz, self.lidar_rate_hz)
        if not 0 <= self.timestamp_jitter_s < 0.25 / fastest:
            raise ConfigError(
                "timestamp_jitter_s", "must be in [0, a quarter of the shortest period)"
            )

    def vehicle(self) -> VehicleParams:
        """The nominal parameters written to ``vehicle.toml``."""
        return VehicleParams(
            wheel_diameter_left_m=self.wheel_diameter_m,
            wheel_diameter_right_m=self.wheel_diameter_m,
            ticks_per_revolution=self.ticks_per_revolution,
            wheel_base_m=self.wheel_base_m,
            lidar_x_m=self.lidar_x_m,
            lidar_y_m=self.lidar_y_m,
            lidar_yaw_rad=self.lidar_yaw_rad,
            angle_start_deg=self.angle_start_deg,
            angle_end_deg=self.angle_end_deg,
            angle_step_deg=self.angle_step_deg,
            max_range_m=self.max_range_m,
            min_range_m=self.min_range_m,
            stereo=self.camera if self.stereo else None,
        )


def _clock(
    rng: np.random.Generator, rate_hz: float, offset_s: float, duration_s: float, jitter_s: float
) -> np.ndarray:
    """Sample times ``(N,)`` of a sensor: ``offset + k / rate`` plus uniform jitter, in [0, duration)."""
    t = offset_s + np.arange(int(np.ceil(duration_s * rate_hz)) + 1) / rate_hz
    t = t + rng.uniform(-jitter_s, jitter_s, size=t.shape)
    return t[(t >= 0) & (t < duration_s)]


def body_poses(world: World, cfg: SynthConfig, t_s: np.ndarray) -> np.ndarray:
    """True body poses ``(N, 3)`` (x_m, y_m, unwrapped yaw_rad) at times ``(N,)``."""
    t = np.maximum(np.asarray(t_s, dtype=np.float64), 0.0)
    tau = cfg.ramp_s
    s = cfg.start_arc_m + cfg.speed_mps * (t - tau * (1.0 - np.exp(-t / tau)))
    return loop_pose(world, s)


def _arc_m(cfg: SynthConfig, t_s: np.ndarray) -> np.ndarray:
    t = np.maximum(np.asarray(t_s, dtype=np.float64), 0.0)
    return cfg.speed_mps * (t - cfg.ramp_s * (1.0 - np.exp(-t / cfg.ramp_s)))


def _encoder_rows(
    world: World, cfg: SynthConfig, rng: np.random.Generator, duration_s: float
) -> np.ndarray:
    """``(N, 3)`` rows ``t_s, left_ticks, right_ticks``."""
    t = _clock(rng, cfg.encoder_rate_hz, 0.0, duration_s, cfg.timestamp_jitter_s)
    dtheta = body_poses(world, cfg, t)[:, 2] - body_poses(world, cfg, np.zeros(1))[0, 2]
    arc = _arc_m(cfg, t)
    half_b = cfg.wheel_base_m / 2
    ticks = []
    for sign, err in ((-1.0, cfg.wheel_diameter_error_left), (1.0, cfg.wheel_diameter_error_right)):
        dist = arc + sign * half_b * dtheta  # (N,) ground distance rolled by this wheel
        step = np.abs(np.diff(dist, prepend=dist[0]))
        slip = np.cumsum(
            rng.normal(0.0, 1.0, size=t.shape) * cfg.wheel_slip_m_per_sqrt_m * np.sqrt(step)
        )
        m_per_tick = np.pi * cfg.wheel_diameter_m * (1.0 + err) / cfg.ticks_per_revolution
        ticks.append(np.floor((dist + slip) / m_per_tick + 1e-9))
    return np.stack([t, ticks[0], ticks[1]], axis=-1)


def _gyro_rows(
    world: World, cfg: SynthConfig, rng: np.random.Generator, duration_s: float
) -> np.ndarray:
    """``(N, 4)`` rows ``t_s, droll_rad, dpitch_rad, dyaw_rad`` (increments since the last row)."""
    t = _clock(rng, cfg.gyro_rate_hz, 0.003, duration_s, cfg.timestamp_jitter_s)
    t_prev = np.concatenate([[t[0] - 1.0 / cfg.gyro_rate_hz], t[:-1]])
    dt = t - t_prev
    yaw = body_poses(world, cfg, np.concatenate([t_prev[:1], t]))[:, 2]
    dyaw = np.diff(yaw) + cfg.gyro_bias_radps * dt
    dyaw += rng.normal(0.0, 1.0, size=t.shape) * cfg.gyro_noise_rad_per_sqrt_s * np.sqrt(dt)
    tilt = (
        rng.normal(0.0, 1.0, size=(t.size, 2))
        * cfg.tilt_noise_rad_per_sqrt_s
        * np.sqrt(dt)[:, None]
    )
    return np.column_stack([t, tilt, dyaw])


def _lidar_rows(
    world: World, cfg: SynthConfig, rng: np.random.Generator, duration_s: float
) -> np.ndarray:
    """``(S, 1 + B)`` rows ``t_s, r_0 … r_{B−1}`` metres."""
    vehicle = cfg.vehicle()
    t = _clock(rng, cfg.lidar_rate_hz, 0.05, duration_s, cfg.timestamp_jitter_s)
    pose = body_poses(world, cfg, t)
    c, s = np.cos(pose[:, 2]), np.sin(pose[:, 2])
    origin = pose[:, :2] + np.stack(
        [c * cfg.lidar_x_m - s * cfg.lidar_y_m, s * cfg.lidar_x_m + c * cfg.lidar_y_m], axis=-1
    )
    beam = pose[:, 2:3] + cfg.lidar_yaw_rad + vehicle.beam_angles_rad()[None, :]  # (S, B)
    ranges = np.empty(beam.shape)
    for a in range(0, t.size, 32):  # chunks of scans bound the (scans, beams, segments) array
        b = slice(a, a + 32)
        dirs = np.stack([np.cos(beam[b]), np.sin(beam[b])], axis=-1)
        ranges[b] = cast_rays(world.segments, origin[b, None, :], dirs)[0]
    ranges = ranges + rng.normal(0.0, cfg.range_noise_m, size=ranges.shape)
    ranges = np.where(np.isfinite(ranges) & (ranges < cfg.max_range_m), ranges, cfg.max_range_m)
    ranges = np.where(rng.random(ranges.shape) < cfg.dropout_prob, 0.0, ranges)
    return np.column_stack([t, np.maximum(ranges, 0.0)])


def _write_stereo(
    folder: Path,
    world: World,
    textures: WorldTextures,
    cfg: SynthConfig,
    noise_rng: np.random.Generator,
    duration_s: float,
) -> None:
    t = _clock(noise_rng, cfg.stereo_rate_hz, 0.25, duration_s, cfg.timestamp_jitter_s)
    poses = body_poses(world, cfg, t)
    for side in ("left", "right"):
        (folder / "stereo" / side).mkdir(parents=True)
    for k, pose in enumerate(poses):
        for side, img in zip(
            ("left", "right"), render_stereo(world, textures, pose, cfg.camera)[:2], strict=True
        ):
            noise = noise_rng.standard_normal(size=img.shape, dtype=np.float32)
            noisy = img.astype(np.float32) + np.float32(cfg.image_noise_sigma) * noise
            out = np.clip(np.rint(noisy), 0, 255).astype(np.uint8)
            path = folder / "stereo" / side / f"{k:06d}.png"
            if not cv2.imwrite(str(path), out[..., ::-1], [cv2.IMWRITE_PNG_COMPRESSION, 1]):
                raise OSError(f"could not write {path}")
    _savetxt(
        folder / "stereo" / "stereo.csv",
        np.column_stack([t, np.arange(t.size)]),
        "t_s,index",
        ["%.6f", "%d"],
    )


def _generators(seed: int) -> list[np.random.Generator]:
    """World, textures, encoder, gyro, LiDAR, camera: independent streams of one seed."""
    return [np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(6)]


def drive_world(seed: int, cfg: SynthConfig | None = None) -> World:
    """The world :func:`write_sensor_drive` generates for ``seed`` (for evaluation)."""
    return make_world(_generators(seed)[0], (cfg or SynthConfig()).world)


def drive_textures(seed: int, world: World, cfg: SynthConfig | None = None) -> WorldTextures:
    """The textures :func:`write_sensor_drive` paints ``world`` with for ``seed``."""
    return make_textures(world, _generators(seed)[1], (cfg or SynthConfig()).world)


def _savetxt(path: Path, rows: np.ndarray, header: str, fmt: list[str] | str) -> None:
    np.savetxt(path, rows, fmt=fmt, delimiter=",", header=header, comments="")


def write_sensor_drive(
    out_dir: Path,
    seed: int = 0,
    duration_s: float = 60.0,
    cfg: SynthConfig | None = None,
    overwrite: bool = False,
) -> Path:
    """Simulate a drive of ``duration_s`` seconds and write it as a drive folder at ``out_dir``.

    Raises :class:`ConfigError` if ``out_dir`` exists (unless ``overwrite``) or a parameter is
    out of range. Returns ``out_dir``.
    """
    cfg = cfg or SynthConfig()
    out_dir = Path(out_dir)
    if not duration_s > 0:
        raise ConfigError("duration_s", f"must be > 0, got {duration_s}")
    if out_dir.exists() and not overwrite:
        raise ConfigError("out_dir", f"{out_dir} exists (pass overwrite=True to replace it)")
    _, _, rng_enc, rng_gyro, rng_lidar, rng_cam = _generators(seed)
    world = drive_world(seed, cfg)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.tmp-", dir=out_dir.parent))
    try:
        os.chmod(tmp, 0o755)
        (tmp / "vehicle.toml").write_text(vehicle_toml_text(cfg.vehicle()), encoding="utf-8")
        _savetxt(
            tmp / "encoder.csv",
            _encoder_rows(world, cfg, rng_enc, duration_s),
            "t_s,left_ticks,right_ticks",
            ["%.6f", "%d", "%d"],
        )
        _savetxt(
            tmp / "gyro.csv",
            _gyro_rows(world, cfg, rng_gyro, duration_s),
            "t_s,droll_rad,dpitch_rad,dyaw_rad",
            ["%.6f", "%.9f", "%.9f", "%.9f"],
        )
        n_beams = cfg.vehicle().beam_count
        _savetxt(
            tmp / "lidar.csv",
            _lidar_rows(world, cfg, rng_lidar, duration_s),
            "t_s," + ",".join(f"r_{i}" for i in range(n_beams)),
            ["%.6f"] + ["%.3f"] * n_beams,
        )
        t_truth = np.arange(int(np.floor(duration_s * cfg.truth_rate_hz))) / cfg.truth_rate_hz
        truth = body_poses(world, cfg, t_truth)
        _savetxt(
            tmp / "truth.csv",
            np.column_stack([t_truth, truth[:, :2], wrap_angle(truth[:, 2])]),
            "t_s,x_m,y_m,yaw_rad",
            ["%.6f", "%.6f", "%.6f", "%.9f"],
        )
        _savetxt(tmp / "world.csv", world.segments, "x0_m,y0_m,x1_m,y1_m", "%.6f")
        if cfg.stereo:
            _write_stereo(tmp, world, drive_textures(seed, world, cfg), cfg, rng_cam, duration_s)
        if out_dir.exists():
            trash = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.old-", dir=out_dir.parent))
            os.replace(out_dir, trash / "old")
            os.replace(tmp, out_dir)
            shutil.rmtree(trash)
        else:
            os.replace(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out_dir
