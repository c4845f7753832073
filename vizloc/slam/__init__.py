"""Particle-filter SLAM: dead reckoning, log-odds occupancy grid, scan-to-map correlation."""
