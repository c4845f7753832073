"""vizloc's web dashboard: FastAPI routes, the job runner and the viser scene presenter.

Thin by design: every computation is a call into :mod:`vizloc`; this package stores, schedules
and presents. ``app.serve.serve(Settings())`` runs the API and the 3-D viewer in one process.
"""
