"""Sweeps: many drives × parameters × seeds from one spec, each trial an ordinary run folder
made by the run driver, executed on Ray (this machine or a cluster)."""
