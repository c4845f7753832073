"""What every run shares, whatever its kind: the run driver (steps → store, checkpoints,
pause / single-step / cancel gates), the RunStore, checkpoints, child-process workers, resume,
trajectory exports and metrics."""
