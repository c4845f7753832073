"""Views: one 3-D scene per browser tab, each drawn in its own viser client.

A page asks for a view (``POST /api/views``, :mod:`app.routes.views`) and embeds viser's client
from ``/viser/views/<view id>/``. viser's client opens its socket at its own page URL, so it
connects to ``/viser/views/<view id>``; the proxy (:mod:`app.viser_proxy`) relays that socket to
viser's loopback port at the path ``/views/<view id>`` and, in viser's socket handler, sets
:data:`VIEWER_PATH` to that path. viser runs its ``on_client_connect`` callbacks inside that
handler's context, so :class:`ViewRegistry` learns which client is which view there, and binds
them: from then on the view draws in ``client.scene`` and moves ``client.camera`` only (viser's
client-scoped scene API), and one tab scrubbing never moves another.

What a view shows is kept as its last *draw* (a function of a :class:`app.scene.Viewport`):
drawn at once when the view's client is connected, else as soon as it connects, and drawn
again when its client reconnects (a reloaded iframe, an evicted socket). When the client goes,
the view's layers (its trail buffers, its handles) are dropped; the view itself, a few fields,
stays until it is deleted or evicted.

**Bounded.** At most ``max_views`` views: creating one more evicts the view used least recently
among those with no client connected, or, when every view has a client, the view used least
recently (its page's next request gets 404 and asks for a new view).

**Camera modes** (:func:`camera_pose`): ``follow`` — behind and above the estimate, looking
along its heading; ``north`` — over the estimate, north up; ``route`` — the whole run framed
(the layers' overview camera); ``free`` — framed once, then left to the user's mouse. The
following modes declutter the layers that can (:class:`app.scene.Declutters`: a visual map's
key-frame frustums are hidden, the matched key frame stays).
viser's own panel (connection, scene tree, Save Canvas) starts minimised in every view; its
bar names what the view shows (:func:`panel_label`) instead of viser's "Connected".
"""

from __future__ import annotations

import re
import secrets
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from contextvars import ContextVar
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import viser

from app.scene import (
    Declutters,
    Focus,
    Layers,
    LegendEntry,
    SceneTarget,
    Shown,
    Viewport,
    new_server,
)
from vizloc.run.store import RunStore

VIEW_ID = re.compile(r"^view-[0-9a-f]{12}$")
CAMERA_MODES = ("follow", "north", "route", "free")
FOLLOWING = ("follow", "north")  # the modes that follow the estimate (and declutter)
FOLLOW_BEHIND = 3.0  # vehicle sizes behind the estimate (follow camera)
FOLLOW_UP = (
    1.0  # height over the distance behind (45° down: over the key frames standing along the route)
)
LOOK_AHEAD = 0.3  # the follow camera looks this share of the distance ahead of the estimate
NORTH_UP = 10.0  # vehicle sizes above the estimate (north-up camera)

# The path viser's socket handler was reached at, e.g. ``/views/view-0123456789ab``: set by the
# proxy's wrapper of viser's handler (app.viser_proxy.install_gate), read in on_client_connect.
VIEWER_PATH: ContextVar[str | None] = ContextVar("vizloc_viewer_path", default=None)
_BOUND_PATH = re.compile(r"^/views/(view-[0-9a-f]{12})/?$")

Draw = Callable[[Viewport], Shown]
Pose = tuple[tuple[float, float, float], tuple[float, float, float]]


def new_view_id() -> str:
    return f"view-{secrets.token_hex(6)}"


def view_of_path(path: str | None) -> str | None:
    """The view id of an upstream socket path (``/views/<id>``), None for any other path."""
    m = _BOUND_PATH.match((path or "").partition("?")[0])
    return m.group(1) if m else None


def camera_pose(mode: str, focus: Focus) -> Pose:
    """``(position, look_at)`` of the camera of ``mode`` on ``focus`` (module docstring)."""
    if mode not in ("follow", "north"):
        return focus.overview
    x, y, yaw = focus.x_m, focus.y_m, focus.yaw_rad
    if mode == "north":
        h = NORTH_UP * focus.scale_m
        return (x, y - 0.02 * h, h), (x, y, 0.0)  # a hair south: north is up on the screen
    d = FOLLOW_BEHIND * focus.scale_m
    c, s = float(np.cos(yaw)), float(np.sin(yaw))
    ahead = LOOK_AHEAD * d
    return (x - d * c, y - d * s, FOLLOW_UP * d), (x + ahead * c, y + ahead * s, 0.0)


def panel_label(shown: Shown, what: dict[str, Any]) -> str:
    """The caption of a view's minimised viser panel (in place of viser's "Connected"): what the
    view shows, e.g. ``run-… · step 12`` or ``3 runs · input 40``."""
    runs = what.get("runs")
    if isinstance(runs, list) and runs:
        where = "" if what.get("input") is None else f" · input {what['input']}"
        return f"{len(runs)} runs{where}"
    if shown.run_id is None:
        return "3-D view"
    return shown.run_id if shown.step is None else f"{shown.run_id} · step {shown.step}"


@dataclass(eq=False)
class View:
    """One tab's view: what it shows, its camera mode, its client (None while none is bound)."""

    id: str
    camera: str = "follow"
    panels: bool = False
    client: viser.ClientHandle | None = None
    viewport: Viewport | None = None
    draw: Draw | None = None
    what: dict[str, Any] = field(default_factory=dict)
    shown: Shown = field(default_factory=lambda: Shown(None, None, 0))
    legend: list[LegendEntry] = field(default_factory=list)
    used: float = field(default_factory=time.monotonic)
    connects: int = 0  # clients bound so far (a reconnect redraws)
    label: str | None = None  # the caption its client's panel shows (:func:`panel_label`)
    lock: threading.RLock = field(default_factory=threading.RLock)

    @property
    def connected(self) -> bool:
        return self.client is not None

    def describe(self) -> dict[str, Any]:
        """The view as the API gives it (``GET /api/views/{id}``)."""
        with self.lock:
            pose = None
            if self.client is not None:
                cam = self.client.camera
                pose = {
                    "position": [round(float(v), 4) for v in cam.position],
                    "look_at": [round(float(v), 4) for v in cam.look_at],
                }
            return {
                "id": self.id,
                "viewer": f"/viser/views/{self.id}/",
                "connected": self.connected,
                "client_id": None if self.client is None else self.client.client_id,
                "camera": self.camera,
                "panels": self.panels,
                **self.what,
                "step": self.shown.step,
                "n_particles": self.shown.n_particles,
                "drawn": self.viewport is not None and self.viewport.layers is not None,
                "camera_pose": pose,
                "legend": [{"name": e.name, "color": e.color, "ramp": e.ramp} for e in self.legend],
            }

    # -- under the lock ----------------------------------------------------------------------
    def _redraw(self, camera_moved: bool = False) -> None:
        if self.viewport is None or self.draw is None:
            return
        self.shown = self.draw(self.viewport)
        label = panel_label(self.shown, self.what)
        if self.client is not None and label != self.label:
            self.label = label
            self.client.gui.set_panel_label(label)
        layers = self.viewport.layers
        if layers is None:
            return
        self.legend = layers.legend()
        self._declutter(layers)
        if self.viewport.fresh or camera_moved or self.camera in FOLLOWING:
            self._aim(layers.focus())

    def _declutter(self, layers: Layers) -> None:
        if isinstance(layers, Declutters):
            layers.declutter(self.camera in FOLLOWING)

    def _aim(self, focus: Focus) -> None:
        client = self.client
        if client is None:
            return
        position, look_at = camera_pose(self.camera, focus)
        with client.atomic():
            client.camera.position = position  # moves look_at along: set it after
            client.camera.look_at = look_at

    def _show_panels(self) -> None:
        if self.client is None:
            return
        panel = self.client.gui.main_panel
        panel.expand() if self.panels else panel.minimize()


class ViewRegistry:
    """The views of one viser server, bounded (module docstring)."""

    def __init__(self, server: viser.ViserServer, max_views: int) -> None:
        if max_views < 1:
            raise ValueError("max_views must be at least 1")
        self.max_views = max_views
        self.evicted = 0
        self._lock = threading.Lock()
        self._views: dict[str, View] = {}
        # binding draws the view's scene: off viser's event loop, one view at a time each
        self._pool = ThreadPoolExecutor(max_workers=2, thread_name_prefix="vizloc-view")
        server.on_client_connect(self._on_connect)
        server.on_client_disconnect(self._on_disconnect)

    # -- the registry ------------------------------------------------------------------------
    def create(self, camera: str = "follow", panels: bool = False) -> View:
        """A new view (evicting one beyond the bound)."""
        if camera not in CAMERA_MODES:
            raise ValueError(f"camera: one of {', '.join(CAMERA_MODES)}")
        view = View(new_view_id(), camera=camera, panels=panels)
        with self._lock:
            while len(self._views) >= self.max_views:
                self._evict_one()
            self._views[view.id] = view
        return view

    def _evict_one(self) -> None:
        views = sorted(self._views.values(), key=lambda v: v.used)
        idle = [v for v in views if not v.connected]
        gone = (idle or views)[0]
        del self._views[gone.id]
        self.evicted += 1
        self._pool.submit(self._release, gone)

    def get(self, view_id: str) -> View | None:
        with self._lock:
            return self._views.get(view_id)

    def all(self) -> list[View]:
        with self._lock:
            return list(self._views.values())

    def remove(self, view_id: str) -> bool:
        """Forget a view (its client, if any, keeps its last picture); False if unknown."""
        with self._lock:
            view = self._views.pop(view_id, None)
        if view is None:
            return False
        self._release(view)
        return True

    def close(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)

    # -- what a view shows -------------------------------------------------------------------
    def show(self, view: View, draw: Draw, what: dict[str, Any]) -> View:
        """Make ``draw`` what ``view`` shows; drawn now if its client is connected (blocking:
        call from a worker thread), else when it connects."""
        with view.lock:
            view.draw, view.what, view.used = draw, what, time.monotonic()
            view._redraw()
        return view

    def set_camera(self, view: View, mode: str) -> View:
        if mode not in CAMERA_MODES:
            raise ValueError(f"camera: one of {', '.join(CAMERA_MODES)}")
        with view.lock:
            view.camera, view.used = mode, time.monotonic()
            if view.viewport is not None and view.viewport.layers is not None:
                view._declutter(view.viewport.layers)
                view._aim(view.viewport.layers.focus())
        return view

    def set_panels(self, view: View, shown: bool) -> View:
        with view.lock:
            view.panels, view.used = shown, time.monotonic()
            view._show_panels()
        return view

    # -- viser's clients ---------------------------------------------------------------------
    async def _on_connect(self, client: viser.ClientHandle) -> None:
        """Runs in viser's socket handler: :data:`VIEWER_PATH` names the client's view."""
        view = self.get(view_of_path(VIEWER_PATH.get()) or "")
        if view is not None:
            self._pool.submit(self._bind, view, client)

    def _bind(self, view: View, client: viser.ClientHandle) -> None:
        with view.lock:
            view.client = client  # a second client of the same view takes it over
            view.viewport = Viewport(client)
            view.label = None  # a new client has viser's own caption
            view.connects += 1
            view._show_panels()
            view._redraw()

    async def _on_disconnect(self, client: viser.ClientHandle) -> None:
        for view in self.all():
            if view.client is client:
                self._pool.submit(self._unbind, view, client)

    def _unbind(self, view: View, client: viser.ClientHandle) -> None:
        with view.lock:
            if view.client is client:  # not if a newer client took the view over
                view.client, view.viewport = None, None  # the layers' buffers go
                view.used = time.monotonic()

    @staticmethod
    def _release(view: View) -> None:
        with view.lock:
            view.client, view.viewport, view.draw = None, None, None


class Presenter:
    """Owns a :class:`viser.ViserServer`: its server-wide scene (recordings) and the views,
    one per browser tab, each drawn in its own client's scene (:mod:`app.scene_views`)."""

    def __init__(self, host: str, port: int, max_views: int = 32) -> None:
        self.server = new_server(host, port)
        self._lock = threading.Lock()
        self.viewport = Viewport(self.server)
        self.views = ViewRegistry(self.server, max_views)

    @property
    def port(self) -> int:
        """The port viser actually listens on (it moves off a busy one)."""
        return int(self.server.get_port())

    def shown(self) -> Shown:
        with self._lock:
            return self.viewport.shown

    @property
    def layers(self) -> Layers | None:
        """The layers of what the server-wide scene shows (None before the first step)."""
        return self.viewport.layers

    def stop(self) -> None:
        self.views.close()
        self.server.stop()

    def show(
        self,
        key: str,
        make_layers: Callable[[SceneTarget], Layers],
        run_id: str,
        store: RunStore,
        k: int,
        capacity: int,
    ) -> Shown:
        """Show step ``k`` in the server-wide scene (:meth:`Viewport.show`); new layers set
        the initial camera to frame the run."""
        with self._lock:
            shown = self.viewport.show(key, make_layers, run_id, store, k, capacity)
            if self.viewport.fresh and self.viewport.layers is not None:
                cam = self.server.initial_camera
                cam.position, cam.look_at = self.viewport.layers.focus().overview
            return shown
