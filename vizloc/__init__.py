"""vizloc: a workbench for vehicle localization.

Two systems share one run engine and one run store:

* visual route localization (map of geo-referenced key frames, image correlation scores K(t),
  a particle filter along the route), after Schlachtman (2010);
* particle-filter SLAM (differential-drive dead reckoning, log-odds occupancy grid, scan-to-map
  correlation), in :mod:`vizloc.slam`.
"""

__version__ = "0.1.0"
