"""``vizloc demo``: the whole visual pipeline on a drive the project generates itself.

1. ``vizloc synth``: two traversals of a procedural street (map and query videos, GPS tracks),
   the query kidnapped once (:data:`DEMO_DRIVE`: 40 s in, it jumps 120 m ahead), so the run
   shows the filter localizing from nothing, tracking, losing itself and finding itself again;
2. ``vizloc build-map`` on the map drive with its GPS track;
3. ``vizloc localize`` of the query drive, with its own track as ground truth;
4. the run folder with trajectory, metrics and ``report.html``;
5. the second system: a simulated sensor drive (encoders, gyro, LiDAR, with truth; no stereo,
   which SLAM does not use) in ``drive/slam`` and a PF-SLAM run over it (``slam_run``), with
   ``ODOMETRY_NOISE`` added to the odometry so that dead reckoning drifts.

Steps already done in the demo folder are reused, so a second call is quick. With ``serve``
the dashboard (``app.serve.serve_demo``) opens on the same generated drive instead.
"""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

from vizloc.route.keyframes import MapBuildConfig, build_map
from vizloc.route.run import read_metrics, run_localization
from vizloc.synth.drive import SynthConfig, generate_drive

DEMO_DRIVE = SynthConfig(query_jump_at_s=40.0, query_jump_m=120.0)
KEYFRAME_SPACING_M = 2.0
SENSOR_DRIVE_S = 20.0  # 200 LiDAR scans: a few seconds of SLAM
SENSOR_DIR = "slam"
# noise added to the simulated odometry increments so that dead reckoning drifts visibly
# (σ xy m, σ yaw rad per scan); PF-SLAM corrects it against the map
ODOMETRY_NOISE = (0.03, 0.02)


def ensure_sensor_drive(drive: Path, seed: int = 0) -> Path:
    """The simulated SLAM sensor drive in ``drive/slam`` (written once, ~2 s)."""
    from vizloc.slam.synth import SynthConfig as SensorSynthConfig
    from vizloc.slam.synth import write_sensor_drive

    out = drive / SENSOR_DIR
    if not (out / "vehicle.toml").is_file():
        _say("simulating the SLAM sensor drive (encoders, gyro, LiDAR)…")
        write_sensor_drive(
            out,
            seed=seed,
            duration_s=SENSOR_DRIVE_S,
            cfg=SensorSynthConfig(stereo=False),
            overwrite=True,
        )
    return out


def _say(text: str) -> None:
    print(f"demo: {text}", file=sys.stderr, flush=True)


def prepare_demo(root: Path, seed: int = 0) -> dict[str, Path]:
    """Generate the drives, the map and one finished run under ``root`` (reusing what exists)."""
    root.mkdir(parents=True, exist_ok=True)
    drive = root / "drive"
    if not (drive / "manifest.json").is_file():
        _say("generating the demo drive (two traversals of a procedural street)…")
        generate_drive(drive, replace(DEMO_DRIVE, seed=seed))
    map_dir = root / "map"
    if not (map_dir / "map.json").is_file():
        _say("building the key-frame map from the map drive…")
        build_map(
            drive / "map.mp4",
            map_dir,
            MapBuildConfig(keyframe_spacing_m=KEYFRAME_SPACING_M),
            track=drive / "map_track.csv",
        )
    run_dir = root / "run"
    if not (run_dir / "metrics.json").is_file():
        _say("localizing the query drive (uniform prior, no initial guess)…")
        run_localization(
            map_dir, drive / "query.mp4", run_dir, truth=drive / "query_track.csv", seed=seed
        )
    sensor = ensure_sensor_drive(drive, seed)
    slam_dir = root / "slam_run"
    if not (slam_dir / "metrics.json").is_file():
        from vizloc.slam.run_slam import OdometryNoise, run_slam

        _say("PF-SLAM over the sensor drive (odometry with added noise)…")
        run_slam(sensor, slam_dir, seed=seed, odometry_noise=OdometryNoise(*ODOMETRY_NOISE))
    return {"drive": drive, "map": map_dir, "run": run_dir, "slam_run": slam_dir}


def recovery_text(run_dir: Path) -> str:
    """How the run came through the kidnap: where it happened, how soon it was right again."""
    from vizloc.route.run import event_signals
    from vizloc.run.events import find_events
    from vizloc.run.store import RunStore

    with RunStore.open(run_dir / "store") as store:
        events = find_events(event_signals(store))
    kidnap = next((e for e in events if e.kind == "kidnapped"), None)
    if kidnap is None:
        return "no kidnap in this drive"
    back = next((e for e in events if e.step > kidnap.step and e.kind == "error_below"), None)
    fix = next((e for e in events if e.step > kidnap.step and e.kind == "recovered"), None)
    text = f"kidnapped at step {kidnap.step} ({kidnap.caption})"
    if back is not None:
        text += f"; within the tolerance again {back.step - kidnap.step} steps later"
    if fix is not None:
        text += f", localized again after {fix.step - kidnap.step} steps"
    return text


def run_demo(root: Path) -> dict[str, Path]:
    """Prepare the demo and print where everything is (``vizloc demo``; with ``--serve`` the
    dashboard, :mod:`app.cli`, serves it instead)."""
    paths = prepare_demo(root)
    m = read_metrics(paths["run"])
    frac = m.get("fraction_within_tolerance_after_convergence") or 0.0
    _say(
        f"{m['frames']} query frames; converged at frame {m.get('converged_at_frame')}; "
        f"{100 * frac:.1f} % within ±{m['tolerance']:g} {m['error_unit']} after convergence; "
        f"median error {m.get('median_error_after_convergence') or 0:.2f} {m['error_unit']}"
    )
    _say(recovery_text(paths["run"]))
    _say(f"report: {paths['run'] / 'report.html'}")
    sm = read_metrics(paths["slam_run"])
    _say(
        f"PF-SLAM: {sm['scans']} scans, ATE RMSE {sm['ate_rmse_m']:.3f} m "
        f"(dead reckoning {sm['ate_rmse_dead_reckoning_m']:.3f} m); grid: "
        f"{paths['slam_run'] / 'grid.png'}"
    )
    return paths
