"""Visual route localization: preprocessing, scorers, the key-frame map, the route filter, the
step engine, baselines, the visual run kind (run folder, exports, report) and ``vizloc eval``."""
