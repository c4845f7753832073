"""Particle-filter SLAM: dead reckoning, log-odds occupancy grid, scan-to-map correlation.

The whole API in five calls::

    scans, info = vizloc.slam.logs.open_log("intel-corrected.log.gz")   # or .npz, or a folder
    cfg = vizloc.slam.pf_slam.SlamConfig(n_particles=30)
    for state, step in vizloc.slam.pf_slam.run(scans, cfg, np.random.default_rng(0)):
        ...                                  # step.best_pose (x_m, y_m, yaw_rad), state.grid
    vizloc.slam.run_slam.run_slam(log, "RUN_DIR", cfg, seed=0)          # what `vizloc slam` does
    vizloc.slam.replay.grid_at(RunStore.open("RUN_DIR/store"), k)        # the grid at step k

Modules: ``motion`` (SE(2), differential drive, odometry noise), ``grid`` (log-odds grid,
Bresenham), ``scan_match`` (correlation window), ``proposal`` (the scan-matched proposal),
``pf_slam`` (the filter), ``loops`` (loop closure), ``pose_graph`` (its optimiser), ``logs`` (CARMEN,
Intel raw), ``evaluate`` (ATE, map agreement), ``replay`` (snapshots + deltas), ``run_slam``
(run folder), ``params`` (parameter files), ``room`` (a generated world for tests).
"""
